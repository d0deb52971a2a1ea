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
    OBS_BALL_SPEED,
    OBS_BEARINGS,
    OBS_H_BALL,
    OBS_H_GOAL_ANGLE,
    OBS_H_ROBOT,
    OBS_OPPONENT_UNSEEN,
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
    """phi [n, 9, 324] for observations [n, >= 16]."""
    return _features(obs, opponent=False)


def eq6_opponent_features(obs: np.ndarray) -> np.ndarray:
    """phi [n, 9, 486] for observations [n, 19] of ``opponent=True``: each block appends
    (v_b, o_d, o_u) in m/s and m (the paper's opponent features) to the eq. 6 six."""
    return _features(obs, opponent=True)


def _features(obs: np.ndarray, opponent: bool) -> np.ndarray:
    obs = np.asarray(obs, np.float64)
    need = OBS_OPPONENT_UNSEEN + 1 if opponent else OBS_BEARINGS.stop
    if obs.ndim != 2 or obs.shape[1] < need:
        raise ValueError(
            f"{'eq6_opponent' if opponent else 'eq6'} features need observations "
            f"[n, >= {need}], got {obs.shape}"
        )
    n = obs.shape[0]
    size = BLOCK + 3 * opponent
    targets = np.clip(obs[:, OBS_BEARINGS], -PAN_LIMIT, PAN_LIMIT)
    neck = np.abs(targets - obs[:, OBS_PAN][:, None])  # [n, 9]
    common = np.stack(
        [
            np.abs(obs[:, OBS_BALL_ANGLE]),
            obs[:, OBS_H_BALL],
            obs[:, OBS_H_GOAL_ANGLE],
            obs[:, OBS_H_ROBOT],
        ],
        axis=1,
    )
    block = np.empty((n, N_TARGETS, size))
    block[:, :, :4] = common[:, None, :]
    block[:, :, 4] = neck
    block[:, :, 5] = 1.0
    if opponent:
        block[:, :, 6:] = obs[:, None, OBS_BALL_SPEED : OBS_OPPONENT_UNSEEN + 1] / 100.0
    phi = np.zeros((n, N_TARGETS, N_INTERVALS, size))
    rows, actions = np.arange(n)[:, None], np.arange(N_TARGETS)[None, :]
    for tiling in distance_intervals(obs[:, OBS_BALL_DISTANCE]).T:
        phi[rows, actions, tiling[:, None]] += 0.5 * block
    return _place(phi)


def _place(phi: np.ndarray) -> np.ndarray:
    """[n, 9, 6, B] per-action blocks into [n, 9, 9 * 6 * B]: action a's entries live only in
    its own 6 * B columns (Q is learnt for each action independently)."""
    n, size = phi.shape[0], phi.shape[-1]
    out = np.zeros((n, N_TARGETS, N_TARGETS, N_INTERVALS * size))
    index = np.arange(N_TARGETS)
    out[:, index, index] = phi.reshape(n, N_TARGETS, N_INTERVALS * size)
    return out.reshape(n, N_TARGETS, N_TARGETS * N_INTERVALS * size)


EQ6 = LinearFeatures(
    n_actions=N_TARGETS, n_blocks=N_TARGETS * N_INTERVALS, block_size=BLOCK, phi=eq6_features
)
EQ6_OPPONENT = LinearFeatures(
    n_actions=N_TARGETS,
    n_blocks=N_TARGETS * N_INTERVALS,
    block_size=BLOCK + 3,
    phi=eq6_opponent_features,
)
