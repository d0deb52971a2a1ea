"""The paper's state description (Section 3, Fig. 11 and 12) as pure, vectorised functions.

Sensor numbering follows the MagellanPro (Section 2.5): sixteen sonars counter-clockwise from
straight ahead, sensor i at bearing i * 22.5 deg, so sensor 4 looks left (+90 deg) and sensor 12
right (-90 deg). Every array of nine or seven sonar values here is ordered by *increasing*
bearing, i.e. from the robot's right to its left: index 0 of the nine is -90 deg (sensor 12),
index 4 is straight ahead (sensor 0), index 8 is +90 deg (sensor 4).

Goal bins. The paper lists the thresholds 10 / 30 / 65 cm (magnitudes 0..3), yet sizes its goal
table 9 x 9 and puts a goal 1 m to the right at -4. Both hold only with a fifth magnitude, so
"beyond 65 cm" is split at 1 m: magnitude 3 is 0.65-1.00 m and magnitude 4 is 1.00 m or more.
Signed, each axis takes the nine values -4..+4: positive when the goal is ahead (x) or to the
left (y), negative behind or to the right.
"""

from __future__ import annotations

from typing import Any

import numpy as np

SONAR_EDGES = (0.20, 0.35, 0.60)
"""Range bin edges, metres: bin 0 below 0.20, 1 to 0.35, 2 to 0.60, 3 beyond (paper: 1..4)."""
GOAL_EDGES = (0.10, 0.30, 0.65, 1.00)
"""Goal offset magnitude edges, metres (magnitudes 0..4, see the module docstring)."""

N_RANGE_BINS = 4
N_SONAR_BINS = 7
"""Sonar values in a state: the nine overlapped bearings less the two at +-90 deg."""
N_GOAL_BINS = 9
"""Signed goal bins per axis, -4..+4."""
N_STATES = N_RANGE_BINS**N_SONAR_BINS * N_GOAL_BINS**2
"""4^7 * 9^2 = 1,327,104 table rows, the paper's Q-table size."""
STATE_SIZE = N_SONAR_BINS + 2

NINE_SENSORS = (12, 13, 14, 15, 0, 1, 2, 3, 4)
"""Sensors at bearings -90, -67.5, ..., +90 deg: the overlapped view of Fig. 12, right to left."""
STATE_SENSORS = NINE_SENSORS[1:-1]
"""The seven kept for the state: the two extremes (+-90 deg) are discarded (Fig. 12)."""
LEFT_VIEW = (0, 1, 2, 3, 4)
"""Sensors of the left view, bearings 0..+90 deg (taken from ping 1)."""
FRONT_VIEW = (14, 15, 0, 1, 2)
"""Sensors of the front view, bearings -45..+45 deg (ping 2)."""
RIGHT_VIEW = (12, 13, 14, 15, 0)
"""Sensors of the right view, bearings -90..0 deg (ping 3)."""

# Where each view lands among the nine bearings: the left view covers the last five, the front
# view the middle five, the right view the first five.
_LEFT_SLOTS, _FRONT_SLOTS, _RIGHT_SLOTS = slice(4, 9), slice(2, 7), slice(0, 5)
_POWERS = N_RANGE_BINS ** np.arange(N_SONAR_BINS, dtype=np.int64)


def sonar_bins(ranges: Any) -> np.ndarray:
    """Range bins 0..3 of sonar readings (metres), elementwise, int64; an edge goes up a bin."""
    return np.digitize(np.asarray(ranges, dtype=np.float64), SONAR_EDGES).astype(np.int64)


def overlap_views(ping1: Any, ping2: Any, ping3: Any) -> np.ndarray:
    """The nine ranges of Fig. 12 from three pings of all sixteen sonars (shape [..., 16]).

    Ping 1 gives the left view, ping 2 the front view, ping 3 the right view; where views
    overlap the smallest reading wins, since a sonar almost never reads short (Section 2.6.2).
    Returns shape [..., 9], bearings -90..+90 deg (right to left).
    """
    p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (ping1, ping2, ping3))
    views = np.full((3, *p2.shape[:-1], 9), np.inf)
    views[0, ..., _LEFT_SLOTS] = p1[..., LEFT_VIEW]
    views[1, ..., _FRONT_SLOTS] = p2[..., FRONT_VIEW]
    views[2, ..., _RIGHT_SLOTS] = p3[..., RIGHT_VIEW]
    return views.min(axis=0)


def goal_bins(dx: Any, dy: Any) -> tuple[np.ndarray, np.ndarray]:
    """Signed goal bins -4..+4 of the goal offset (dx ahead, dy left, metres), int64 each."""
    out = []
    for d in (np.asarray(dx, dtype=np.float64), np.asarray(dy, dtype=np.float64)):
        magnitude = np.digitize(np.abs(d), GOAL_EDGES).astype(np.int64)
        out.append(np.where(d < 0.0, -magnitude, magnitude))
    return out[0], out[1]


def state_vector(nine_ranges: Any, dx: float, dy: float) -> np.ndarray:
    """The paper's nine-valued state: seven sonar bins (right to left), goal bin x, goal bin y."""
    bins = sonar_bins(np.asarray(nine_ranges)[..., 1:-1])
    gx, gy = goal_bins(dx, dy)
    return np.concatenate([bins, np.stack([gx, gy], axis=-1)], axis=-1)


def state_index(state: Any) -> Any:
    """The Q-table row of a state: sum_i bin_i 4^i + 4^7 ((gx + 4) * 9 + (gy + 4)).

    ``state`` is a nine-valued state vector or a whole observation (its first nine entries are
    the state), or a 2-D batch of either; a batch gives an int64 array, a single state an int.
    """
    array = np.asarray(state)
    if array.ndim not in (1, 2) or array.shape[-1] < STATE_SIZE:
        raise ValueError(f"expected [..., >= {STATE_SIZE}] states, got shape {array.shape}")
    bins = np.rint(array[..., :STATE_SIZE]).astype(np.int64)
    sonar, gx, gy = bins[..., :N_SONAR_BINS], bins[..., N_SONAR_BINS], bins[..., N_SONAR_BINS + 1]
    half = N_GOAL_BINS // 2
    if (sonar < 0).any() or (sonar >= N_RANGE_BINS).any() or (np.abs(bins[..., 7:]) > half).any():
        raise ValueError("state bins out of range")
    goal = (gx + half) * N_GOAL_BINS + (gy + half)
    index = sonar @ _POWERS + N_RANGE_BINS**N_SONAR_BINS * goal
    return int(index) if array.ndim == 1 else index.astype(np.int64)
