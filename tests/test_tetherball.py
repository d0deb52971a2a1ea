"""Tetherball's world and hand-crafted side: the rope's winding geometry, the mechanical model
(eqs. 1-5) against finite differences and against the pybullet world, the pivot UKF, the arm's
kinematics and series-elastic drive, and a turn of the analytical player on the court."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.tasks.tetherball import model
from shared.tasks.tetherball.court import Court, wound_rope
from shared.tasks.tetherball.estimator import PivotUKF
from shared.tasks.tetherball.params import TetherballParams, tetherball_params
from shared.tasks.tetherball.players import AnalyticalPlayer, inverse_kinematics
from shared.tasks.tetherball.rope import (
    advance_rope,
    free_length,
    pivot_point,
    rope_force,
    unwound_rope,
)
from shared.tasks.tetherball.world import TetherballWorld, forward_kinematics

WORLD = TetherballParams()


@pytest.fixture(scope="module")
def sim():
    world = TetherballWorld(WORLD)
    yield world
    world.close()


def orbit(world: TetherballWorld, theta_deg: float = 60.0, sense: float = 1.0) -> None:
    """A steady conical orbit started beside the tie."""
    theta, length = math.radians(theta_deg), WORLD.rope_length
    position = np.array(
        [0.0, length * math.sin(theta), WORLD.pole_height - length * math.cos(theta)]
    )
    omega = math.sqrt(9.81 / (length * math.cos(theta)))
    velocity = np.array([-sense * omega * length * math.sin(theta), 0.0, 0.0])
    for player in (0, 1):
        world.set_arm(player, np.asarray(WORLD.rest_posture))
    world.set_ball(position, velocity, unwound_rope(WORLD))


# -- the rope ----------------------------------------------------------------------------------


def circle(turns: float, radius: float, height: float, start: float, n: int) -> np.ndarray:
    angles = start + np.linspace(0.0, turns * math.tau, n)
    return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(n, height)], 1)


def test_a_ball_going_round_winds_the_rope_and_retraces_it_exactly():
    start = WORLD.tie_azimuth
    rope = unwound_rope(WORLD)
    for position in circle(1.5, 0.6, 0.9, start, 600):
        rope = advance_rope(WORLD, rope, position)
    # Wound to where the rope leaves the pole for the ball: its tangent point, acos(r / rho)
    # short of the ball's azimuth (winding starts once the ball passes the tie's tangent).
    assert rope.windings == pytest.approx(1.5 - math.acos(WORLD.pole_radius / 0.6) / math.tau)
    # The arc laid on the pole at the free rope's slope: r psi / sin(theta) of rope used.
    assert rope.wound_length > WORLD.pole_radius * abs(rope.psi)
    assert rope.pivot_height < WORLD.pole_height
    assert free_length(WORLD, rope) == pytest.approx(WORLD.rope_length - rope.wound_length)
    wound_height = rope.pivot_height
    for position in circle(-1.5, 0.6, 0.9, start + 1.5 * math.tau, 600):
        rope = advance_rope(WORLD, rope, position)
    assert rope.psi == 0.0 and rope.wound_length == 0.0
    assert rope.pivot_height == WORLD.pole_height > wound_height


def test_the_rope_winds_the_other_way_for_a_clockwise_ball():
    rope = unwound_rope(WORLD)
    for position in circle(-1.0, 0.6, 0.9, WORLD.tie_azimuth, 400):
        rope = advance_rope(WORLD, rope, position)
    assert rope.windings == pytest.approx(-1.0 + math.acos(WORLD.pole_radius / 0.6) / math.tau)


def test_the_rope_pulls_only_when_taut():
    rope = unwound_rope(WORLD)
    tie = pivot_point(WORLD, rope)
    slack = tie + np.array([0.0, 0.5, -0.5])
    assert np.all(rope_force(WORLD, rope, slack, np.zeros(3)) == 0.0)
    direction = np.array([0.0, 0.6, -0.8])
    taut = tie + direction * (WORLD.rope_length + 0.002)
    force = rope_force(WORLD, rope, taut, np.zeros(3))
    assert force @ direction == pytest.approx(-WORLD.rope_stiffness * 0.002, rel=1e-6)


# -- the mechanical model (eqs. 1-5) -----------------------------------------------------------


def test_the_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.array(
            [
                rng.uniform(0.5, 1.3),
                rng.uniform(-3, 3),
                rng.uniform(0.4, 1.1),
                rng.uniform(1.0, 1.5),
            ]
        )
        qd = rng.normal(size=4)
        eps = 1e-6
        numeric = np.stack(
            [
                (model.cartesian(q + eps * e) - model.cartesian(q - eps * e)) / (2 * eps)
                for e in np.eye(4)
            ],
            axis=1,
        )
        assert np.allclose(model.jacobian(q), numeric, atol=1e-6)
        jdot = (model.jacobian(q + eps * qd) - model.jacobian(q - eps * qd)) / (2 * eps) @ qd
        assert np.allclose(model.jacobian_dot_qd(q, qd), jdot, atol=1e-5)


def test_without_winding_the_model_conserves_energy():
    state = model.ModelState(np.array([1.0, 0.0, 1.0, 1.5]), np.array([0.3, 3.0, 0.0, 0.0]), 0.0)
    positions, velocities = model.predict(state, WORLD.pole_radius, 1.5)

    def energy(p: np.ndarray, v: np.ndarray) -> np.ndarray:
        return 0.5 * np.sum(v * v, axis=-1) + model.GRAVITY * p[..., 2]

    e = energy(positions, velocities)
    assert np.ptp(e) < 1e-4 * abs(e[0])
    assert np.allclose(np.linalg.norm(positions - [0, 0, 1.5], axis=1), 1.0, atol=1e-6)


def test_winding_follows_the_nonholonomic_constraints():
    r, sigma = WORLD.pole_radius, 1.0
    y = np.array([1.0, 0.0, 1.0, 1.5, 0.0, 3.5, 0.0, 0.0])
    state = model.state_from_ball(
        model.cartesian(y[:4]), model.jacobian(y[:4]) @ y[4:], 1.5, sigma, r
    )
    accel = model.accelerations(state.q, state.qd, sigma, r)
    A, A_dot_qd = model.constraints(state.q, state.qd, sigma, r)
    assert np.allclose(A @ state.qd, 0.0, atol=1e-9)  # eq. 2 holds for the fitted rates
    assert np.allclose(A @ accel + A_dot_qd, 0.0, atol=1e-8)  # and keeps holding
    assert state.qd[2] < 0 and state.qd[3] < 0  # winding on: shorter rope, lower pivot


def test_a_prediction_that_leaves_the_models_domain_stops_there():
    # A state the analytical player planned from (a ball estimated just above a pivot
    # estimated at the floor, spinning at 270 rad/s): a Runge-Kutta stage sends phi to
    # infinity, where math.sin raises. The prediction ends before it instead.
    state = model.ModelState(
        np.array([2.9116250268628203, 0.16031694364659316, 0.4251609854719105, 0.0]),
        np.array([3.2109330267988914, -268.64187654004354, 0.0, 0.0]),
        0.0,
    )
    with np.errstate(all="ignore"):
        positions, velocities = model.predict(
            state, WORLD.pole_radius, 1.6, 1.0 / 60.0, winding_angle=-1.4104793831483033
        )
    assert len(positions) < round(1.6 * 60)
    assert np.all(np.isfinite(positions)) and np.all(np.isfinite(velocities))


def test_the_model_predicts_the_pybullet_ball(sim):
    orbit(sim)
    for _ in range(240):
        sim.step([None, None])
    position, velocity = sim.ball_state()
    sigma = math.copysign(1.0, sim.rope.psi)
    state = model.state_from_ball(
        position, velocity, sim.rope.pivot_height, sigma, WORLD.pole_radius
    )
    predicted, _ = model.predict(state, WORLD.pole_radius, 0.5)
    actual = []
    for _ in range(len(predicted)):
        sim.step([None, None])
        actual.append(sim.ball_state()[0])
    error = np.linalg.norm(predicted - np.array(actual), axis=1)
    # Close, not equal: the model ignores the pole's radius, the rope's stretch and drag.
    assert error[-1] < 0.05
    assert error[-1] > 1e-4


# -- the pivot UKF -----------------------------------------------------------------------------


def test_the_ukf_tracks_the_unseen_pivot_height(sim):
    orbit(sim)
    rng = np.random.default_rng(3)
    position, _ = sim.ball_state()
    ukf = PivotUKF(WORLD, position, WORLD.pole_height - 0.1, WORLD.rope_length)
    errors = []
    every = int(round(1 / (WORLD.camera_rate * WORLD.time_step)))
    for k in range(int(2.5 / WORLD.time_step)):
        sim.step([None, None])
        if k % every == every - 1:
            ukf.update(sim.ball_state()[0] + WORLD.camera_noise * rng.normal(size=3))
            errors.append(abs(ukf.pivot_height - sim.rope.pivot_height))
    assert sim.rope.pivot_height < WORLD.pole_height - 0.1  # the rope did wind
    assert max(errors[-20:]) < 0.03
    assert ukf.winding.windings == pytest.approx(sim.rope.windings, abs=0.05)


def test_the_ukf_follows_a_hit_without_losing_the_pivot(sim):
    """A hit reverses the ball in one step, which the process model knows nothing of: the
    filter must follow it within a few frames and keep its pivot height."""
    orbit(sim)
    rng = np.random.default_rng(4)
    every = int(round(1 / (WORLD.camera_rate * WORLD.time_step)))
    position, _ = sim.ball_state()
    ukf = PivotUKF(WORLD, position, WORLD.pole_height - 0.1, WORLD.rope_length)

    def watch(seconds: float) -> list[tuple[float, float]]:
        errors = []
        for k in range(int(seconds / WORLD.time_step)):
            sim.step([None, None])
            if k % every == every - 1:
                ball, velocity = sim.ball_state()
                ukf.update(ball + WORLD.camera_noise * rng.normal(size=3))
                errors.append(
                    (
                        abs(ukf.pivot_height - sim.rope.pivot_height),
                        float(np.linalg.norm(ukf.velocity - velocity)),
                    )
                )
        return errors

    watch(1.0)
    ball, velocity = sim.ball_state()
    sim.set_ball(ball, -velocity, sim.rope)  # the paddle's hit, as a sudden reversal
    after = watch(1.0)
    assert max(e[0] for e in after) < 0.1  # the pivot is not bent to explain the hit
    assert max(e[1] for e in after[5:]) < 0.5  # and the velocity is found again in 0.2 s
    assert after[0][1] > 1.0  # (the hit did surprise it)


# -- the arms ----------------------------------------------------------------------------------


def test_kinematics_match_pybullet_and_ik_inverts_them(sim):
    rng = np.random.default_rng(1)
    for player in (0, 1):
        for _ in range(3):
            q = 0.6 * rng.uniform(WORLD.joint_lower, WORLD.joint_upper)
            sim.set_arm(player, q)
            assert np.allclose(
                sim.paddle_centre(player), forward_kinematics(WORLD, player, q), atol=1e-6
            )
        target = np.array([0.8 if player else -0.8, 0.1, 0.9])
        q = inverse_kinematics(WORLD, player, target)
        assert np.allclose(forward_kinematics(WORLD, player, q), target, atol=1e-6)
        far = np.array([0.0, 0.0, 3.0])  # out of reach: the nearest posture within the limits
        q = inverse_kinematics(WORLD, player, far)
        assert np.all(q >= np.asarray(WORLD.joint_lower) - 1e-12)
        assert np.all(q <= np.asarray(WORLD.joint_upper) + 1e-12)


def test_the_series_elastic_arm_holds_rest_but_lags_a_fast_stroke(sim):
    rest = np.asarray(WORLD.rest_posture)
    orbit(sim)
    sim.set_ball(np.array([0.0, 0.3, 0.4]), np.zeros(3), unwound_rope(WORLD))
    for _ in range(240):
        sim.step([(rest, np.zeros(4)), None])
    q, _ = sim.joint_state(0)
    assert np.max(np.abs(q - rest)) < 0.01  # gravity compensation plus the spring's preload
    target = rest + np.array([0.8, 0.6, -0.8, 0.4])
    errors = []
    steps = int(0.4 / WORLD.time_step)
    for k in range(steps):
        s = (k + 1) / steps
        blend = 10 * s**3 - 15 * s**4 + 6 * s**5
        rate = (30 * s**2 - 60 * s**3 + 30 * s**4) / 0.4
        sim.step([(rest + blend * (target - rest), rate * (target - rest)), None])
        q, _ = sim.joint_state(0)
        errors.append(np.max(np.abs(q - (rest + blend * (target - rest)))))
    # The springs make tracking imperfect (what the learned player can compensate) ...
    assert max(errors) > 0.05
    for _ in range(480):
        sim.step([(target, np.zeros(4)), None])
    q, _ = sim.joint_state(0)
    assert np.max(np.abs(q - target)) < 0.02  # ... but it settles where it was asked to


# -- the court ---------------------------------------------------------------------------------


def test_a_thrown_ball_reaches_the_analytical_player_and_is_judged():
    court = Court(WORLD)
    try:
        outcomes, aimed = [], 0
        for seed in range(10):
            court.throw(np.random.default_rng(seed), toward=0)
            context = court.context()
            assert context.shape == (8,) and np.all(np.isfinite(context))
            player = AnalyticalPlayer(WORLD, 0)
            result = court.play_turn(0, player)
            assert result.outcome in ("hit", "wrong_direction", "miss")
            assert result.min_distance >= 0.0 and result.jerk >= 0.0
            outcomes.append(result.outcome)
            aimed += player.hit_point is not None
        assert aimed >= 7  # the model found an interception in the plane to aim at
        assert outcomes.count("hit") >= 2  # it hits about half of the throws
        court.throw(np.random.default_rng(0), toward=0)
        first = court.play_turn(0, AnalyticalPlayer(WORLD, 0))
        court.throw(np.random.default_rng(0), toward=0)
        again = court.play_turn(0, AnalyticalPlayer(WORLD, 0))
        assert first == again  # seeded throws and camera noise: the same turn
    finally:
        court.close()


def test_a_wound_rope_is_a_single_helix():
    rope = wound_rope(WORLD, -1.0, math.radians(60))
    assert rope.windings == pytest.approx(-1.0)
    expected = WORLD.pole_radius * math.tau / math.sin(math.radians(60))
    assert rope.wound_length == pytest.approx(expected)


def test_world_parameters_are_checked():
    assert tetherball_params({"rope_length": 1.0}).rope_length == 1.0
    with pytest.raises(ValueError, match="unknown"):
        tetherball_params({"rope_lenght": 1.0})
    with pytest.raises(ValueError, match="world must be a table"):  # e.g. JSON TOML can't read
        tetherball_params('{"rope_length": 1.0}')  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pole_radius"):
        TetherballParams(pole_radius=0.0)
    with pytest.raises(ValueError, match="rest_posture"):
        TetherballParams(rest_posture=(0.0, 0.0, 3.0, 0.0))
