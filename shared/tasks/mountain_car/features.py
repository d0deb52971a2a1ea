"""Radial-basis features of (position, velocity) for LSPI, a pure function of the observation.

Both coordinates are scaled to [0, 1] over MountainCar's bounds; a grid of ``n x n`` Gaussian
centres (spacing 1 / (n - 1), width ``sigma``) plus a constant 1 make one block, and each
action owns its own block (Q is learnt for each action independently), as in Lagoudakis &
Parr's RBF features.
"""

from __future__ import annotations

import numpy as np

from shared.tasks.base import LinearFeatures

LOW = np.array([-1.2, -0.07])  # MountainCarEnv's min_position, -max_speed
HIGH = np.array([0.6, 0.07])
N_ACTIONS = 3


def rbf_features(obs: np.ndarray, grid: int, sigma: float) -> np.ndarray:
    """phi [n, 3, 3 * (grid**2 + 1)] for observations [n, 2]."""
    obs = np.asarray(obs, np.float64)
    if obs.ndim != 2 or obs.shape[1] != 2:
        raise ValueError(f"rbf features need observations [n, 2], got {obs.shape}")
    scaled = (obs - LOW) / (HIGH - LOW)
    axis = np.linspace(0.0, 1.0, grid)
    centres = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    squared = np.sum((scaled[:, None, :] - centres[None, :, :]) ** 2, axis=-1)
    block = np.concatenate([np.exp(-squared / (2.0 * sigma**2)), np.ones((len(obs), 1))], axis=1)
    n, size = block.shape
    out = np.zeros((n, N_ACTIONS, N_ACTIONS, size))
    index = np.arange(N_ACTIONS)
    out[:, index, index] = block[:, None, :]
    return out.reshape(n, N_ACTIONS, N_ACTIONS * size)


def rbf_feature_set(grid: int, sigma: float) -> LinearFeatures:
    return LinearFeatures(
        n_actions=N_ACTIONS,
        n_blocks=N_ACTIONS,
        block_size=grid * grid + 1,
        phi=lambda obs: rbf_features(obs, grid, sigma),
    )
