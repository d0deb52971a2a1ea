"""The emitter localizer against closed forms: bearings, angle wrap, batch MLE, Fisher info."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.tasks.emitter.localizer import (
    LocalizerParams,
    bearing,
    fisher_information,
    localize,
    measure_bearing,
    measurement_information,
    negative_log_likelihood,
    prior_state,
    update,
    wrap_angle,
)

SIGMA = math.radians(10.0)
EXACT = {"step_tolerance": 1e-9, "relative_step_tolerance": 0.0}
NO_PRIOR = LocalizerParams((0.0, 2000.0), (0.0, 0.0, 0.0), SIGMA, **EXACT)
PAPER_PRIOR = LocalizerParams.from_prior((0.0, 2000.0), np.diag([100.0**2, 300.0**2]), SIGMA)


def _arrays(*values):
    return tuple(np.asarray(v, dtype=np.float64) for v in values)


def test_wrap_angle_at_plus_minus_pi():
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(math.pi - 1e-9) == pytest.approx(math.pi - 1e-9)
    np.testing.assert_allclose(
        wrap_angle([3 * math.pi / 2, -3 * math.pi / 2, 2 * math.pi, 7 * math.pi]),
        [-math.pi / 2, math.pi / 2, 0.0, -math.pi],
        atol=1e-12,
    )
    # A residual across the seam is small, not ~2 pi.
    assert wrap_angle((math.pi - 0.01) - (-math.pi + 0.01)) == pytest.approx(-0.02)
    assert wrap_angle((-math.pi + 0.01) - (math.pi - 0.01)) == pytest.approx(0.02)


def test_bearing_is_counter_clockwise_from_x():
    np.testing.assert_allclose(
        bearing((1.0, 1.0), [0.0, 2.0, 1.0], [0.0, 1.0, 3.0]),
        [math.pi / 4, math.pi, -math.pi / 2],
    )


def test_noisy_bearings_behind_the_sensor_wrap_and_have_sigma():
    # Emitter due west: the true bearing is pi, on the seam.
    rng = np.random.default_rng(0)
    z = np.array([measure_bearing((-100.0, 0.0), 0.0, 0.0, SIGMA, rng) for _ in range(20_000)])
    assert np.all((z >= -math.pi) & (z < math.pi))
    residual = wrap_angle(z - math.pi)
    assert abs(residual.mean()) < 3 * SIGMA / math.sqrt(z.size)
    assert residual.std() == pytest.approx(SIGMA, rel=0.03)


def test_two_noise_free_bearings_give_the_exact_target():
    target = np.array([400.0, 1500.0])
    sx, sy = _arrays([0.0, 1000.0], [0.0, 0.0])
    z = bearing(target, sx, sy)
    state = localize(sx, sy, z, NO_PRIOR, initial=(0.0, 2000.0))
    np.testing.assert_allclose(state.estimate, target, atol=1e-6)


def test_noise_free_bearings_at_the_prior_mean_stay_exact_with_a_prior():
    target = np.array(PAPER_PRIOR.prior_mean)
    sx, sy = _arrays([0.0, 50.0, 100.0], [0.0, 10.0, 30.0])
    exact = LocalizerParams.from_prior(target, np.diag([100.0**2, 300.0**2]), SIGMA, **EXACT)
    state = localize(sx, sy, bearing(target, sx, sy), exact, initial=(300.0, 1500.0))
    np.testing.assert_allclose(state.estimate, target, atol=1e-6)
    # The default tolerance stops within a thousandth of the RMSE.
    rough = localize(sx, sy, bearing(target, sx, sy), PAPER_PRIOR, initial=(300.0, 1500.0))
    assert np.hypot(*(rough.estimate - target)) < 2e-3 * rough.rmse


def test_covariance_of_two_perpendicular_bearings_is_sigma_r_squared():
    # Sensors south and west of the emitter at range r: I = diag(1, 0) and diag(0, 1) / (sigma r)^2
    # (eq. 10), so with no prior P = (sigma r)^2 * identity (eq. 9).
    r = 1000.0
    target = np.array([0.0, 0.0])
    sx, sy = _arrays([0.0, -r], [-r, 0.0])
    state = localize(sx, sy, bearing(target, sx, sy), NO_PRIOR, initial=(30.0, -40.0))
    np.testing.assert_allclose(state.estimate, target, atol=1e-6)
    np.testing.assert_allclose(state.covariance, (SIGMA * r) ** 2 * np.eye(2), rtol=1e-6, atol=1e-6)
    assert state.rmse == pytest.approx(math.sqrt(2.0) * SIGMA * r, rel=1e-6)


def test_covariance_is_the_inverse_fisher_information_at_the_estimate():
    rng = np.random.default_rng(1)
    target = (80.0, 1900.0)
    sx = np.linspace(0.0, 600.0, 12)
    sy = 0.05 * sx**1.3
    z = np.array([measure_bearing(target, x, y, SIGMA, rng) for x, y in zip(sx, sy, strict=True)])
    state = localize(sx, sy, z, PAPER_PRIOR)
    # Eq. 9-10 written out term by term at the estimate.
    info = np.linalg.inv(np.diag([100.0**2, 300.0**2]))
    for x, y in zip(sx, sy, strict=True):
        dx, dy = state.x - x, state.y - y
        info = info + np.array([[dy * dy, -dx * dy], [-dx * dy, dx * dx]]) / (
            SIGMA**2 * (dx * dx + dy * dy) ** 2
        )
    np.testing.assert_allclose(state.information, info, rtol=1e-9)
    np.testing.assert_allclose(state.covariance, np.linalg.inv(info), rtol=1e-9)
    np.testing.assert_allclose(fisher_information(state.estimate, sx, sy, PAPER_PRIOR), info)
    assert measurement_information(state.estimate, sx, sy, SIGMA).shape == (12, 2, 2)


def test_the_estimate_minimises_eq_7():
    rng = np.random.default_rng(2)
    target = (-120.0, 2300.0)
    sx = 50.0 * np.arange(1, 21) * np.cos(np.linspace(0.0, 1.2, 20))
    sy = 50.0 * np.arange(1, 21) * np.sin(np.linspace(0.0, 1.2, 20))
    z = np.array([measure_bearing(target, x, y, SIGMA, rng) for x, y in zip(sx, sy, strict=True)])
    params = LocalizerParams.from_prior((0.0, 2000.0), np.diag([1e4, 9e4]), SIGMA, **EXACT)
    state = localize(sx, sy, z, params)
    best = negative_log_likelihood(state.estimate, sx, sy, z, params)
    h = 1e-3
    for direction in ((1, 0), (0, 1), (1, 1), (1, -1)):
        step = h * np.asarray(direction, dtype=np.float64)
        plus = negative_log_likelihood(state.estimate + step, sx, sy, z, params)
        minus = negative_log_likelihood(state.estimate - step, sx, sy, z, params)
        assert abs(plus - minus) / (2 * h) < 1e-5  # gradient ~ 0
        assert plus >= best - 1e-12 and minus >= best - 1e-12


def test_prior_state_is_the_prior():
    state = prior_state(PAPER_PRIOR)
    np.testing.assert_allclose(state.estimate, [0.0, 2000.0])
    np.testing.assert_allclose(state.covariance, np.diag([100.0**2, 300.0**2]))
    assert state.rmse == pytest.approx(math.hypot(100.0, 300.0))
    assert state.count == 0


def test_update_is_pure_and_the_warm_start_agrees_with_a_cold_solve():
    rng = np.random.default_rng(3)
    target = (60.0, 1800.0)
    state = prior_state(PAPER_PRIOR)
    for k in range(1, 31):
        x, y = 40.0 * k, 10.0 * k
        before = state
        state = update(state, (x, y, measure_bearing(target, x, y, SIGMA, rng)), PAPER_PRIOR)
        assert before.count == k - 1 and state.count == k
        assert not state.bearings.flags.writeable
    cold = localize(state.sensor_x, state.sensor_y, state.bearings, PAPER_PRIOR)
    assert np.hypot(*(state.estimate - cold.estimate)) < 2e-3 * state.rmse
    np.testing.assert_allclose(state.covariance, cold.covariance, rtol=1e-3)


def test_prior_covariance_must_be_positive_definite():
    with pytest.raises(ValueError):
        LocalizerParams.from_prior((0.0, 0.0), [[1.0, 2.0], [2.0, 1.0]], SIGMA)
