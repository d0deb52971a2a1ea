"""Policies that act from published weights: pure numpy, no torch, no I/O."""
