"""The analytical player's mechanical model of tetherball (the paper's Section III-A, eqs. 1-5).

The ball is a point mass m at spherical coordinates (theta, phi, l) about a pivot at height h on
the pole's axis (eq. 1, the pole's radius ignored in the horizontal plane; theta here is
measured from the downward vertical, so z = h - l cos(theta)). Winding adds two nonholonomic
velocity constraints (eq. 2): while the rope winds (sigma = +1 counter-clockwise, -1 clockwise,
0 unwound) the free length and the pivot change with the azimuth,

    l' = -sigma r phi' / sin(theta),        h' = -sigma r phi' cos(theta) / sin(theta),

(the paper writes them for one sense and its own sign of h). The Lagrange-d'Alembert equations
(eqs. 3-5) with L = m |x'|^2 / 2 - m g z and those two constraints are solved at each instant
for the four accelerations and the two multipliers as one linear (KKT) system,

    [ M   -A^T ] [q'']   [ -m J^T (J' q') - dU/dq ]
    [ A    0   ] [lam] = [ -A' q'                 ],

with q = (theta, phi, l, h), J = dx/dq, M = m J^T J and A the constraint rows (eq. 4). Without
winding, l and h are held fixed. :func:`predict` integrates this with RK4.

Pure numpy; nothing here knows pybullet.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

GRAVITY = 9.81
MIN_SIN = 0.05  # keep theta off the pole's axis, where the spherical coordinates are singular
MIN_LENGTH = 0.05  # m of free rope below which the model stops (wound up)


@dataclasses.dataclass(frozen=True)
class ModelState:
    """q = (theta, phi, l, h) and q' (rad, m, s); ``sigma`` the sense of winding."""

    q: np.ndarray  # [4]
    qd: np.ndarray  # [4]
    sigma: float


def cartesian(q: np.ndarray) -> np.ndarray:
    """Eq. 1: the ball's position [3] (pole axis at x = y = 0)."""
    theta, phi, length, h = q
    s = math.sin(theta)
    return np.array(
        [length * s * math.cos(phi), length * s * math.sin(phi), h - length * math.cos(theta)]
    )


def jacobian(q: np.ndarray) -> np.ndarray:
    """dx/dq [3, 4]."""
    theta, phi, length, _ = q
    st, ct, sp, cp = math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)
    return np.array([
        [length * ct * cp, -length * st * sp, st * cp, 0.0],
        [length * ct * sp, length * st * cp, st * sp, 0.0],
        [length * st, 0.0, -ct, 1.0],
    ])  # fmt: skip


def jacobian_dot_qd(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """J'(q, q') q' [3]: the ball's acceleration when q'' = 0."""
    theta, phi, length, _ = q
    td, pd, ld, _ = qd
    st, ct, sp, cp = math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)
    square = td * td + pd * pd
    return np.array([
        2 * ld * (ct * cp * td - st * sp * pd) - length * st * cp * square
        - 2 * length * ct * sp * td * pd,
        2 * ld * (ct * sp * td + st * cp * pd) - length * st * sp * square
        + 2 * length * ct * cp * td * pd,
        2 * ld * st * td + length * ct * td * td,
    ])  # fmt: skip


def constraints(
    q: np.ndarray, qd: np.ndarray, sigma: float, r: float
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4's rows A [2, 4] (A q' = 0) and A' q' [2]."""
    theta = q[0]
    st, ct = math.sin(theta), math.cos(theta)
    k = sigma * r
    A = np.array([[0.0, k / st, 1.0, 0.0], [0.0, k * ct / st, 0.0, 1.0]])
    td, pd = qd[0], qd[1]
    A_dot_qd = np.array([-k * ct / (st * st) * td * pd, -k / (st * st) * td * pd])
    return A, A_dot_qd


def accelerations(
    q: np.ndarray, qd: np.ndarray, sigma: float, r: float, mass: float = 1.0
) -> np.ndarray:
    """q'' [4] from eq. 5 and the differentiated constraints."""
    J = jacobian(q)
    M = mass * J.T @ J
    grad_u = mass * GRAVITY * J[2]  # U = m g z, so dU/dq = m g dz/dq
    A, A_dot_qd = constraints(q, qd, sigma, r)
    kkt = np.zeros((6, 6))
    kkt[:4, :4], kkt[:4, 4:], kkt[4:, :4] = M, -A.T, A
    rhs = np.concatenate([-mass * J.T @ jacobian_dot_qd(q, qd) - grad_u, -A_dot_qd])
    return np.linalg.solve(kkt, rhs)[:4]


def winding_sense(angle: float) -> float:
    """The winding sense for a ball ``angle`` rad round the pole from the rope's tie
    (unwrapped): the rope winds once the ball is more than a quarter turn past the tie."""
    return 0.0 if abs(angle) <= math.pi / 2 else math.copysign(1.0, angle)


def _derivative(y: np.ndarray, sigma: float, r: float) -> np.ndarray:
    return np.concatenate([y[4:], accelerations(y[:4], y[4:], sigma, r)])


def predict(
    state: ModelState,
    r: float,
    duration: float,
    dt: float = 1.0 / 240.0,
    until: Callable[[np.ndarray, np.ndarray], bool] | None = None,
    winding_angle: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ball's predicted positions and velocities [n, 3] every ``dt`` over ``duration``,
    stopping early after the first position for which ``until(previous, position)`` holds, or
    where the model leaves its domain (a rope wound to nothing, a non-finite state).

    With ``winding_angle`` (the ball's unwrapped angle from the tie, :func:`winding_sense`)
    the winding sense follows the predicted ball: a rope that unwinds past the tie stops
    shortening, then winds the other way. Without it, ``state.sigma`` holds throughout."""
    y = np.concatenate([state.q, state.qd]).astype(float)
    n = max(1, int(round(duration / dt)))
    positions, velocities = np.empty((n, 3)), np.empty((n, 3))
    previous = cartesian(y[:4])
    sigma = state.sigma if winding_angle is None else winding_sense(winding_angle)
    for i in range(n):
        try:
            k1 = _derivative(y, sigma, r)
            k2 = _derivative(y + 0.5 * dt * k1, sigma, r)
            k3 = _derivative(y + 0.5 * dt * k2, sigma, r)
            k4 = _derivative(y + dt * k3, sigma, r)
        except (ValueError, np.linalg.LinAlgError):
            # A stage left the domain within the step (math.sin of an infinite angle raises,
            # a singular constraint system does not solve): the model cannot go on from here.
            return positions[:i], velocities[:i]
        phi_before = y[1]
        y = y + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if winding_angle is not None:
            winding_angle += float(y[1] - phi_before)
            sigma = winding_sense(winding_angle)
        if not np.all(np.isfinite(y)) or y[2] < MIN_LENGTH:
            return positions[:i], velocities[:i]
        y[0] = min(max(y[0], math.asin(MIN_SIN)), math.pi - math.asin(MIN_SIN))
        positions[i] = cartesian(y[:4])
        velocities[i] = jacobian(y[:4]) @ y[4:]
        if until is not None and until(previous, positions[i]):
            return positions[: i + 1], velocities[: i + 1]
        previous = positions[i]
    return positions, velocities


def state_from_ball(
    position: np.ndarray, velocity: np.ndarray, pivot_height: float, sigma: float, r: float
) -> ModelState:
    """The model's coordinates for a ball seen at ``position`` moving at ``velocity`` under a
    pivot estimated at ``pivot_height``: q' is the least-squares fit of J q' = velocity under
    the winding constraints (two free rates, theta' and phi')."""
    rel = position - np.array([0.0, 0.0, pivot_height])
    length = max(float(np.linalg.norm(rel)), 1e-3)
    theta = math.acos(max(-1.0, min(1.0, -rel[2] / length)))
    theta = min(max(theta, math.asin(MIN_SIN)), math.pi - math.asin(MIN_SIN))
    q = np.array([theta, math.atan2(rel[1], rel[0]), length, pivot_height])
    J = jacobian(q)
    st, ct = math.sin(theta), math.cos(theta)
    # q' = B (theta', phi'): l' and h' follow phi' by eq. 2.
    B = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, -sigma * r / st], [0.0, -sigma * r * ct / st]])
    rates, *_ = np.linalg.lstsq(J @ B, velocity, rcond=None)
    return ModelState(q, B @ rates, float(sigma))
