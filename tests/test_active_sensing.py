"""The active-sensing task: its estimators against closed forms and filterpy, the world's
kick and detections, the env contract, the eq. 6 features and the hand-tuned strategies."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter

from shared.tasks.active_sensing import ACTIVE_SENSING, ENV_ID, HARD_ENV_ID
from shared.tasks.active_sensing import estimators as est
from shared.tasks.active_sensing.contact import terminal_reward
from shared.tasks.active_sensing.env import OBS_BEARINGS, OBS_DIM
from shared.tasks.active_sensing.features import (
    EQ6,
    EQ6_OPPONENT,
    distance_intervals,
    eq6_features,
    eq6_opponent_features,
)
from shared.tasks.active_sensing.handcrafted import PanningPolicy, PointingPolicy
from shared.tasks.active_sensing.opponent import (
    FAR,
    Opponent,
    OpponentInfo,
    hides,
    opponent_walk,
    roll_free,
    view_clearance,
)
from shared.tasks.active_sensing.params import WorldParams, world_params
from shared.tasks.active_sensing.world import detect, roll_kick
from tests.fakes import check_env_without_warnings

WORLD = WorldParams()


# -- estimators ------------------------------------------------------------------------------


def test_imm_matches_filterpy_step_by_step():
    """Our stacked IMM against filterpy's IMMEstimator on the same models and measurements."""
    models = est.ball_models(0.125, 60.0, 60.0, 0.3, p_stop=0.1, p_start=0.01)
    rng = np.random.default_rng(3)
    mu0 = np.array([0.3, 0.7])
    ours = est.imm_init(np.array([10.0, -5.0]), np.eye(2) * 100.0, 5.0, mu0)
    filters = []
    for m in range(2):
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x, kf.P = ours.x[m].copy(), ours.P[m].copy()
        kf.F, kf.Q, kf.H = models.F[m], models.Q[m], est.H_POS
        filters.append(kf)
    reference = IMMEstimator(filters, mu0.copy(), models.M)
    for _ in range(25):
        z = np.array([10.0, -5.0]) + rng.normal(size=2) * 4.0
        R = np.diag(rng.uniform(4.0, 30.0, size=2))
        ours = est.imm_predict(ours, models)
        ours, _ = est.imm_update(ours, z, R)
        for kf in reference.filters:
            kf.R = R
        reference.predict()
        reference.update(z)
        x, P = est.imm_estimate(ours)
        np.testing.assert_allclose(x, reference.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(P, reference.P, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(ours.mu, reference.mu, rtol=1e-9)


def test_imm_unseen_ball_grows_uncertain_and_seen_ball_shrinks():
    models = est.ball_models(0.125, 60.0, 60.0, 0.3, p_stop=0.1, p_start=0.01)
    belief = est.imm_init(np.zeros(2), np.eye(2) * 25.0, 5.0, np.array([0.5, 0.5]))
    h0 = est.gaussian_entropy(est.imm_estimate(belief)[1][:2, :2])
    for _ in range(16):
        belief = est.imm_predict(belief, models)
    h_unseen = est.gaussian_entropy(est.imm_estimate(belief)[1][:2, :2])
    belief, _ = est.imm_update(belief, np.zeros(2), np.eye(2) * 4.0)
    h_seen = est.gaussian_entropy(est.imm_estimate(belief)[1][:2, :2])
    assert h_unseen > h0 > h_seen


def test_gaussian_entropy_closed_form():
    sigma = 7.0
    assert est.gaussian_entropy(np.eye(2) * sigma**2) == pytest.approx(
        math.log(2 * math.pi * math.e * sigma**2)
    )


def test_histogram_entropies():
    one_cell = est.Particles(np.zeros((10, 3)), np.full(10, 0.1))
    assert est.pose_entropy(one_cell, 10.0, math.radians(10)) == pytest.approx(0.0)
    poses = np.zeros((8, 3))
    poses[:, 0] = np.arange(8) * 10.0 + 5.0  # eight cells, equal weights
    spread = est.Particles(poses, np.full(8, 1 / 8))
    assert est.pose_entropy(spread, 10.0, math.radians(10)) == pytest.approx(math.log(8))
    # All particles look at the goal from the same angle: no orientation uncertainty.
    same = est.Particles(np.array([[0.0, 0.0, 0.0], [-50.0, 0.0, 0.0]]), np.array([0.5, 0.5]))
    assert est.goal_bearing_entropy(same, np.array([220.0, 0.0]), 0.1) == pytest.approx(0.0)


def test_particle_filter_weights_the_consistent_particle_and_resamples_it():
    rng = np.random.default_rng(0)
    truth = np.array([0.0, 0.0, 0.0])
    poses = np.array([truth, [30.0, 0.0, 0.0], [0.0, 0.0, 0.4]])
    state = est.Particles(poses, np.full(3, 1 / 3))
    landmark = np.array([220.0, 145.0])
    r = float(np.hypot(*landmark))
    b = math.atan2(landmark[1], landmark[0])
    state = est.pf_update(state, landmark, r, b, range_sd=5.0, bearing_sd=math.radians(2))
    assert np.argmax(state.weights) == 0 and state.weights[0] > 0.9
    resampled = est.pf_resample(state, rng)
    assert (resampled.poses == truth).all(axis=1).sum() >= 2
    np.testing.assert_allclose(resampled.weights, 1 / 3)


def test_low_variance_resampling_keeps_counts_proportional():
    weights = np.array([0.5, 0.25, 0.25, 0.0])
    poses = np.repeat(np.arange(4)[:, None] * np.ones((4, 3)), 25, axis=0)
    state = est.Particles(poses, np.repeat(weights, 25) / 25)
    out = est.pf_resample(state, np.random.default_rng(1))
    counts = np.bincount(out.poses[:, 0].astype(int), minlength=4)
    np.testing.assert_array_equal(counts, [50, 25, 25, 0])


def test_circular_mean_across_pi():
    poses = np.array([[0.0, 0.0, math.pi - 0.1], [0.0, 0.0, -math.pi + 0.1]])
    mean = est.pf_mean(est.Particles(poses, np.array([0.5, 0.5])))
    assert abs(abs(mean[2]) - math.pi) < 1e-9


# -- world -----------------------------------------------------------------------------------


def test_kick_straight_at_the_goal_scores_and_a_wide_one_misses():
    ball = np.array([100.0, 0.0])
    assert roll_kick(WORLD, ball, 0.0, 300.0, 0.0).outcome == "goal"
    wide = roll_kick(WORLD, ball, math.radians(30), 300.0, 0.0)
    assert wide.outcome == "miss"
    assert wide.miss_distance == pytest.approx(120 * math.tan(math.radians(30)) - 30, abs=1.0)
    short = roll_kick(WORLD, np.array([0.0, 0.0]), 0.0, 50.0, 0.0)  # rolls ~21 cm
    assert short.outcome == "miss" and short.miss_distance == pytest.approx(199, abs=2)


def test_curving_ground_bends_the_ball():
    straight = roll_kick(WORLD, np.array([0.0, 0.0]), 0.0, 300.0, 0.0)
    bent = roll_kick(WORLD, np.array([0.0, 0.0]), 0.0, 300.0, 40.0)
    assert straight.outcome == "goal" and bent.end[1] > straight.end[1] + 8


def test_terminal_rewards():
    assert terminal_reward("goal", 0.0) == 4.0
    assert terminal_reward("miss", 0.0) == pytest.approx(1.5)
    assert terminal_reward("miss", 50.0) == pytest.approx(0.1)
    assert terminal_reward("miss", 120.0) == pytest.approx(0.1)
    assert terminal_reward("failed_grab", 0.0) == terminal_reward("lost", 0.0) == -5.0


def test_camera_sees_only_inside_the_view_and_a_close_ball_hides_the_landmarks():
    rng = np.random.default_rng(0)
    world = WorldParams(detect_prob=1.0)
    positions = np.vstack([[[60.0, 0.0]], world.landmarks()])
    pose = np.array([0.0, 0.0, 0.0])
    seen = {d.target for d in detect(world, pose, 0.0, 0.0, positions, np.ones(9, bool), rng)}
    assert 0 in seen and 7 in seen  # the ball and the opponent goal, straight ahead
    assert 8 not in seen  # the own goal is behind
    close = positions.copy()
    close[0] = (30.0, 0.0)
    tilt = math.atan2(world.ball_radius - world.camera_height, 30.0)  # looking down at the ball
    seen = {d.target for d in detect(world, pose, 0.0, tilt, close, np.ones(9, bool), rng)}
    assert seen == {0}


def test_world_params_reject_unknown_and_bad_values():
    with pytest.raises(ValueError, match="unknown world parameters"):
        world_params({"walk_sped": 3})
    with pytest.raises(ValueError, match="world must be a table"):
        world_params('{"walk_speed": 3}')  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="walk_speed"):
        world_params({"walk_speed": -1})


# -- the env ---------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [ENV_ID, HARD_ENV_ID])
def test_check_env(env_id):
    check_env_without_warnings(env_id)


def test_same_seed_same_episode():
    def run(seed: int) -> list:
        env = gym.make(ENV_ID)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for t in range(30):
            obs, reward, terminated, truncated, _ = env.step(t % 9)
            out.append(np.append(obs, reward))
            if terminated or truncated:
                break
        return out

    a, b = run(5), run(5)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, run(6), strict=False))


def test_a_ball_under_the_chin_is_grabbed_and_kicked():
    env = gym.make(ENV_ID, world={"init_pose_sd": 0.01, "init_heading_sd_deg": 0.01})
    outcomes = set()
    for seed in range(5):
        env.reset(seed=seed, options={"robot": (100.0, 0.0, 0.0), "ball": (117.0, 0.0)})
        for _ in range(6):
            _, reward, terminated, _, info = env.step(0)
            if terminated:
                break
        assert terminated and info["outcome"] in ("goal", "miss"), info["outcome"]
        outcomes.add(info["outcome"])
        assert reward > 0
    assert "goal" in outcomes


def test_looking_away_loses_the_ball():
    env = gym.make(ENV_ID)
    lost = 0
    for seed in range(10):
        env.reset(seed=seed)
        for _ in range(40):
            _, _, terminated, truncated, info = env.step(8)  # the own goal, all the time
            if terminated or truncated:
                break
        lost += info["outcome"] == "lost"
    assert lost >= 5


def test_episode_outcomes_are_judged():
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (OBS_DIM,)
    for _ in range(120):
        obs, reward, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            break
    outcome = ACTIVE_SENSING.outcome(terminated, truncated, info, 0.0)
    assert outcome.label in ("goal", "miss", "failed_grab", "lost", "timeout")
    assert outcome.success == (outcome.label == "goal")


# -- features --------------------------------------------------------------------------------


def test_distance_tiling():
    np.testing.assert_array_equal(
        distance_intervals(np.array([10.0, 22.0, 27.0, 70.0])), [[0, 0], [1, 0], [1, 1], [5, 5]]
    )


def test_eq6_features_give_each_action_its_own_324_weights():
    env = gym.make(ENV_ID)
    obs = np.stack([env.reset(seed=s)[0] for s in range(4)])
    phi = eq6_features(obs)
    assert phi.shape == (4, 9, EQ6.n_features) and EQ6.n_features == 324
    for a in range(9):
        outside = np.delete(phi[:, a], np.s_[a * 36 : (a + 1) * 36], axis=1)
        assert not outside.any()
        # The constant feature of the two tilings sums to one per action.
        assert phi[:, a, a * 36 + 5 : (a + 1) * 36 : 6].sum(axis=1) == pytest.approx(1.0)
    neck = phi[0, 3, 3 * 36 : 4 * 36].reshape(6, 6)[:, 4].sum()
    bearing = np.clip(obs[0, OBS_BEARINGS][3], -math.radians(88), math.radians(88))
    assert neck == pytest.approx(abs(bearing - obs[0, 6]), rel=1e-6)
    with pytest.raises(ValueError):
        eq6_features(obs[:, :5])


# -- hand-tuned strategies -------------------------------------------------------------------


def _obs(distance: float, h_bp: float, bearings: list[float], pan: float = 0.0) -> np.ndarray:
    obs = np.zeros(OBS_DIM, np.float32)
    obs[0], obs[5], obs[6] = distance, h_bp, pan
    obs[OBS_BEARINGS] = bearings
    return obs


BEARINGS = [0.0, 0.3, -0.1, 0.9, -2.0, 2.5, -2.9, 0.5, 3.1]


def test_pointing_alternates_between_the_two_landmarks_nearest_ahead():
    rng = np.random.default_rng(0)
    policy = PointingPolicy(threshold=1.0)
    assert policy.act(_obs(100, 0.5, BEARINGS), rng) == 0
    assert policy.act(_obs(100, 1.5, BEARINGS), rng) == 2  # |-0.1|
    assert policy.act(_obs(100, 1.5, BEARINGS), rng) == 1  # |0.3|
    assert policy.act(_obs(20, 1.5, BEARINGS), rng) == 0  # close: only the ball


def test_panning_sweeps_every_landmark_in_reach_then_returns_to_the_ball():
    rng = np.random.default_rng(0)
    policy = PanningPolicy(threshold=1.0)
    sweep = [policy.act(_obs(100, 1.5 if i == 0 else 0.0, BEARINGS), rng) for i in range(6)]
    # Every landmark within pan reach (88 + 28.45 degrees), in bearing order, then the ball.
    assert sweep == [4, 2, 1, 7, 3, 0]


# -- the opponent experiment -----------------------------------------------------------------


def test_opponent_walks_to_the_ball_kicks_it_once_and_the_ball_bounces_off_the_wall():
    rng = np.random.default_rng(0)
    opponent = Opponent(np.array([0.0, 0.0]), False)
    ball = np.array([40.0, 0.0])
    kicked = None
    for _ in range(20):
        opponent, kicked = opponent_walk(WORLD, opponent, ball, 25.0, 0.125, rng)
        if kicked is not None:
            break
    assert opponent.kicked and kicked is not None and kicked[0] > 0
    assert opponent_walk(WORLD, opponent, ball, 25.0, 0.125, rng)[1] is None  # once only
    position, velocity = roll_free(WORLD, np.array([219.0, 0.0]), np.array([200.0, 0.0]), 0.1)
    assert position[0] < WORLD.half_length and velocity[0] < 0  # bounced back, slower
    assert abs(velocity[0]) < 200.0 * 0.7


def test_a_body_in_the_line_of_sight_hides_the_ball():
    viewer, ball = np.array([0.0, 0.0]), np.array([100.0, 0.0])
    assert hides(viewer, np.array([50.0, 5.0]), ball, 11.0)
    assert not hides(viewer, np.array([50.0, 15.0]), ball, 11.0)  # beside the line
    assert not hides(viewer, np.array([120.0, 0.0]), ball, 11.0)  # behind the ball
    assert not hides(viewer, np.array([-20.0, 0.0]), ball, 11.0)  # behind the viewer


def test_the_opponent_hides_the_ball_from_the_camera():
    def ball_detections(opponent_at: tuple[float, float]) -> int:
        env = gym.make(ENV_ID, opponent=True).unwrapped
        env.reset(seed=3, options={"robot": [0.0, 0.0, 0.0], "ball": [120.0, 0.0]})
        env._opponent = Opponent(np.array(opponent_at), True)  # kicked: it stands still
        for _ in range(2):
            env.step(0)  # look at the ball
        return int(env._detections[0])

    assert ball_detections((60.0, 0.0)) == 0  # between the robot and the ball
    assert ball_detections((60.0, 60.0)) > 0  # off to the side


def test_negative_information_from_the_view():
    # A ball seen dead centre at 100 cm: no opponent within 100 sin(28.45 deg) of it.
    assert view_clearance(WORLD, 100.0, 0.0) == pytest.approx(100 * math.sin(WORLD.fov / 2))
    assert view_clearance(WORLD, 100.0, WORLD.fov / 2) == 0.0  # at the edge: nothing known
    info = OpponentInfo().saw_ball_alone(40.0).decay(25.0, 0.5)
    assert info.unseen_clearance == pytest.approx(27.5) and info.seen_distance < FAR
    assert info.saw_opponent(12.0).seen_distance == 12.0


def test_opponent_env_contract_and_features():
    check_env_without_warnings(ENV_ID, opponent=True)
    env = gym.make(ENV_ID, opponent=True)
    kicked = False
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        assert obs.shape == (OBS_DIM + 3,)
        for _ in range(60):
            obs, _, terminated, truncated, info = env.step(0)
            kicked |= info["opponent_kicked"]
            if terminated or truncated:
                break
    assert kicked
    phi = eq6_opponent_features(obs[None]).reshape(9, 54, 9)
    np.testing.assert_allclose(phi[..., :6], eq6_features(obs[None]).reshape(9, 54, 6))
    assert EQ6_OPPONENT.n_blocks == EQ6.n_blocks and EQ6_OPPONENT.block_size == 9
    with pytest.raises(ValueError):
        eq6_opponent_features(obs[None, :16])
