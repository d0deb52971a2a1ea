"""Tetherball DMPs: imitation round trips, eq. 7's attractor and time scaling, the quintics of
Section III-B against their boundary conditions and a direct solve."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.polynomial import polynomial as poly

from shared.tasks.tetherball.dmp import (
    DMPParams,
    basis,
    basis_centres,
    evaluate_polynomial,
    imitate,
    minimum_jerk,
    minimum_jerk_coefficients,
    phase,
    rollout,
    stroke_steps,
)

DT = 1.0 / 240.0  # pybullet's default step
REST = np.array([0.0, 0.3, -0.5])
HIT = np.array([1.2, -0.4, 0.6])
HIT_VELOCITY = np.array([2.0, -1.0, 1.5])  # the arm swings through the hitting posture


def _stroke(dt: float = DT, speed: float = 1.0):
    """Rest -> hitting posture (0.7 s, at speed) -> rest (0.8 s): two quintics, 1.5 s in all,
    ``speed`` times faster."""
    out = minimum_jerk(REST, HIT, 0.7 / speed, dt, qd_end=speed * HIT_VELOCITY)
    back = minimum_jerk(HIT, REST, 0.8 / speed, dt, qd_start=speed * HIT_VELOCITY)
    return tuple(np.concatenate([a[:-1], b]) for a, b in zip(out, back, strict=True))


def _round_trip(params: DMPParams, dt: float = DT, speed: float = 1.0):
    q, qd, qdd = _stroke(dt, speed)
    theta = imitate(params, q, qd, qdd, dt, REST)
    replay = rollout(params, theta, REST, REST, dt)
    return q, theta, replay


# -- imitation (eq. 8) and rollout (eq. 7) ------------------------------------------------------


def test_imitation_with_many_bases_reproduces_the_stroke():
    q, theta, (replay, replay_qd, _) = _round_trip(DMPParams(n_basis=20))
    assert theta.shape == (3, 20)
    assert replay.shape == q.shape == (361, 3)
    # About 0.007 rad, mostly the Euler step's; a sign slip or a lost tau makes it 0.3 rad or more.
    assert np.abs(replay - q).max() < 0.02
    assert np.abs(replay_qd[-1]).max() < 0.05  # at rest again at the stroke's end


def test_four_bases_still_reach_out_and_come_back():
    q, _, (few, few_qd, _) = _round_trip(DMPParams(n_basis=4))
    _, _, (many, _, _) = _round_trip(DMPParams(n_basis=20))
    error_few, error_many = np.abs(few - q).max(), np.abs(many - q).max()
    assert 3.0 * error_many < error_few < 0.15
    excursion = np.abs(q - REST).max(axis=0)
    assert np.all(np.abs(few - REST).max(axis=0) > 0.9 * excursion)  # out to the hit ...
    assert np.all(np.abs(few[-1] - REST) < 0.05 * excursion)  # ... and back to rest
    assert np.abs(few_qd[-1]).max() < 0.3


def test_imitation_round_trip_holds_under_time_scaling():
    # The stroke twice as fast at tau = 2: catches a tau^2 missing from eq. 7 or eq. 8 (at tau = 1
    # it cannot show).
    fast = DMPParams(n_basis=20, tau=2.0)
    q, _, (replay, _, _) = _round_trip(fast, DT / 2.0, speed=2.0)
    assert replay.shape[0] == stroke_steps(fast, DT / 2.0) == 361
    assert np.abs(replay - q).max() < 0.02


def test_theta_is_the_same_for_the_same_stroke_at_any_tau():
    slow, fast = DMPParams(n_basis=6), DMPParams(n_basis=6, tau=2.0)
    q, qd, qdd = _stroke()
    theta_slow = imitate(slow, q, qd, qdd, DT, REST)
    # The same samples at twice the speed: velocities x2, accelerations x4, half the step.
    theta_fast = imitate(fast, q, 2.0 * qd, 4.0 * qdd, DT / 2.0, REST)
    np.testing.assert_allclose(theta_fast, theta_slow, rtol=1e-10, atol=1e-9)


def test_tau_runs_the_same_positions_twice_as_fast():
    rng = np.random.default_rng(3)
    theta = rng.normal(0.0, 5.0, size=(3, 4))
    slow = rollout(DMPParams(), theta, REST, HIT, 2.0 * DT)
    fast = rollout(DMPParams(tau=2.0), theta, REST, HIT, DT)
    np.testing.assert_allclose(fast[0], slow[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast[1], 2.0 * slow[1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast[2], 4.0 * slow[2], rtol=0, atol=1e-9)


def test_a_step_is_semi_implicit_euler_on_eq_7():
    params = DMPParams(tau=1.5, alpha=4.0, beta=0.7, n_basis=3)
    theta = np.array([[2.0, -1.0, 0.5]])
    q0, qd0, g, dt = np.array([0.2]), np.array([-0.4]), np.array([1.0]), 0.01
    q, qd, qdd = rollout(params, theta, q0, g, dt, qd0=qd0, n_steps=2)
    f0 = basis(params, 1.0)[0] @ theta[0]  # z(0) = 1
    qdd0 = 1.5**2 * (4.0 * (0.7 * (g - q0) - qd0 / 1.5) + f0)
    np.testing.assert_allclose(qdd[0], qdd0, rtol=1e-12)
    np.testing.assert_allclose(qd[1], qd0 + dt * qdd0, rtol=1e-12)
    np.testing.assert_allclose(q[1], q0 + dt * (qd0 + dt * qdd0), rtol=1e-12)  # the new velocity


def test_zero_theta_creeps_to_the_goal_without_overshoot():
    params = DMPParams()
    q, qd, _ = rollout(params, np.zeros(12), REST, HIT, DT, n_steps=int(20.0 / DT))
    np.testing.assert_allclose(q[-1], HIT, atol=1e-6)
    np.testing.assert_allclose(qd[-1], 0.0, atol=1e-6)
    # beta = 1 < alpha / 4: overdamped, so every joint's distance to g only ever shrinks.
    distance = np.abs(q - HIT)
    assert np.all(np.diff(distance, axis=0) <= 1e-12)
    assert not np.allclose(q[stroke_steps(params, DT) - 1], HIT, atol=0.05)  # slow: not in 1.5 s


def test_forcing_is_not_gated_by_the_phase():
    # f = psi^T theta literally (Section IV-A): a constant theta is a constant push, and the
    # joints settle off the goal by theta / (alpha beta). A forcing scaled by z would end at g.
    params = DMPParams()
    push = np.array([1.0, -2.0, 0.5])
    theta = np.repeat(push[:, None], params.n_basis, axis=1)
    q, _, _ = rollout(params, theta, REST, REST, DT, n_steps=int(20.0 / DT))
    np.testing.assert_allclose(q[-1], REST + push / (params.alpha * params.beta), atol=1e-6)


def test_a_flat_theta_is_read_joint_after_joint():
    rng = np.random.default_rng(4)
    theta = rng.normal(size=(3, 4))
    as_matrix = rollout(DMPParams(), theta, REST, HIT, DT, qd0=[0.1, 0.0, -0.2])
    as_vector = rollout(DMPParams(), theta.reshape(-1), REST, HIT, DT, qd0=[0.1, 0.0, -0.2])
    for a, b in zip(as_matrix, as_vector, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(as_matrix[0][0], REST)
    np.testing.assert_array_equal(as_matrix[1][0], [0.1, 0.0, -0.2])
    with pytest.raises(ValueError, match="theta"):
        rollout(DMPParams(), theta.T, REST, HIT, DT)


def test_bases_are_normalised_and_evenly_placed_in_time():
    params = DMPParams(n_basis=5, duration_s=2.0)
    centres, precisions = basis_centres(params)
    np.testing.assert_allclose(-np.log(centres) / params.alpha_z, [0.0, 0.5, 1.0, 1.5, 2.0])
    assert np.all(precisions > 0.0)
    z = phase(params, np.linspace(0.0, 4.0, 200))
    psi = basis(params, z)
    assert psi.shape == (200, 5)
    np.testing.assert_allclose(psi.sum(axis=1), 1.0)
    # Each basis rules at its own centre, and neighbours overlap between centres.
    assert np.array_equal(basis(params, centres).argmax(axis=1), np.arange(5))
    midway = basis(params, np.sqrt(centres[:-1] * centres[1:]))
    assert np.all(midway[np.arange(4), np.arange(4)] > 0.2)
    assert np.all(midway[np.arange(4), np.arange(1, 5)] > 0.2)
    np.testing.assert_allclose(basis(DMPParams(n_basis=1), z), 1.0)


# -- minimum-jerk quintics (Section III-B) -----------------------------------------------------


def test_quintic_meets_its_boundary_conditions_and_a_direct_solve():
    rng = np.random.default_rng(5)
    ends = rng.normal(size=(6, 4))  # q0, q1, v0, v1, a0, a1 for four joints
    duration = 0.85
    c = minimum_jerk_coefficients(ends[0], ends[1], duration, *ends[2:])
    assert c.shape == (6, 4)
    q, qd, qdd = evaluate_polynomial(c, [0.0, duration])
    for value, (start, end) in zip((q, qd, qdd), ends.reshape(3, 2, 4), strict=True):
        np.testing.assert_allclose(value, [start, end], rtol=0, atol=1e-12)
    # The 6 x 6 system of the six conditions, joint by joint.
    rows = []
    for t in (0.0, duration):
        rows.append([t**i for i in range(6)])
        rows.append([i * t ** (i - 1) if i >= 1 else 0.0 for i in range(6)])
        rows.append([i * (i - 1) * t ** (i - 2) if i >= 2 else 0.0 for i in range(6)])
    system = np.array(rows)[[0, 3, 1, 4, 2, 5]]
    np.testing.assert_allclose(np.linalg.solve(system, ends), c, rtol=1e-10, atol=1e-10)


def test_sampled_quintic_lands_on_its_end():
    q, qd, qdd = minimum_jerk(REST, HIT, 0.7, DT, qd_end=HIT_VELOCITY)
    assert q.shape == qd.shape == qdd.shape == (169, 3)
    np.testing.assert_allclose(q[[0, -1]], [REST, HIT], atol=1e-12)
    np.testing.assert_allclose(qd[[0, -1]], [np.zeros(3), HIT_VELOCITY], atol=1e-12)
    np.testing.assert_allclose(qdd[[0, -1]], 0.0, atol=1e-9)
    # Its derivatives are the samples' own: finite differences agree.
    np.testing.assert_allclose(np.gradient(q, DT, axis=0)[1:-1], qd[1:-1], atol=1e-3)
    np.testing.assert_allclose(np.gradient(qd, DT, axis=0)[1:-1], qdd[1:-1], atol=1e-2)
    assert minimum_jerk(0.0, 1.0, 0.5 + 0.5 * DT, DT)[0].shape == (121,)  # only samples inside


def _jerk_integral(coefficients: np.ndarray, duration: float) -> float:
    jerk = poly.polyder(coefficients, 3)
    start, end = poly.polyval([0.0, duration], poly.polyint(poly.polymul(jerk, jerk)))
    return float(end - start)


def test_quintic_has_the_least_jerk_among_curves_with_its_ends():
    # Rest to rest: the integral of jerk^2 is 720 h^2 / T^5. (A cubic between the same rests has
    # less, 144 h^2 / T^5, only by jumping in acceleration at both ends, so the rivals here meet
    # all six conditions.)
    h, duration = 1.3, 0.9
    quintic = minimum_jerk_coefficients(0.0, h, duration)
    least = _jerk_integral(quintic, duration)
    assert least == pytest.approx(720.0 * h**2 / duration**5, rel=1e-10)
    # The degree-7 smoothstep also rests at both ends, its jerk zero there too.
    septic = h * np.array([0, 0, 0, 0, 35, -84, 70, -20]) / duration ** np.arange(8)
    assert _jerk_integral(septic, duration) > 1.05 * least
    # Any bump t^3 (T - t)^3 added keeps the six conditions and costs jerk.
    bump = poly.polymul(poly.polypow([0.0, 1.0], 3), poly.polypow([duration, -1.0], 3))
    for size in (-2.0, -0.2, 0.2, 2.0):
        assert _jerk_integral(poly.polyadd(quintic, size * bump), duration) > least


# -- arguments ---------------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["alpha_z", "alpha", "beta", "tau", "duration_s", "basis_width"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_bad_params_raise(field, value):
    with pytest.raises(ValueError, match=field):
        DMPParams(**{field: value})


@pytest.mark.parametrize("n_basis", [0, -3, 2.5, True])
def test_bad_basis_count_raises(n_basis):
    with pytest.raises(ValueError, match="n_basis"):
        DMPParams(n_basis=n_basis)


def test_bad_arguments_raise():
    params = DMPParams()
    with pytest.raises(ValueError, match="dt"):
        rollout(params, np.zeros((3, 4)), REST, HIT, 0.0)
    with pytest.raises(ValueError, match="g"):
        rollout(params, np.zeros((3, 4)), REST, HIT[:2], DT)
    with pytest.raises(ValueError, match="shape"):
        q = np.zeros((10, 3))
        imitate(params, q, q, q[:-1], DT, REST)
    with pytest.raises(ValueError, match="duration_s"):
        minimum_jerk_coefficients(0.0, 1.0, 0.0)
