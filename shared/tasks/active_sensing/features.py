"""The paper's linear features (eq. 6), a pure function of the observation.

The distance to the ball is tile-coded into six intervals (below 20 cm, four equal bins over
20-60 cm, above 60 cm) by two tilings offset by 5 cm; each of the 54 (action, interval) pairs
owns a block of six weights for (|theta_b|, H_b, H_bp, H_r, |theta_a|, 1), where |theta_a| is
how far the neck must turn for the action - the sensing action's cost. The two tilings share
the 54 blocks (each contributes half), so the distance is interpolated rather than cut: 324
weights in all, as in the paper.
"""

from __future__ import annotations

import math

import numpy as np

from shared.tasks.active_sensing.env import (
    OBS_BALL_ANGLE,
    OBS_BALL_DISTANCE,
    OBS_BEARINGS,
    OBS_H_BALL,
    OBS_H_GOAL_ANGLE,
    OBS_H_ROBOT,
    OBS_PAN,
)
from shared.tasks.active_sensing.params import N_TARGETS
from shared.tasks.base import LinearFeatures

TILING_EDGES = (np.array([20.0, 30.0, 40.0, 50.0, 60.0]), np.array([25.0, 35.0, 45.0, 55.0, 65.0]))
N_INTERVALS = 6
BLOCK = 6  # (|theta_b|, H_b, H_bp, H_r, |theta_a|, 1)
PAN_LIMIT = math.radians(88.0)


def distance_intervals(distance: np.ndarray) -> np.ndarray:
    """The interval [n, 2] of each distance in each tiling."""
    d = np.asarray(distance, float)
    return np.stack([np.searchsorted(edges, d, side="right") for edges in TILING_EDGES], axis=1)


def eq6_features(obs: np.ndarray) -> np.ndarray:
    """phi [n, 9, 324] for observations [n, 16]."""
    obs = np.asarray(obs, np.float64)
    if obs.ndim != 2 or obs.shape[1] < OBS_BEARINGS.stop:
        raise ValueError(f"eq6 features need observations [n, >= {OBS_BEARINGS.stop}], "
                         f"got {obs.shape}")  # fmt: skip
    n = obs.shape[0]
    targets = np.clip(obs[:, OBS_BEARINGS], -PAN_LIMIT, PAN_LIMIT)
    neck = np.abs(targets - obs[:, OBS_PAN][:, None])  # [n, 9]
    common = np.stack([np.abs(obs[:, OBS_BALL_ANGLE]), obs[:, OBS_H_BALL],
                       obs[:, OBS_H_GOAL_ANGLE], obs[:, OBS_H_ROBOT]], axis=1)  # fmt: skip
    block = np.empty((n, N_TARGETS, BLOCK))
    block[:, :, :4] = common[:, None, :]
    block[:, :, 4] = neck
    block[:, :, 5] = 1.0
    phi = np.zeros((n, N_TARGETS, N_INTERVALS, BLOCK))
    rows, actions = np.arange(n)[:, None], np.arange(N_TARGETS)[None, :]
    for tiling in distance_intervals(obs[:, OBS_BALL_DISTANCE]).T:
        phi[rows, actions, tiling[:, None]] += 0.5 * block
    return _place(phi)


def _place(phi: np.ndarray) -> np.ndarray:
    """[n, 9, 6, 6] per-action blocks into [n, 9, 9 * 6 * 6]: action a's entries live only in
    its own 36 columns (Q is learnt for each action independently)."""
    n = phi.shape[0]
    out = np.zeros((n, N_TARGETS, N_TARGETS, N_INTERVALS * BLOCK))
    index = np.arange(N_TARGETS)
    out[:, index, index] = phi.reshape(n, N_TARGETS, N_INTERVALS * BLOCK)
    return out.reshape(n, N_TARGETS, N_TARGETS * N_INTERVALS * BLOCK)


EQ6 = LinearFeatures(n_actions=N_TARGETS, n_blocks=N_TARGETS * N_INTERVALS, block_size=BLOCK,
                     phi=eq6_features)  # fmt: skip
