"""The robot's estimators, as functions over explicit state: a particle filter for its own pose
and a two-model IMM Kalman filter for the ball, plus the entropies of the augmented state.

The paper runs "a particle filter for the robot location and a multi-model Kalman filter for
the ball" on every camera frame (Section IV-A). Here both are plain numpy so that the env runs
at hundreds of decisions per second: the IMM is the textbook one (Bar-Shalom, Li and
Kirubarajan, Ch. 11.6) over the two models stacked in one array, and the tests check it step by
step against filterpy's ``IMMEstimator`` (which is about ten times slower per frame).

Angles in radians, lengths in cm. Noise comes from the caller's generator.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: float) -> float:
    """One angle into [-pi, pi), without numpy's per-call overhead (the env wraps thousands of
    scalars per second)."""
    return (angle + math.pi) % TWO_PI - math.pi


def clip_scalar(value: float, low: float, high: float) -> float:
    """``np.clip`` for one float, without numpy's per-call overhead (called every frame)."""
    return min(max(float(value), low), high)


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Angles into [-pi, pi) (a 0-d array for a scalar: ``float()`` it)."""
    return np.asarray((np.asarray(angle) + math.pi) % TWO_PI - math.pi)


# -- particle filter for the pose (x, y, theta) ------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Particles:
    poses: np.ndarray  # [n, 3]
    weights: np.ndarray  # [n], sums to 1


def pf_init(pose: np.ndarray, sd: np.ndarray, n: int, rng: np.random.Generator) -> Particles:
    poses = np.asarray(pose, float) + rng.normal(size=(n, 3)) * np.asarray(sd, float)
    poses[:, 2] = wrap(poses[:, 2])
    return Particles(poses, np.full(n, 1.0 / n))


def pf_predict(
    state: Particles, odometry: np.ndarray, rng: np.random.Generator, noise: float, drift: float
) -> Particles:
    """Move every particle by the odometry (dx, dy, dtheta in the robot frame) with noise: each
    component's sd is ``noise`` times its size plus a floor, and the heading also takes
    ``drift`` times the distance walked (the filter's allowance for a biased walk)."""
    n = state.poses.shape[0]
    dx, dy, dth = (float(v) for v in odometry)
    step = math.hypot(dx, dy)
    sd = (
        noise * abs(dx) + 0.2,
        noise * abs(dy) + 0.2,
        noise * abs(dth) + drift * step / 100.0 + 0.002,
    )
    moves = rng.normal(size=(n, 3))
    moves *= np.array(sd)
    moves += np.array((dx, dy, dth))
    theta = state.poses[:, 2]
    c, s = np.cos(theta), np.sin(theta)
    mx, my = moves[:, 0], moves[:, 1]
    poses = np.empty_like(state.poses)
    poses[:, 0] = state.poses[:, 0] + c * mx - s * my
    poses[:, 1] = state.poses[:, 1] + s * mx + c * my
    poses[:, 2] = wrap(theta + moves[:, 2])
    return Particles(poses, state.weights)


def pf_update(
    state: Particles,
    landmark: np.ndarray,
    measured_range: float,
    measured_bearing: float,
    range_sd: float,
    bearing_sd: float,
) -> Particles:
    """Weight by the likelihood of one landmark detection (range, bearing from the body
    heading); Gaussian in both, with a 1% floor so that one wild detection cannot wipe out
    every particle."""
    rel_x = float(landmark[0]) - state.poses[:, 0]
    rel_y = float(landmark[1]) - state.poses[:, 1]
    expected_range = np.hypot(rel_x, rel_y)
    expected_bearing = np.arctan2(rel_y, rel_x) - state.poses[:, 2]
    e_b = wrap(measured_bearing - expected_bearing) / bearing_sd
    e_r = (measured_range - expected_range) / range_sd
    likelihood = np.exp(-0.5 * (e_b * e_b + e_r * e_r)) + 0.01
    weights = state.weights * likelihood
    total = weights.sum()
    if not np.isfinite(total) or total <= 0.0:
        return Particles(state.poses, np.full_like(state.weights, 1.0 / state.weights.size))
    return Particles(state.poses, weights / total)


def effective_size(state: Particles) -> float:
    return 1.0 / float(state.weights @ state.weights)


def pf_resample(state: Particles, rng: np.random.Generator) -> Particles:
    """Low-variance (systematic) resampling (Thrun, Burgard and Fox, Table 4.4)."""
    n = state.weights.size
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(state.weights)
    cumulative[-1] = 1.0
    index = np.searchsorted(cumulative, positions)
    return Particles(state.poses[index].copy(), np.full(n, 1.0 / n))


def pf_roughen(
    state: Particles, rng: np.random.Generator, floor_xy: float = 0.5, floor_theta: float = 0.005
) -> Particles:
    """Jitter the particles after resampling (Gordon, Salmond and Smith's roughening, with the
    cloud's spread in place of its range): without it a robot that stands still keeps only
    copies of the few particles that happened to start nearest the truth."""
    n = state.poses.shape[0]
    spread = state.poses.std(axis=0)
    spread[2] = math.sqrt(
        max(
            0.0,
            -2.0
            * math.log(
                max(
                    float(
                        np.hypot(np.cos(state.poses[:, 2]).mean(), np.sin(state.poses[:, 2]).mean())
                    ),
                    1e-12,
                )
            ),
        )
    )
    sd = 0.5 * spread * n ** (-1.0 / 3.0) + np.array([floor_xy, floor_xy, floor_theta])
    poses = state.poses + rng.normal(size=state.poses.shape) * sd
    poses[:, 2] = wrap(poses[:, 2])
    return Particles(poses, state.weights)


def pf_mean(state: Particles) -> np.ndarray:
    """Weighted mean pose, the heading by its circular mean."""
    w = state.weights
    mean = w @ state.poses  # the heading's plain mean is replaced below
    theta = state.poses[:, 2]
    mean[2] = math.atan2(float(w @ np.sin(theta)), float(w @ np.cos(theta)))
    return mean


def histogram_entropy(cells: np.ndarray, weights: np.ndarray) -> float:
    """-sum_j p_j log p_j of the weights summed per integer cell code."""
    order = np.argsort(cells)
    ordered = cells[order]
    first = np.empty(ordered.size, bool)  # where a run of equal codes starts
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    p = np.add.reduceat(weights[order], np.flatnonzero(first))
    p = p[p > 0.0]
    return float(-(p @ np.log(p)))


def pose_entropy(state: Particles, cell_xy: float, cell_theta: float) -> float:
    """H_r: entropy of the particles put into a 3-D grid (the paper's Section IV-B)."""
    ix = np.floor(state.poses[:, 0] / cell_xy).astype(np.int64)
    iy = np.floor(state.poses[:, 1] / cell_xy).astype(np.int64)
    it = np.floor((state.poses[:, 2] + math.pi) / cell_theta).astype(np.int64)
    return histogram_entropy((ix * 4096 + iy) * 4096 + it, state.weights)


def goal_bearings(state: Particles, goal: np.ndarray) -> np.ndarray:
    """Each particle's angle to the goal relative to its own heading."""
    rel = np.asarray(goal, float) - state.poses[:, :2]
    return wrap(np.arctan2(rel[:, 1], rel[:, 0]) - state.poses[:, 2])


def goal_bearing_entropy(state: Particles, goal: np.ndarray, cell_theta: float) -> float:
    """H_bp: entropy of the robot's orientation towards the goal over the particles."""
    cells = np.floor((goal_bearings(state, goal) + math.pi) / cell_theta).astype(np.int64)
    return histogram_entropy(cells, state.weights)


# -- IMM Kalman filter for the ball [x, y, vx, vy] in field coordinates -------------------------


@dataclasses.dataclass(frozen=True)
class BallModels:
    """The IMM's models stacked: transition F [m, 4, 4], process noise Q [m, 4, 4], and the
    Markov mode-switch matrix M [m, m] (M[i, j] = P(mode j next | mode i now))."""

    F: np.ndarray
    Q: np.ndarray
    M: np.ndarray

    @property
    def F_T(self) -> np.ndarray:
        return np.transpose(self.F, (0, 2, 1))


def ball_models(
    dt: float,
    friction: float,
    rolling_accel_sd: float,
    still_sd: float,
    p_stop: float,
    p_start: float,
) -> BallModels:
    """Model 0 rolls (constant velocity slowed by friction, random accelerations); model 1
    stands still (velocity zeroed: at rest or held). ``p_stop`` / ``p_start`` per frame."""
    decay = math.exp(-dt * friction / 100.0)  # friction ~ a decay of speed on the order of 1/s
    roll = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, decay, 0], [0, 0, 0, decay]], float)
    still = np.diag([1.0, 1.0, 0.0, 0.0])
    g = np.array([[0.5 * dt * dt, 0], [0, 0.5 * dt * dt], [dt, 0], [0, dt]])
    q_roll = rolling_accel_sd**2 * (g @ g.T)
    q_still = np.diag([still_sd**2, still_sd**2, 1.0, 1.0])
    M = np.array([[1.0 - p_stop, p_stop], [p_start, 1.0 - p_start]])
    return BallModels(np.stack([roll, still]), np.stack([q_roll, q_still]), M)


@dataclasses.dataclass(frozen=True)
class BallBelief:
    x: np.ndarray  # [m, 4], per-model means
    P: np.ndarray  # [m, 4, 4], per-model covariances
    mu: np.ndarray  # [m], mode probabilities


H_POS = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])


def imm_init(
    position: np.ndarray, position_cov: np.ndarray, speed_sd: float, mu: np.ndarray
) -> BallBelief:
    m = mu.size
    x = np.zeros((m, 4))
    x[:, :2] = position
    P = np.zeros((m, 4, 4))
    P[:, :2, :2] = position_cov
    P[:, 2, 2] = P[:, 3, 3] = speed_sd**2
    return BallBelief(x, P, np.asarray(mu, float) / np.sum(mu))


def imm_predict(belief: BallBelief, models: BallModels) -> BallBelief:
    """Mixing (omega_ij = M_ij mu_i / cbar_j), then each model's prediction; the mode
    probabilities become the predicted ones, cbar."""
    cbar = belief.mu @ models.M
    omega = models.M * belief.mu[:, None] / cbar[None, :]  # [i, j]
    x0 = omega.T @ belief.x  # [j, 4]
    P0 = _mixed_cov(omega, belief, x0)
    x = (models.F @ x0[:, :, None])[:, :, 0]
    P = models.F @ P0 @ models.F_T + models.Q
    return BallBelief(x, P, cbar)


def _mixed_cov(omega: np.ndarray, belief: BallBelief, x0: np.ndarray) -> np.ndarray:
    """P0_j = sum_i omega_ij (P_i + d_ij d_ij^T), d_ij = x_i - x0_j, as two matrix products
    (cheaper than one einsum over [i, j, 4, 4] at this size)."""
    m = omega.shape[0]
    d = belief.x[None, :, :] - x0[:, None, :]  # [j, i, 4]
    weighted = np.transpose(d * omega.T[:, :, None], (0, 2, 1))  # [j, 4, i]
    return (omega.T @ belief.P.reshape(m, 16)).reshape(m, 4, 4) + weighted @ d


def imm_update(belief: BallBelief, z: np.ndarray, R: np.ndarray) -> tuple[BallBelief, float]:
    """Every model updated with the position measurement z (covariance R); the mode
    probabilities weighted by each model's likelihood. Also returns the total likelihood."""
    y = np.asarray(z, float)[None, :] - belief.x[:, :2]  # [m, 2]
    S = belief.P[:, :2, :2] + R  # [m, 2, 2]
    # 2 x 2 inverse and determinant in closed form (np.linalg's batched calls cost more).
    det_S = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    S_inv = np.empty_like(S)
    S_inv[:, 0, 0], S_inv[:, 1, 1] = S[:, 1, 1] / det_S, S[:, 0, 0] / det_S
    S_inv[:, 0, 1], S_inv[:, 1, 0] = -S[:, 0, 1] / det_S, -S[:, 1, 0] / det_S
    K = belief.P[:, :, :2] @ S_inv  # [m, 4, 2]
    x = belief.x + (K @ y[:, :, None])[:, :, 0]
    identity = np.eye(4)[None]
    KH = np.zeros((K.shape[0], 4, 4))
    KH[:, :, :2] = K
    A = identity - KH
    # Joseph form, as filterpy's KalmanFilter.update: stays symmetric positive definite.
    P = A @ belief.P @ np.transpose(A, (0, 2, 1)) + K @ R @ np.transpose(K, (0, 2, 1))
    maha = ((y[:, None, :] @ S_inv) @ y[:, :, None])[:, 0, 0]
    likelihood = np.exp(-0.5 * maha) / (TWO_PI * np.sqrt(det_S))
    likelihood = np.maximum(likelihood, 1e-300)
    mu = belief.mu * likelihood
    total = float(mu.sum())
    return BallBelief(x, P, mu / total), total


def imm_estimate(belief: BallBelief) -> tuple[np.ndarray, np.ndarray]:
    """The combined mean [4] and covariance [4, 4]."""
    x = belief.mu @ belief.x
    d = belief.x - x
    spread = (belief.P + d[:, :, None] * d[:, None, :]).reshape(-1, 16)
    return x, (belief.mu @ spread).reshape(4, 4)


def gaussian_entropy(cov: np.ndarray) -> float:
    """H_b: entropy of a 2-D Gaussian position estimate, 0.5 ln((2 pi e)^2 det cov), in closed
    form (cm^2 units, so it is ~7.4 nats at 10 cm sd and negative only below 0.6 cm)."""
    det = max(float(np.linalg.det(cov)), 1e-12)
    return 0.5 * math.log((TWO_PI * math.e) ** 2 * det)
