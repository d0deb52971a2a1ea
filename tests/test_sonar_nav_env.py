"""``zenrl/SonarNav-v0``: gym contract, sonar and motion models, paper state, RuleNavigation."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pybullet
import pytest

from shared.tasks.sonar_nav import (
    ENV_ID,
    GOAL_SLICE,
    MAX_EPISODE_STEPS,
    N_STATES,
    SONAR_NAV,
    SONAR_SLICE,
    STATE_SLICE,
    RuleNavigationController,
    SonarNavEnv,
    goal_bins,
    overlap_views,
    register_env,
    sonar_bins,
    state_index,
)
from shared.tasks.sonar_nav.env import SonarModel, bump_panels, sonar_pings
from shared.tasks.sonar_nav.world import (
    LAYOUTS,
    ROBOT_RADIUS,
    PersonPath,
    World,
    crossing_segment,
    random_layout,
)
from tests.fakes import check_env_without_warnings

LEFT, STRAIGHT, RIGHT = 0, 1, 2
WALL_GAP = 0.6 - ROBOT_RADIUS  # the start is 0.6 m from the west and north walls
FAR_GAP = 1.8 - ROBOT_RADIUS  # and 1.8 m from the east and south walls


@pytest.mark.parametrize("kwargs", [{}, {"randomize": True}, {"moving_obstacle": True}])
def test_check_env(kwargs):
    check_env_without_warnings(ENV_ID, **kwargs)


def test_registration_task_spec_and_judge():
    register_env()
    register_env()
    assert gym.spec(ENV_ID).max_episode_steps == MAX_EPISODE_STEPS == 100
    assert set(SONAR_NAV.controllers) == {"rule_navigation", "random"}
    assert SONAR_NAV.outcome(True, False, {"outcome": "goal"}, 193.0).success
    assert SONAR_NAV.outcome(True, False, {"outcome": "bump"}, -203.0).label == "bump"
    assert SONAR_NAV.outcome(False, True, {"outcome": "running"}, -50.0).label == "timeout"
    assert not SONAR_NAV.outcome(False, True, {"outcome": "timeout"}, -100.0).success


def _rollout(seed: int, actions, **kwargs):
    env = gym.make(ENV_ID, **kwargs)
    obs, info = env.reset(seed=seed)
    trace = [(obs, info["true_pose"], info["odom_pose"])]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append((obs, info["true_pose"], info["odom_pose"], reward))
        if terminated or truncated:
            break
    env.close()
    return trace


@pytest.mark.parametrize("kwargs", [{}, {"randomize": True, "moving_obstacle": True}])
def test_same_seed_same_trajectory_other_seed_other_trajectory(kwargs):
    actions = [RIGHT, STRAIGHT, RIGHT, LEFT, STRAIGHT, STRAIGHT]
    first, second, other = (_rollout(s, actions, **kwargs) for s in (3, 3, 4))
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    assert first[-1][1] != other[-1][1]


def test_bump_terminates_with_minus_200_and_stops_short_of_the_wall():
    env = gym.make(ENV_ID, layout="empty")
    env.reset(seed=0)
    rewards = []
    terminated = truncated = False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(STRAIGHT)
        rewards.append(reward)
    assert (terminated, truncated, info["outcome"]) == (True, False, "bump")
    assert rewards[-1] == -200.0 and set(rewards[:-1]) == {-1.0}
    assert 7 <= len(rewards) <= 9  # 1.6 m of floor ahead at 0.2 m a move
    # Stopped at the last free pose, within one 2.5 cm substep of the east wall.
    assert 1.8 - ROBOT_RADIUS - 0.03 < info["true_pose"][0] <= 1.8 - ROBOT_RADIUS
    assert info["bump_panels"][0] and info["bump_panels"].sum() == 1
    assert SONAR_NAV.outcome(terminated, truncated, info, sum(rewards)).label == "bump"


def test_bump_panels_face_the_contact():
    assert np.flatnonzero(bump_panels(0.0)).tolist() == [0]
    assert np.flatnonzero(bump_panels(math.pi / 2)).tolist() == [4]
    assert np.flatnonzero(bump_panels(-math.pi / 4)).tolist() == [14]
    assert np.flatnonzero(bump_panels(math.radians(11.25))).tolist() == [0, 1]
    assert not bump_panels(None).any()
    # Heading 30 deg left into the north wall: the contact is at 90 deg - heading.
    env = gym.make(ENV_ID, layout="empty")
    env.reset(seed=1)
    env.step(LEFT)
    info = {"outcome": "running"}
    while info["outcome"] == "running":
        *_, info = env.step(STRAIGHT)
    assert info["outcome"] == "bump"
    bearing = math.pi / 2 - info["true_pose"][2]
    assert info["bump_panels"][round(bearing / math.radians(22.5)) % 16]


def test_time_limit_truncates_and_env_labels_the_last_move():
    env = gym.make(ENV_ID, layout="empty", max_episode_steps=3)
    env.reset(seed=0)
    steps = [env.step(STRAIGHT) for _ in range(3)]
    assert [(s[1], s[2], s[3]) for s in steps] == [(-1.0, False, False)] * 2 + [(-1.0, False, True)]
    assert SONAR_NAV.outcome(False, True, steps[-1][4], -3.0).label == "timeout"
    bare = SonarNavEnv(layout="empty")
    bare.reset(seed=0)
    bare._moves = MAX_EPISODE_STEPS - 1
    assert bare.step(STRAIGHT)[4]["outcome"] == "timeout"
    bare.close()


def test_goal_terminates_with_plus_200():
    env = gym.make(ENV_ID, layout="empty")
    controller = RuleNavigationController()
    obs, _ = env.reset(seed=0)
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(
            controller.act(obs, np.random.default_rng(0))
        )
    assert (reward, terminated, truncated, info["outcome"]) == (200.0, True, False, "goal")
    gx, gy = info["goal"]
    ox, oy, _ = info["odom_pose"]
    assert math.hypot(gx - ox, gy - oy) < 0.15
    assert info["true_goal_distance"] < 0.5


def test_sonar_reads_the_walls_of_the_empty_room():
    env = gym.make(ENV_ID, layout="empty")
    readings = np.array([env.reset(seed=s)[0][SONAR_SLICE] for s in range(15)])
    median = np.median(readings, axis=0)  # the median shrugs off the odd dropout
    # Sensor 0 faces east, 4 north, 8 west, 12 south.
    expected = {0: FAR_GAP, 4: WALL_GAP, 8: WALL_GAP, 12: FAR_GAP}
    for sensor, gap in expected.items():
        assert median[sensor] == pytest.approx(gap, abs=3 * (0.01 + 0.01 * gap)), sensor
    assert readings.min() >= 0.15 and readings.max() <= 4.0
    env.close()


def test_world_ray_and_clearance_geometry():
    world = World()
    world.set_layout(LAYOUTS["paper"])
    origins = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, -0.2]])
    distance, cos_incidence = world.cast_rays(
        origins, np.array([math.pi / 2, -math.pi / 2, 0]), 4.0
    )
    np.testing.assert_allclose(distance, [0.6, 1.8, 0.6], atol=1e-4)  # north, south wall; box
    np.testing.assert_allclose(cos_incidence, 1.0, atol=1e-6)
    glancing = world.cast_rays(np.zeros((1, 2)), np.array([math.radians(80.0)]), 4.0)[1]
    assert glancing[0] == pytest.approx(math.cos(math.radians(10.0)), abs=1e-4)
    # Straight at the box from 0.30 m: the body touches after 0.6 - 0.3 - 0.203 = 0.097 m.
    sweep = world.sweep(0.3, -0.2, 0.0, 0.2)
    assert sweep.fraction * 0.2 <= 0.097 and sweep.contact_direction == pytest.approx(0.0)
    assert world.sweep(0.0, 0.0, math.pi, 0.2).fraction == 1.0
    world.close()
    world.close()


def test_sonar_error_model():
    model = SonarModel()
    rng = np.random.default_rng(0)
    distance = np.full((16, 5), 1.0)
    head_on, glancing = np.ones((16, 5)), np.full((16, 5), 0.2)
    pings = np.concatenate([sonar_pings(distance, head_on, model, rng) for _ in range(300)])
    echoed = pings[pings < 4.0]
    assert echoed.mean() == pytest.approx(1.0, abs=0.005)
    assert echoed.std() == pytest.approx(0.02, rel=0.1)  # 0.01 + 0.01 * 1 m
    assert np.mean(pings == 4.0) == pytest.approx(0.01, abs=0.005)  # whole-sensor dropout
    # Beyond 60 deg incidence each ray bounces away with p = 0.5: all five with 1/32.
    deaf = np.mean(sonar_pings(distance, glancing, model, rng) == 4.0)
    assert deaf < 0.2
    never = SonarModel(specular_prob=1.0)
    assert (sonar_pings(distance, glancing, never, rng) == 4.0).all()
    close, nothing = np.full((16, 5), 0.05), np.full((16, 5), np.inf)
    reliable = SonarModel(dropout_prob=0.0)
    assert (sonar_pings(close, head_on, reliable, rng) == 0.15).all()
    assert (sonar_pings(nothing, head_on, reliable, rng) == 4.0).all()


def test_sonar_and_goal_bins_hand_worked():
    ranges = [0.10, 0.20, 0.34, 0.35, 0.59, 0.60, 4.0]
    assert sonar_bins(ranges).tolist() == [0, 1, 1, 2, 2, 3, 3]
    # The paper's example: robot at (1, 0) heading +x, goal at (1, -1) -> (0, -4).
    assert [int(b) for b in goal_bins(0.0, -1.0)] == [0, -4]
    gx, gy = goal_bins([0.05, 0.10, -0.2, 0.64, 0.99, -1.5], [0.0, -0.29, 0.31, -0.66, 20.0, 0.0])
    assert gx.tolist() == [0, 1, -1, 2, 3, -4]
    assert gy.tolist() == [0, -1, 2, -3, 4, 0]


def test_overlap_views_takes_the_minimum_right_to_left():
    ping1, ping2, ping3 = np.full(16, 4.0), np.full(16, 4.0), np.full(16, 4.0)
    ping1[[0, 2, 4, 8]] = [1.0, 0.5, 0.3, 0.01]  # left view 0..+90; sensor 8 unused
    ping2[[14, 0, 2]] = [0.7, 2.0, 0.4]  # front view -45..+45
    ping3[[12, 14, 0]] = [0.2, 0.9, 3.0]  # right view -90..0
    nine = overlap_views(ping1, ping2, ping3)
    np.testing.assert_allclose(nine, [0.2, 4.0, 0.7, 4.0, 1.0, 4.0, 0.4, 4.0, 0.3])
    batch = overlap_views(
        np.stack([ping1, ping2]), np.stack([ping2, ping2]), np.stack([ping3, ping1])
    )
    np.testing.assert_allclose(batch[0], nine)


def test_state_index_covers_the_table_one_to_one():
    assert N_STATES == 4**7 * 81 == 1_327_104
    assert state_index([0] * 7 + [-4, -4]) == 0
    assert state_index([3] * 7 + [4, 4]) == N_STATES - 1
    assert state_index([1, 0, 0, 0, 0, 0, 0, -4, -3]) == 1 + 4**7
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.integers(0, 4, (5000, 7)), rng.integers(-4, 5, (5000, 2))])
    index = state_index(states)
    assert index.dtype == np.int64 and index.min() >= 0 and index.max() < N_STATES
    assert len(np.unique(index)) == len(np.unique(states, axis=0))
    obs = np.zeros((2, 27), dtype=np.float32)
    obs[:, STATE_SLICE] = states[:2]
    np.testing.assert_array_equal(state_index(obs), index[:2])
    assert isinstance(state_index(states[0]), int)
    with pytest.raises(ValueError):
        state_index([4] * 7 + [0, 0])


def test_observation_layout_and_info():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=0)
    assert obs.shape == (27,) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[GOAL_SLICE], [1.0, -1.0])
    assert obs[7:9].tolist() == [4.0, -4.0]  # 1 m ahead, 1 m to the right
    assert info["state_index"] == state_index(obs)
    assert info["true_pose"] == info["odom_pose"] == (0.0, 0.0, 0.0)
    assert info["true_goal_distance"] == pytest.approx(math.sqrt(2.0))


def test_odometry_drifts_from_the_true_pose():
    errors = np.zeros((20, 6))
    for seed in range(20):
        env = gym.make(ENV_ID, layout="empty")
        env.reset(seed=seed)
        for move in range(6):  # 1.2 m east, short of the wall
            *_, info = env.step(STRAIGHT)
            (tx, ty, _), (ox, oy, _) = info["true_pose"], info["odom_pose"]
            errors[seed, move] = math.hypot(tx - ox, ty - oy)
        env.close()
    mean = errors.mean(axis=0)
    assert mean[-1] > 2.0 * mean[0] and mean[-1] > 0.02


def test_rule_navigation_reaches_the_goal_in_about_ten_moves():
    env = gym.make(ENV_ID)
    controller = RuleNavigationController()
    outcomes, moves = [], []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        controller.reset()
        terminated = truncated = False
        count = 0
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(
                controller.act(obs, np.random.default_rng(0))
            )
            count += 1
        outcomes.append(info["outcome"])
        moves.append(count)
    goals = [m for o, m in zip(outcomes, moves, strict=True) if o == "goal"]
    assert len(goals) >= 17
    assert 6.0 <= np.mean(goals) <= 12.0


def test_random_layouts_keep_start_and_goal_clear():
    rng = np.random.default_rng(0)
    for _ in range(200):
        layout, goal = random_layout(rng)
        assert 0.8 <= math.hypot(*goal) <= 1.6
        assert 1 <= len(layout.boxes) <= 4
        for box in layout.boxes:
            assert box.distance(0.0, 0.0) >= ROBOT_RADIUS + 0.35
            assert box.distance(*goal) >= ROBOT_RADIUS + 0.35
        a, b = crossing_segment(goal)
        person = PersonPath(a, b, 0.3, 0.0)
        assert all(math.dist(person.position(t), (0.0, 0.0)) > 0.403 for t in range(0, 14))


def test_close_is_idempotent_and_clients_do_not_leak():
    client_ids = []
    for _ in range(50):
        env = gym.make(ENV_ID)
        env.reset(seed=0)
        client_ids.append(env.unwrapped._world._cid)
        env.close()
        env.close()
    assert not any(pybullet.getConnectionInfo(physicsClientId=c)["isConnected"] for c in client_ids)


def test_a_yielding_person_waits_instead_of_walking_into_the_robot():
    from shared.tasks.sonar_nav.env import YIELD_DISTANCE
    from shared.tasks.sonar_nav.world import PersonPath

    env = SonarNavEnv(moving_obstacle=True)
    env.reset(seed=0)
    # A person 0.8 m ahead, walking straight at the robot at 0.3 m/s (0.45 m per move).
    env._person = PersonPath((0.8, 0.0), (-0.6, 0.0), 0.3, 0.0)
    env._person_time = 0.0
    waiting = env._person_for_move(0.0, 0.0)
    assert waiting is not None and waiting is not env._person
    assert waiting.position(0.0) == waiting.position(10.0) == (0.8, 0.0)
    far = env._person_for_move(-3.0, 0.0)  # the robot is well out of the way: walk on
    assert far is env._person
    impolite = SonarNavEnv(moving_obstacle=True, person_yields=False)
    impolite.reset(seed=0)
    impolite._person = env._person
    assert impolite._person_for_move(0.0, 0.0) is env._person
    assert YIELD_DISTANCE > 0.4
    env.close()
    impolite.close()


def test_a_start_pose_moves_the_robot_and_keeps_the_goal_in_its_frame():
    env = SonarNavEnv(layout="empty", start=(0.5, -0.5, 90.0), goal=(0.6, 0.0))
    _, info = env.reset(seed=0)
    assert info["true_pose"][:2] == (0.5, -0.5)
    assert info["true_goal_distance"] == pytest.approx(0.6)
    _, _, _, _, info = env.step(1)  # straight ahead: +y in the room when heading 90 deg
    assert info["true_pose"][1] > -0.5 + 0.15 and abs(info["true_pose"][0] - 0.5) < 0.05
    assert info["true_goal_distance"] < 0.45
    with pytest.raises(ValueError, match="start"):
        SonarNavEnv(start=(0.0, 0.0))
    with pytest.raises(ValueError, match="randomize"):
        SonarNavEnv(start=(0.1, 0.0, 0.0), randomize=True)
    env.close()
