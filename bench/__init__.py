"""Benchmarks of zenrl: bus ingest, weights broadcast, PPO wall-clock; CartPole reproduction.

``python -m bench.run [--quick]`` runs the first three and writes ``bench/results.json``;
``python -m bench.reproduce_cartpole --seeds 0 1 2`` trains on the embedded stack.
"""
