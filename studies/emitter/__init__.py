"""Emitter localization: the steering-limit mismatch (Fig. 10) and trajectories; see `.figures`."""
