"""Dynamic Movement Primitives for the tetherball strokes (reps-tetherball, Sections III-B, IV-A/B).

A stroke is one DMP per joint, all sharing one phase z (eq. 7):

    qdd = tau^2 (alpha (beta (g - q) - qd / tau) + f(z, theta)),    zd = -tau alpha_z z,  z(0) = 1

with the forcing term taken literally from the paper, ``f(z, theta) = psi(z)^T theta``, over
normalised Gaussian bases psi. It is *not* multiplied by z (as Ijspeert's original is): with the
paper's alpha_z = 0.8 the phase only falls to exp(-0.8 * 1.5) = 0.30 over a 1.5 s stroke, so a
factor z would not make f vanish anyway, and would only weigh the late bases down. The price is
that f never switches off: past the stroke's end the last basis takes over and the joints
settle at ``g + theta[:, -1] / (alpha beta)``, not at g. Imitation does not make that last
weight small: it is f averaged over the stroke's last stretch, where the arm brakes hard into
its rest posture: with four bases, a 1.5 s rest-hit-rest stroke of about 1 rad gets last
weights near 10, i.e. about 2 rad of offset. Within the stroke the DMP does come back to rest;
after it, hold the last sample instead of running the DMP on.

Time scaling: ``duration_s`` is the stroke's length at tau = 1, in *canonical* time s = tau t.
The bases are placed in canonical time, so a theta keeps its shape under any tau and the stroke
runs for duration_s / tau real seconds. With the paper's tau = 1 the two clocks coincide.

The module also holds the fifth-order (minimum-jerk) polynomials of Section III-B: the
analytical player strokes with them, and the demonstrations the DMPs imitate are made of them.
Numpy only, no state: every number is an argument or a :class:`DMPParams` field.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_STEP_SLACK = 1e-9  # duration / dt within this of a whole number counts as that whole number


@dataclasses.dataclass(frozen=True)
class DMPParams:
    """The DMP of eq. 7, with the paper's Section V constants as defaults."""

    alpha_z: float = 0.8
    """Phase decay rate alpha_z (Section V)."""
    alpha: float = 5.0
    """Damping gain alpha of the transformation system (Section V)."""
    beta: float = 1.0
    """Spring gain beta: the stiffness is alpha * beta (Section V). Below the critical
    beta = alpha / 4, so the bare spring-damper (theta = 0) creeps to g without overshoot."""
    tau: float = 1.0
    """Temporal scaling tau: tau = 2 runs the same stroke twice as fast (Section V)."""
    n_basis: int = 4
    """Gaussian bases per joint; the paper's Fig. 3 finds four best."""
    duration_s: float = 1.5
    """One stroke from rest out to the hitting posture and back to rest, at tau = 1 (s). The
    paper gives no number. 1.5 s leaves about 0.7 s to swing out and 0.8 s to come back, and is
    two time constants of the theta = 0 spring-damper (0.72 s), so the bases, not the spring,
    shape the stroke; check it against the world's ball period once that exists."""
    basis_width: float = 1.0
    """Each basis's full width at half maximum, in units of the spacing (in z) to its next
    centre: 1 makes neighbours cross at half their peak; larger is smoother, smaller sharper."""

    def __post_init__(self) -> None:
        for name in ("alpha_z", "alpha", "beta", "tau", "duration_s", "basis_width"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"DMPParams.{name} must be positive and finite, got {value!r}")
        if isinstance(self.n_basis, bool) or int(self.n_basis) != self.n_basis:
            raise ValueError(f"DMPParams.n_basis must be a whole number, got {self.n_basis!r}")
        if self.n_basis < 1:
            raise ValueError(f"DMPParams.n_basis must be at least 1, got {self.n_basis!r}")


def stroke_steps(params: DMPParams, dt: float) -> int:
    """Samples t_k = k dt, k = 0 .. K, that lie in the stroke [0, duration_s / tau], both ends
    included when the duration is a whole number of steps."""
    _check_dt(dt)
    return int(math.floor(params.duration_s / (params.tau * dt) + _STEP_SLACK)) + 1


def phase(params: DMPParams, t: ArrayLike) -> FloatArray:
    """The phase z(t) = exp(-tau alpha_z t), the exact solution of eq. 7's zd = -tau alpha_z z."""
    return np.exp(-params.tau * params.alpha_z * np.asarray(t, dtype=np.float64))


def basis_centres(params: DMPParams) -> tuple[FloatArray, FloatArray]:
    """The bases' centres c [n_basis] in z and their precisions h [n_basis].

    The centres lie evenly in canonical time over the stroke, first at its start and last at its
    end: c_i = exp(-alpha_z s_i), s_i = linspace(0, duration_s). Evenly in time rather than in z,
    as the phase decays: evenly in z would crowd the stroke's start. Each Gaussian
    exp(-h_i (z - c_i)^2) is ``basis_width`` times its spacing to the next centre wide at half
    maximum (the last one takes its predecessor's spacing).
    """
    s = np.linspace(0.0, params.duration_s, params.n_basis)
    centres = np.exp(-params.alpha_z * s)
    if params.n_basis > 1:
        spacing = -np.diff(centres)
        spacing = np.append(spacing, spacing[-1])
    else:  # one basis normalises to psi = 1; its width is immaterial
        spacing = np.array([1.0 - math.exp(-params.alpha_z * params.duration_s)])
    fwhm = params.basis_width * spacing
    return centres, 4.0 * math.log(2.0) / fwhm**2


def basis(params: DMPParams, z: ArrayLike) -> FloatArray:
    """Normalised Gaussian bases psi(z) [T, n_basis] (rows sum to 1) at phases z [T]."""
    z = np.atleast_1d(np.asarray(z, dtype=np.float64))
    centres, precisions = basis_centres(params)
    log_psi = -precisions * (z[:, None] - centres) ** 2
    # Subtracting the row's maximum keeps the normalisation finite far past the last centre.
    psi = np.exp(log_psi - log_psi.max(axis=1, keepdims=True))
    return psi / psi.sum(axis=1, keepdims=True)


def forcing(params: DMPParams, z: ArrayLike, theta: ArrayLike) -> FloatArray:
    """f(z, theta) = psi(z)^T theta [T, n_joints] (Section IV-A) for theta [n_joints, n_basis]."""
    theta = np.asarray(theta, dtype=np.float64)
    return basis(params, z) @ theta.T


def rollout(
    params: DMPParams,
    theta: ArrayLike,
    q0: ArrayLike,
    g: ArrayLike,
    dt: float,
    qd0: ArrayLike | None = None,
    n_steps: int | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The desired trajectory (q, qd, qdd), each [n_steps, n_joints], of eq. 7 from (q0, qd0).

    ``theta`` is [n_joints, n_basis] or flat, joint after joint (``theta.reshape(-1)``, the
    policy's action vector). The goal rests (gd = 0). Sample k is at t = k dt; ``n_steps``
    defaults to the stroke (:func:`stroke_steps`) and may run past it, where f holds at its last
    weight (the module's note: the joints then drift to g + theta[:, -1] / (alpha beta)).

    The phase is exact; q is integrated with semi-implicit Euler: qdd_k from the state at k,
    then qd_{k+1} = qd_k + dt qdd_k and q_{k+1} = q_k + dt qd_{k+1}. It is stable while dt is
    well below 1 / (tau alpha) (0.2 s at the paper's values), and its steps are the same in
    canonical time for every tau: tau = 2 at dt gives exactly the positions of tau = 1 at 2 dt.
    dt = 1/240 s matches pybullet's default step.
    """
    q0 = _vector(q0, "q0")
    n_joints = q0.size
    g = _vector(g, "g", n_joints)
    qd0 = np.zeros(n_joints) if qd0 is None else _vector(qd0, "qd0", n_joints)
    theta = _theta(params, theta, n_joints)
    n_steps = stroke_steps(params, dt) if n_steps is None else int(n_steps)
    if n_steps < 1:
        raise ValueError(f"n_steps must be at least 1, got {n_steps}")
    _check_dt(dt)

    f = forcing(params, phase(params, dt * np.arange(n_steps)), theta)
    tau, alpha, beta = params.tau, params.alpha, params.beta
    q = np.empty((n_steps, n_joints))
    qd = np.empty((n_steps, n_joints))
    qdd = np.empty((n_steps, n_joints))
    q[0], qd[0] = q0, qd0
    for k in range(n_steps):
        qdd[k] = tau**2 * (alpha * (beta * (g - q[k]) - qd[k] / tau) + f[k])  # eq. 7
        if k + 1 < n_steps:
            qd[k + 1] = qd[k] + dt * qdd[k]
            q[k + 1] = q[k] + dt * qd[k + 1]
    return q, qd, qdd


def imitate(
    params: DMPParams,
    q: ArrayLike,
    qd: ArrayLike,
    qdd: ArrayLike,
    dt: float,
    g: ArrayLike,
    g_dot: ArrayLike | None = None,
    ridge: float = 1e-6,
) -> FloatArray:
    """theta [n_joints, n_basis] of a demonstrated trajectory q, qd, qdd [T, n_joints] (eq. 8).

    The forcing the demonstration needs, f_t = qdd_t / tau^2 - alpha (beta (g - q_t) +
    (gd - qd_t) / tau), is regressed on the bases at the samples' phases (sample k at t = k dt),
    theta = (Psi^T Psi + lambda I)^-1 Psi^T f, all joints in one solve. Pass the demonstration's
    exact qd and qdd where known (a polynomial's derivatives) rather than finite differences.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] < 1:
        raise ValueError(f"q must be [T, n_joints], got shape {q.shape}")
    qd = np.asarray(qd, dtype=np.float64)
    qdd = np.asarray(qdd, dtype=np.float64)
    if qd.shape != q.shape or qdd.shape != q.shape:
        raise ValueError(f"q, qd, qdd must share a shape, got {q.shape}, {qd.shape}, {qdd.shape}")
    n_joints = q.shape[1]
    g = _vector(g, "g", n_joints)
    g_dot = np.zeros(n_joints) if g_dot is None else _vector(g_dot, "g_dot", n_joints)
    _check_dt(dt)
    if not (math.isfinite(ridge) and ridge >= 0.0):
        raise ValueError(f"ridge must be non-negative and finite, got {ridge!r}")

    tau, alpha, beta = params.tau, params.alpha, params.beta
    f = qdd / tau**2 - alpha * (beta * (g - q) + (g_dot - qd) / tau)  # eq. 8
    psi = basis(params, phase(params, dt * np.arange(q.shape[0])))
    gram = psi.T @ psi + ridge * np.eye(params.n_basis)
    return np.linalg.solve(gram, psi.T @ f).T


def minimum_jerk_coefficients(
    q_start: ArrayLike,
    q_end: ArrayLike,
    duration_s: float,
    qd_start: ArrayLike = 0.0,
    qd_end: ArrayLike = 0.0,
    qdd_start: ArrayLike = 0.0,
    qdd_end: ArrayLike = 0.0,
) -> FloatArray:
    """c [6, n_joints] of q(t) = sum_i c_i t^i (Section III-B) meeting position, velocity and
    acceleration at t = 0 and t = duration_s: the minimum-jerk trajectory between them.

    The boundary values broadcast against each other (scalars for all joints at once).
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be positive and finite, got {duration_s!r}")
    ends = (q_start, q_end, qd_start, qd_end, qdd_start, qdd_end)
    q0, q1, v0, v1, a0, a1 = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in ends))
    h, t = q1 - q0, duration_s
    # The three end conditions solved for c3, c4, c5 once c0, c1, c2 meet the start ones.
    c3 = (20.0 * h - (8.0 * v1 + 12.0 * v0) * t - (3.0 * a0 - a1) * t**2) / (2.0 * t**3)
    c4 = (-30.0 * h + (14.0 * v1 + 16.0 * v0) * t + (3.0 * a0 - 2.0 * a1) * t**2) / (2.0 * t**4)
    c5 = (12.0 * h - 6.0 * (v1 + v0) * t + (a1 - a0) * t**2) / (2.0 * t**5)
    return np.stack([q0, v0, 0.5 * a0, c3, c4, c5])


def evaluate_polynomial(
    coefficients: ArrayLike, t: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(q, qd, qdd), each [T, ...], of q(t) = sum_i c_i t^i at times t [T], c [degree + 1, ...]."""
    c = np.asarray(coefficients, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape((-1,) + (1,) * (c.ndim - 1))
    c_d = _derivative(c)
    return _horner(c, t), _horner(c_d, t), _horner(_derivative(c_d), t)


def minimum_jerk(
    q_start: ArrayLike,
    q_end: ArrayLike,
    duration_s: float,
    dt: float,
    qd_start: ArrayLike = 0.0,
    qd_end: ArrayLike = 0.0,
    qdd_start: ArrayLike = 0.0,
    qdd_end: ArrayLike = 0.0,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The minimum-jerk trajectory (q, qd, qdd), each [K + 1, n_joints], sampled at t = k dt.

    The samples are those in [0, duration_s]: a duration that is a whole number of steps puts
    the last on the end, so two strokes join by dropping the first's last sample.
    """
    _check_dt(dt)
    c = minimum_jerk_coefficients(q_start, q_end, duration_s, qd_start, qd_end, qdd_start, qdd_end)
    n_samples = int(math.floor(duration_s / dt + _STEP_SLACK)) + 1
    return evaluate_polynomial(c, dt * np.arange(n_samples))


def _derivative(c: FloatArray) -> FloatArray:
    powers = np.arange(1, c.shape[0]).reshape((-1,) + (1,) * (c.ndim - 1))
    return powers * c[1:]


def _horner(c: FloatArray, t: FloatArray) -> FloatArray:
    out = np.zeros(np.broadcast_shapes(t.shape, c.shape[1:]))
    for coefficient in c[::-1]:
        out = out * t + coefficient
    return out


def _check_dt(dt: float) -> None:
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be positive and finite, got {dt!r}")


def _vector(x: ArrayLike, name: str, size: int | None = None) -> FloatArray:
    v = np.asarray(x, dtype=np.float64)
    if v.ndim != 1 or (size is not None and v.size != size):
        want = "[n_joints]" if size is None else f"[{size}]"
        raise ValueError(f"{name} must be a vector {want}, got shape {v.shape}")
    return v


def _theta(params: DMPParams, theta: ArrayLike, n_joints: int) -> FloatArray:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.size != n_joints * params.n_basis or theta.ndim not in (1, 2):
        raise ValueError(
            f"theta must be [{n_joints}, {params.n_basis}] or flat, got shape {theta.shape}"
        )
    if theta.ndim == 2 and theta.shape != (n_joints, params.n_basis):
        raise ValueError(f"theta must be [{n_joints}, {params.n_basis}], got {theta.shape}")
    return theta.reshape(n_joints, params.n_basis)
