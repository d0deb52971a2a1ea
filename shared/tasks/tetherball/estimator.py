"""What a ceiling depth camera lets a player know: the ball's position at 30 Hz with noise, and,
estimated from it, the ball's velocity, the pivot height h and the winding.

The pivot is not seen (the paper: "the pivot point of the string cannot be detected by the
vision system, an unscented Kalman filter approximates the translation of the pivot point h
along the pole"). :class:`PivotUKF` wraps filterpy's ``UnscentedKalmanFilter`` over the state
(ball position [3], velocity [3], h, free length l). Its process model is a point mass on a
taut rope of length l from (0, 0, h) under gravity (always taut, so that l is seen in the
ball's distance from the pivot), with h and l following the winding
constraints of the analytical model (eq. 2) for the winding sense that the ball's observed
azimuth gives (:class:`WindingCounter`). The filter is deterministic; the measurement noise is
drawn by the env from its seeded generator.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from shared.tasks.tetherball.model import GRAVITY, winding_sense
from shared.tasks.tetherball.params import TetherballParams

SUBSTEPS = 4  # integration steps per camera frame in the process model
IMPACT_GATE = 4.0  # standard deviations of innovation that mean the ball was hit
IMPACT_VELOCITY_SD = 2.0  # m/s of velocity uncertainty a hit reopens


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
        return winding_sense(self.angle)


def _pivot(b: np.ndarray, h: float, sigma: float, r: float) -> np.ndarray:
    """Where the free rope starts: on the pole's axis while unwound (the tie is 4 cm off it),
    else at the tangent point on the pole of radius r, on the side the rope winds."""
    rho = math.hypot(b[0], b[1])
    if sigma == 0.0 or rho <= r:
        return np.array([0.0, 0.0, h])
    alpha = math.atan2(b[1], b[0]) - sigma * math.acos(r / rho)
    return np.array([r * math.cos(alpha), r * math.sin(alpha), h])


def _tether_step(x: np.ndarray, dt: float, sigma: float, r: float) -> np.ndarray:
    """The process model over ``dt``: a point mass on a taut rope of free length l from the
    pivot at height h, which winds on (or off) the pole at the rate of eq. 2."""
    b, v, h, length = x[:3].copy(), x[3:6].copy(), float(x[6]), float(x[7])
    step = dt / SUBSTEPS
    for _ in range(SUBSTEPS):
        rel = b - _pivot(b, h, sigma, r)
        distance = max(float(np.linalg.norm(rel)), 1e-6)
        unit = rel / distance
        # The tension that keeps the ball on the sphere: centripetal plus gravity's share.
        tension = max(0.0, float(v @ v) / distance + GRAVITY * -unit[2])
        accel = np.array([0.0, 0.0, -GRAVITY]) - tension * unit
        v = v + accel * step
        b = b + v * step
        length_rate = 0.0
        horizontal = math.hypot(rel[0], rel[1])
        if sigma != 0.0 and horizontal > 1e-3:
            phi_rate = (rel[0] * v[1] - rel[1] * v[0]) / (horizontal * horizontal)
            sin_t, cos_t = horizontal / distance, -rel[2] / distance
            length_rate = -sigma * r * phi_rate / sin_t
            length += length_rate * step
            h += -sigma * r * phi_rate * cos_t / sin_t * step
        rel = b - _pivot(b, h, sigma, r)
        distance = float(np.linalg.norm(rel))
        if distance > 1e-6 and length > 0:
            # Taut: back onto the sphere, moving along the rope only as fast as it winds.
            unit = rel / distance
            b = b - rel + unit * length
            v = v - (float(v @ unit) - length_rate) * unit
    return np.concatenate([b, v, [h, length]])


class PivotUKF:
    """UKF over (ball position, ball velocity, pivot height, free length)."""

    def __init__(
        self,
        world: TetherballParams,
        position: np.ndarray,
        pivot_height: float,
        length: float,
        windings: float = 0.0,
    ) -> None:
        self.world = world
        dt = 1.0 / world.camera_rate
        points = MerweScaledSigmaPoints(8, alpha=0.3, beta=2.0, kappa=0.0)
        self.ukf = UnscentedKalmanFilter(
            dim_x=8, dim_z=3, dt=dt, hx=lambda x: x[:3], fx=_tether_step, points=points
        )
        self.ukf.x = np.concatenate([position, np.zeros(3), [pivot_height, length]])
        noise = world.camera_noise
        self._prior = np.diag([noise**2] * 3 + [4.0] * 3 + [0.15**2, 0.15**2])
        self.ukf.P = self._prior.copy()
        self.ukf.R = np.eye(3) * max(noise, 1e-4) ** 2
        self.ukf.Q = np.diag([1e-6] * 3 + [0.05**2] * 3 + [0.01**2, 0.01**2])
        self.winding = WindingCounter(world.tie_azimuth, position, windings)

    def update(self, measurement: np.ndarray) -> None:
        """One camera frame: predict over a frame period, correct with the measured position.

        A paddle's hit changes the ball's velocity in one step, which the process model knows
        nothing of: a measurement far outside the predicted spread (beyond ``IMPACT_GATE``
        standard deviations) reopens the velocity's uncertainty, so the filter follows the hit
        instead of bending the pivot height to explain it."""
        z = np.asarray(measurement, float)
        try:
            self.ukf.predict(sigma=self.winding.sigma, r=self.world.pole_radius)
            innovation = z - self.ukf.x[:3]
            spread = self.ukf.P[:3, :3] + self.ukf.R
            if float(innovation @ np.linalg.solve(spread, innovation)) > IMPACT_GATE**2:
                # Forget what the velocity had to do with the rest (a hit changed it alone),
                # so this surprise moves the velocity, not the pivot or the rope's length.
                self.ukf.P[3:6, :] = 0.0
                self.ukf.P[:, 3:6] = 0.0
                self.ukf.P[3:6, 3:6] = np.eye(3) * IMPACT_VELOCITY_SD**2
            self.ukf.update(z)
            self.ukf.P = 0.5 * (self.ukf.P + self.ukf.P.T)
            # The pivot is on the pole and the free rope no longer than the rope.
            w = self.world
            self.ukf.x[6] = min(max(self.ukf.x[6], 0.0), w.pole_height)
            self.ukf.x[7] = min(max(self.ukf.x[7], 0.05), w.rope_length)
            np.linalg.cholesky(self.ukf.P)  # the next frame's sigma points need it
        except np.linalg.LinAlgError:
            # The spread collapsed (a violent hit, a rope wound to nothing): start the filter
            # again from this measurement, keeping its pivot and length as the prior.
            x = self.ukf.x
            self.ukf.x = np.concatenate([z, np.zeros(3), [x[6], max(x[7], 0.05)]])
            self.ukf.P = self._prior.copy()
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
