"""What a ceiling depth camera lets a player know: the ball's position at 30 Hz with noise, and,
estimated from it, the ball's velocity, the pivot height h and the winding.

The pivot is not seen (the paper: "the pivot point of the string cannot be detected by the
vision system, an unscented Kalman filter approximates the translation of the pivot point h
along the pole"). :class:`PivotUKF` wraps filterpy's ``UnscentedKalmanFilter`` over the state
(ball position [3], velocity [3], h, free length l). Its process model is a point mass on a
taut rope of length l from (0, 0, h) under gravity, with h and l following the winding
constraints of the analytical model (eq. 2) for the winding sense that the ball's observed
azimuth gives (:class:`WindingCounter`). The filter is deterministic; the measurement noise is
drawn by the env from its seeded generator.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from shared.tasks.tetherball.model import GRAVITY
from shared.tasks.tetherball.params import TetherballParams

SUBSTEPS = 4  # integration steps per camera frame in the process model


class WindingCounter:
    """The winding seen from the ball's azimuth about the pole: the rope starts to wind once
    the ball passes a quarter turn beyond the tie (behind the tie's tangent plane)."""

    def __init__(self, tie_azimuth: float, position: np.ndarray, windings: float = 0.0) -> None:
        """``windings``: what the count was when this camera started watching (a match starts
        unwound; a throw into a wound rope stands for the match so far)."""
        self.tie = tie_azimuth
        angle = math.remainder(math.atan2(position[1], position[0]) - tie_azimuth, math.tau)
        if windings != 0.0:
            target = math.copysign(abs(windings) * math.tau + math.pi / 2, windings)
            angle += math.tau * round((target - angle) / math.tau)
        self.angle = angle

    def update(self, position: np.ndarray) -> None:
        azimuth = math.atan2(position[1], position[0]) - self.tie
        self.angle += math.remainder(azimuth - self.angle, math.tau)

    @property
    def windings(self) -> float:
        """Signed turns wound (> 0 counter-clockwise)."""
        wound = max(0.0, abs(self.angle) - math.pi / 2)
        return math.copysign(wound, self.angle) / math.tau

    @property
    def sigma(self) -> float:
        """The winding sense for the model: +1, -1, or 0 while unwound."""
        w = self.windings
        return 0.0 if w == 0.0 else math.copysign(1.0, w)


def _tether_step(x: np.ndarray, dt: float, sigma: float, r: float) -> np.ndarray:
    """The process model over ``dt``: a point mass on a rope of free length l from (0, 0, h)."""
    b, v, h, length = x[:3].copy(), x[3:6].copy(), float(x[6]), float(x[7])
    step = dt / SUBSTEPS
    for _ in range(SUBSTEPS):
        pivot = np.array([0.0, 0.0, h])
        rel = b - pivot
        distance = max(float(np.linalg.norm(rel)), 1e-6)
        unit = rel / distance
        # The tension that keeps the ball on the sphere: centripetal plus gravity's share.
        tension = max(0.0, float(v @ v) / distance - GRAVITY * -unit[2])
        accel = np.array([0.0, 0.0, -GRAVITY]) - tension * unit
        v = v + accel * step
        b = b + v * step
        horizontal = math.hypot(rel[0], rel[1])
        if sigma != 0.0 and horizontal > 1e-3:
            phi_rate = (rel[0] * v[1] - rel[1] * v[0]) / (horizontal * horizontal)
            sin_t, cos_t = horizontal / distance, -rel[2] / distance
            length += -sigma * r * phi_rate / sin_t * step
            h += -sigma * r * phi_rate * cos_t / sin_t * step
        rel = b - np.array([0.0, 0.0, h])
        distance = float(np.linalg.norm(rel))
        if distance > length > 0:  # a taut rope: back onto the sphere, no radial speed out
            unit = rel / distance
            b = np.array([0.0, 0.0, h]) + unit * length
            v = v - max(0.0, float(v @ unit)) * unit
    return np.concatenate([b, v, [h, length]])


class PivotUKF:
    """UKF over (ball position, ball velocity, pivot height, free length)."""

    def __init__(self, world: TetherballParams, position: np.ndarray, pivot_height: float,
                 length: float, windings: float = 0.0) -> None:  # fmt: skip
        self.world = world
        dt = 1.0 / world.camera_rate
        points = MerweScaledSigmaPoints(8, alpha=0.3, beta=2.0, kappa=0.0)
        self.ukf = UnscentedKalmanFilter(dim_x=8, dim_z=3, dt=dt, hx=lambda x: x[:3],
                                         fx=_tether_step, points=points)  # fmt: skip
        self.ukf.x = np.concatenate([position, np.zeros(3), [pivot_height, length]])
        noise = world.camera_noise
        self.ukf.P = np.diag([noise**2] * 3 + [4.0] * 3 + [0.15**2, 0.15**2])
        self.ukf.R = np.eye(3) * max(noise, 1e-4) ** 2
        self.ukf.Q = np.diag([1e-6] * 3 + [0.05**2] * 3 + [0.01**2, 0.01**2])
        self.winding = WindingCounter(world.tie_azimuth, position, windings)

    def update(self, measurement: np.ndarray) -> None:
        """One camera frame: predict over a frame period, correct with the measured position."""
        self.ukf.predict(sigma=self.winding.sigma, r=self.world.pole_radius)
        self.ukf.update(np.asarray(measurement, float))
        self.winding.update(self.ukf.x[:3])

    @property
    def position(self) -> np.ndarray:
        return np.array(self.ukf.x[:3])

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self.ukf.x[3:6])

    @property
    def pivot_height(self) -> float:
        return float(self.ukf.x[6])

    @property
    def free_length(self) -> float:
        return float(self.ukf.x[7])
