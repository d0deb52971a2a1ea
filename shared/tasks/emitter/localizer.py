"""The emitter localizer of Section III-B/C: bearing model, batch ML estimate, Fisher information.

Pure functions over an explicit :class:`LocalizerState`; nothing here draws randomness except
:func:`measure_bearing`, which takes the caller's generator.

The maximum-likelihood estimate (eq. 7-8) minimises

    J(x) = (x - x0)^T P0^-1 (x - x0) + sum_i (wrap(z_i - h(x, p_i)) / sigma)^2

with Levenberg-Marquardt. Its Gauss-Newton matrix is exactly the Fisher information of eq. 9-10
(prior information plus one rank-one term per bearing), so the covariance returned with the
estimate is the inverse of the matrix the solver already built at the solution. Every sum over
the bearing batch is one vectorised numpy expression; the 2x2 algebra is written out in scalars.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * math.pi
FloatArray = NDArray[np.float64]


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Angle(s) wrapped into [-pi, pi): the angular difference of eq. 7 across the 0/2pi seam."""
    return np.asarray((np.asarray(angle, dtype=np.float64) + math.pi) % TWO_PI - math.pi)


def wrap_scalar(angle: float) -> float:
    """:func:`wrap_angle` for one float, without numpy's per-call overhead."""
    return (angle + math.pi) % TWO_PI - math.pi


def bearing(target: ArrayLike, sensor_x: ArrayLike, sensor_y: ArrayLike) -> FloatArray:
    """Noise-free bearing h(x^t, x^p, 0) of eq. 6, counter-clockwise from the x-axis."""
    tx, ty = np.asarray(target, dtype=np.float64)
    return np.asarray(
        np.arctan2(ty - np.asarray(sensor_y, np.float64), tx - np.asarray(sensor_x, np.float64))
    )


def measure_bearing(
    target: Sequence[float],
    sensor_x: float,
    sensor_y: float,
    bearing_std: float,
    rng: np.random.Generator,
) -> float:
    """One noisy bearing z_k of eq. 6 (w_k ~ N(0, sigma^2)), wrapped into [-pi, pi)."""
    clean = math.atan2(target[1] - sensor_y, target[0] - sensor_x)
    return wrap_scalar(clean + bearing_std * float(rng.standard_normal()))


@dataclass(frozen=True)
class LocalizerParams:
    """The localizer's model: the Gaussian prior (x0^e, P0^e), the bearing noise and LM settings."""

    prior_mean: tuple[float, float]
    """x0^e, metres."""
    prior_information: tuple[float, float, float]
    """(P0^e)^-1 as its (xx, xy, yy) entries, 1/m^2; zeros mean no prior."""
    bearing_std: float
    """sigma of the bearing noise, radians."""
    max_iterations: int = 50
    """Levenberg-Marquardt iterations (accepted or rejected steps) per solve."""
    step_tolerance: float = 1e-3
    """Stop when the proposed LM step is shorter than this, metres..."""
    relative_step_tolerance: float = 1e-3
    """...or shorter than this fraction of the estimate's RMSE sqrt(tr P): far below what the
    estimate is worth, and it saves the slow linear tail of Gauss-Newton at long range."""
    initial_damping: float = 1e-3
    """Marquardt's lambda at the start of each solve."""
    min_range_sq: float = 1.0
    """Floor on the squared estimate-to-sensor range, m^2: keeps eq. 10 finite at r = 0."""

    @classmethod
    def from_prior(
        cls,
        prior_mean: Sequence[float],
        prior_covariance: ArrayLike,
        bearing_std: float,
        **settings: float,
    ) -> LocalizerParams:
        cov = np.asarray(prior_covariance, dtype=np.float64).reshape(2, 2)
        if not np.allclose(cov, cov.T) or np.any(np.linalg.eigvalsh(cov) <= 0.0):
            raise ValueError("prior covariance must be symmetric positive definite")
        info = np.linalg.inv(cov)
        return cls(
            prior_mean=(float(prior_mean[0]), float(prior_mean[1])),
            prior_information=(float(info[0, 0]), float(info[0, 1]), float(info[1, 1])),
            bearing_std=float(bearing_std),
            **settings,  # type: ignore[arg-type]
        )


@dataclass(frozen=True, eq=False)
class LocalizerState:
    """The estimate after k bearings: x_k^e, its Fisher information P_k^-1 and the bearing batch.

    The batch (sensor positions and bearings) is kept because the estimate is a batch MLE: every
    update re-solves over all of it and re-evaluates the Fisher information at the new estimate.
    """

    x: float
    y: float
    info_xx: float
    info_xy: float
    info_yy: float
    sensor_x: FloatArray
    sensor_y: FloatArray
    bearings: FloatArray
    iterations: int = 0
    """LM iterations the last solve took (0 for the prior)."""

    @property
    def estimate(self) -> FloatArray:
        return np.array([self.x, self.y])

    @property
    def information(self) -> FloatArray:
        """P_k^-1 = P0^-1 + sum_i I_i at the estimate (eq. 9-10)."""
        return np.array([[self.info_xx, self.info_xy], [self.info_xy, self.info_yy]])

    @property
    def covariance(self) -> FloatArray:
        """P_k^e (eq. 9)."""
        cxx, cxy, cyy = self.covariance_entries
        return np.array([[cxx, cxy], [cxy, cyy]])

    @property
    def covariance_entries(self) -> tuple[float, float, float]:
        det = self.info_xx * self.info_yy - self.info_xy * self.info_xy
        return self.info_yy / det, -self.info_xy / det, self.info_xx / det

    @property
    def rmse(self) -> float:
        """The estimated RMSE sqrt(tr P_k^e) of eq. 11."""
        det = self.info_xx * self.info_yy - self.info_xy * self.info_xy
        return math.sqrt((self.info_xx + self.info_yy) / det)

    @property
    def count(self) -> int:
        return int(self.bearings.shape[0])


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


def prior_state(params: LocalizerParams) -> LocalizerState:
    """The state before any bearing: x_0^e and P_0^e."""
    ixx, ixy, iyy = params.prior_information
    return LocalizerState(*params.prior_mean, ixx, ixy, iyy, _EMPTY, _EMPTY, _EMPTY)


def measurement_information(
    estimate: ArrayLike,
    sensor_x: ArrayLike,
    sensor_y: ArrayLike,
    bearing_std: float,
    min_range_sq: float = 0.0,
) -> FloatArray:
    """The per-bearing information I_i of eq. 10 at ``estimate``, shape (n, 2, 2)."""
    ex, ey = np.asarray(estimate, dtype=np.float64)
    dx = ex - np.asarray(sensor_x, dtype=np.float64).reshape(-1)
    dy = ey - np.asarray(sensor_y, dtype=np.float64).reshape(-1)
    scale = 1.0 / (bearing_std**2 * np.maximum(dx * dx + dy * dy, min_range_sq) ** 2)
    out = np.empty((dx.shape[0], 2, 2))
    out[:, 0, 0] = scale * dy * dy
    out[:, 0, 1] = out[:, 1, 0] = -scale * dx * dy
    out[:, 1, 1] = scale * dx * dx
    return out


def fisher_information(
    estimate: ArrayLike, sensor_x: ArrayLike, sensor_y: ArrayLike, params: LocalizerParams
) -> FloatArray:
    """P^-1 = P0^-1 + sum_i I_i at ``estimate`` (eq. 9), 2x2."""
    ixx, ixy, iyy = params.prior_information
    total = np.array([[ixx, ixy], [ixy, iyy]])
    per_bearing = measurement_information(
        estimate, sensor_x, sensor_y, params.bearing_std, params.min_range_sq
    )
    return total + per_bearing.sum(axis=0)


def negative_log_likelihood(
    point: ArrayLike,
    sensor_x: ArrayLike,
    sensor_y: ArrayLike,
    bearings: ArrayLike,
    params: LocalizerParams,
) -> float:
    """J(x) of eq. 7 (the log-likelihood up to sign, factor 1/2 and a constant)."""
    px, py = np.asarray(point, dtype=np.float64)
    mx, my = px - params.prior_mean[0], py - params.prior_mean[1]
    ixx, ixy, iyy = params.prior_information
    residual = wrap_angle(np.asarray(bearings, np.float64) - bearing((px, py), sensor_x, sensor_y))
    return float(
        mx * (ixx * mx + ixy * my)
        + my * (ixy * mx + iyy * my)
        + residual @ residual / params.bearing_std**2
    )


def _normal_equations(
    x: float,
    y: float,
    sensor_x: FloatArray,
    sensor_y: FloatArray,
    bearings: FloatArray,
    params: LocalizerParams,
) -> tuple[float, float, float, float, float, float]:
    """J(x), the Gauss-Newton matrix H (= Fisher information) and half the gradient of J."""
    dx = x - sensor_x
    dy = y - sensor_y
    r2 = dx * dx
    r2 += dy * dy
    np.maximum(r2, params.min_range_sq, out=r2)
    residual = bearings - np.arctan2(dy, dx)
    residual += math.pi
    np.remainder(residual, TWO_PI, out=residual)
    residual -= math.pi
    # dh/dx = -dy / r^2, dh/dy = dx / r^2: the rank-one rows of eq. 10 are (1/sigma^2) g g^T.
    gx = dy / r2  # -dh/dx; the sign cancels in H and flips the residual term of b below
    gy = dx / r2
    w = 1.0 / (params.bearing_std * params.bearing_std)
    ixx, ixy, iyy = params.prior_information
    mx = x - params.prior_mean[0]
    my = y - params.prior_mean[1]
    hxx = ixx + w * float(gx @ gx)
    hxy = ixy - w * float(gx @ gy)
    hyy = iyy + w * float(gy @ gy)
    # b = P0^-1 (x - x0) - w sum_i e_i dh_i/dx
    bx = ixx * mx + ixy * my + w * float(residual @ gx)
    by = ixy * mx + iyy * my - w * float(residual @ gy)
    cost = mx * (ixx * mx + ixy * my) + my * (ixy * mx + iyy * my) + w * float(residual @ residual)
    return cost, hxx, hxy, hyy, bx, by


def localize(
    sensor_x: FloatArray,
    sensor_y: FloatArray,
    bearings: FloatArray,
    params: LocalizerParams,
    initial: Sequence[float] | None = None,
) -> LocalizerState:
    """The MLE of eq. 8 over the whole batch by Levenberg-Marquardt, started at ``initial``.

    ``initial`` defaults to the prior mean; the env warm-starts from the previous estimate, which
    one more bearing moves little, so a solve usually takes two or three iterations.
    """
    x, y = params.prior_mean if initial is None else (float(initial[0]), float(initial[1]))
    cost, hxx, hxy, hyy, bx, by = _normal_equations(x, y, sensor_x, sensor_y, bearings, params)
    damping = params.initial_damping
    abs_tol_sq = params.step_tolerance * params.step_tolerance
    rel_tol_sq = params.relative_step_tolerance * params.relative_step_tolerance
    iterations = 0
    while iterations < params.max_iterations:
        iterations += 1
        # tr(H^-1) = (hxx + hyy) / det H: the squared RMSE at the current point.
        det_h = hxx * hyy - hxy * hxy
        tol_sq = max(abs_tol_sq, rel_tol_sq * (hxx + hyy) / det_h) if det_h > 0.0 else abs_tol_sq
        # Marquardt's scaling: (H + lambda diag(H)) delta = -b; the tiny floor keeps a singular H
        # (no prior, one bearing) solvable.
        axx = hxx + damping * max(hxx, 1e-12)
        ayy = hyy + damping * max(hyy, 1e-12)
        det = axx * ayy - hxy * hxy
        step_x = -(ayy * bx - hxy * by) / det
        step_y = -(axx * by - hxy * bx) / det
        if step_x * step_x + step_y * step_y < tol_sq:
            break
        trial = _normal_equations(x + step_x, y + step_y, sensor_x, sensor_y, bearings, params)
        if trial[0] < cost:
            x, y = x + step_x, y + step_y
            cost, hxx, hxy, hyy, bx, by = trial
            damping = max(damping * 0.1, 1e-12)
        else:
            damping *= 10.0
            if damping > 1e12:
                break
    return LocalizerState(x, y, hxx, hxy, hyy, sensor_x, sensor_y, bearings, iterations)


def update(
    state: LocalizerState, measurement: tuple[float, float, float], params: LocalizerParams
) -> LocalizerState:
    """Add the bearing ``(sensor_x, sensor_y, z)``; re-solve, warm-started at the old estimate."""
    sx, sy, z = measurement
    sensor_x = np.append(state.sensor_x, sx)
    sensor_y = np.append(state.sensor_y, sy)
    bearings = np.append(state.bearings, z)
    for array in (sensor_x, sensor_y, bearings):
        array.setflags(write=False)
    return localize(sensor_x, sensor_y, bearings, params, initial=(state.x, state.y))
