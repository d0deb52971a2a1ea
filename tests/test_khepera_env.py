"""``zenrl/KheperaForaging-v0``: gym contract, sensors, gripper, features, module clock, jam."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pybullet
import pytest

from shared.tasks.khepera import (
    ENV_ID,
    JAM_REWARD,
    KHEPERA,
    MAX_EPISODE_STEPS,
    N_MODULES,
    N_STATES,
    HandcraftedSwitch,
    KheperaForagingEnv,
    RandomAdmissible,
    admissible,
    admissible_modules,
    features_of,
    register_env,
    state_index,
    state_indices,
)
from shared.tasks.khepera.arena import ARENA_HALF, BALL_RADIUS, ROBOT_RADIUS, STICK_RADIUS, STICK_XY
from shared.tasks.khepera.features import FeatureParams, StuckWindow, stick_pixels_at, wheel_travel
from shared.tasks.khepera.modules import EXAMINE_GRASP, EXPLORE, GO_TO_STICK
from shared.tasks.khepera.sensors import IR_MAX, N_IR, STICK, WALL, grey_levels, ir_readings
from shared.tasks.khepera.world import World
from tests.fakes import check_env_without_warnings

FAR_BALLS = [(0.15, 0.15), (0.15, -0.15), (-0.15, 0.15)]
TOWARD_STICK = math.atan2(STICK_XY[1], STICK_XY[0])  # seen from the arena's centre


def _episode(env, controller, seed, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    obs, info = env.reset(seed=seed)
    controller.reset()
    trace = [(obs.copy(), info["state_index"])]
    while True:
        obs, reward, terminated, truncated, info = env.step(controller.act(obs, rng))
        trace.append((obs.copy(), reward, info["state_index"], info["sensor_steps"]))
        if terminated or truncated:
            return trace, terminated, truncated, info


@pytest.mark.parametrize("kwargs", [{}, {"tilt_deg": 1.0, "features": {"near_reading": 300.0}}])
def test_check_env(kwargs):
    check_env_without_warnings(ENV_ID, **kwargs)


def test_registration_task_spec_and_judge():
    register_env()
    register_env()
    assert gym.spec(ENV_ID).max_episode_steps == MAX_EPISODE_STEPS == 150
    assert set(KHEPERA.controllers) == {"handcrafted", "random"}
    assert KHEPERA.outcome(True, False, {"outcome": "goal"}, -20.0).success
    assert KHEPERA.outcome(True, False, {"outcome": "jammed"}, -120.0).label == "jammed"
    assert KHEPERA.outcome(False, True, {"outcome": "timeout"}, -150.0).label == "timeout"
    assert not KHEPERA.outcome(False, True, {"outcome": "timeout"}, -150.0).success
    assert KHEPERA.discrete_state is not None and KHEPERA.discrete_state.n_states == N_STATES
    batch = np.array([[1, 0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1, 1]], dtype=np.float32)
    np.testing.assert_array_equal(KHEPERA.discrete_state.index(batch), [1, 127])


def test_same_seed_same_trajectory_other_seed_other_trajectory():
    env = gym.make(ENV_ID)
    first = _episode(env, HandcraftedSwitch(), seed=3)[0]
    _episode(env, HandcraftedSwitch(), seed=11)  # history must not leak into the next trial
    again = _episode(env, HandcraftedSwitch(), seed=3)[0]
    other = _episode(env, HandcraftedSwitch(), seed=4)[0]
    env.close()
    assert len(first) == len(again)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    assert [t[1:] for t in first] != [t[1:] for t in other]


def test_feature_encoding_and_admissibility_by_hand():
    assert N_STATES == 128
    only_always = np.array([1, 0, 0, 0, 0, 0, 0])
    assert state_index(only_always) == 1
    assert state_index(np.ones(7)) == 127
    holding_stick_near = np.array([1, 1, 0, 1, 0, 1, 0], dtype=np.float32)
    assert state_index(holding_stick_near) == 1 + 2 + 8 + 32
    np.testing.assert_array_equal(features_of(43), holding_stick_near > 0)
    for index in range(N_STATES):
        assert state_index(features_of(index)) == index
    np.testing.assert_array_equal(
        state_indices(np.stack([features_of(i) for i in range(N_STATES)])), np.arange(N_STATES)
    )
    with pytest.raises(ValueError):
        features_of(128)
    # Table 2: 1 always; 2 iff stick in view; 3 iff object near and no ball; 4 iff stick near;
    # 5 iff stuck.
    np.testing.assert_array_equal(admissible(only_always), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(admissible(np.array([1, 0, 1, 0, 0, 0, 0])), [1, 0, 1, 0, 0])
    np.testing.assert_array_equal(admissible(np.array([1, 0, 1, 0, 0, 1, 0])), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(admissible(holding_stick_near), [1, 1, 0, 1, 0])
    np.testing.assert_array_equal(admissible(np.array([1, 0, 0, 0, 1, 0, 0])), [1, 0, 0, 0, 1])
    batch = np.stack([only_always, holding_stick_near])
    assert admissible_modules(batch).shape == (2, N_MODULES)
    # The handcrafted switch and the random controller choose admissible modules only.
    rng = np.random.default_rng(0)
    for index in range(1, N_STATES, 2):
        f = features_of(index).astype(np.float32)
        assert admissible_modules(f)[HandcraftedSwitch().act(f, rng)]
        assert admissible_modules(f)[RandomAdmissible().act(f, rng)]
    hand = HandcraftedSwitch()
    assert hand.act(np.array([1, 1, 1, 1, 1, 0, 0]), rng) == 4  # stuck first
    assert hand.act(holding_stick_near, rng) == 3
    assert hand.act(np.array([1, 1, 0, 0, 0, 1, 0]), rng) == GO_TO_STICK
    assert hand.act(np.array([1, 0, 1, 0, 0, 1, 0]), rng) == EXPLORE
    assert hand.act(np.array([1, 0, 1, 0, 0, 0, 0]), rng) == EXAMINE_GRASP


def test_stuck_window_and_wheel_travel():
    params = FeatureParams(stuck_window=4, stuck_distance=0.005, stuck_min_command=0.01)
    window = StuckWindow(params)
    assert not any(window.push(0.004, 0.0) for _ in range(3))  # window not yet full
    assert window.push(0.004, 0.0)  # 16 mm commanded, nothing done
    assert not window.push(0.004, 0.006)  # moved 6 mm within the window
    window.reset()
    assert not any(window.push(0.0, 0.0) for _ in range(8))  # waiting is not stuck
    assert wheel_travel((0, 0, 0), (0.01, 0, 0)) == pytest.approx(0.01)
    assert wheel_travel((0, 0, 0), (0, 0, 0.5)) == pytest.approx(0.5 * 0.052 / 2)  # a turn
    assert wheel_travel((0, 0, 0), (0, 0.01, 0)) == pytest.approx(0.0)  # sliding sideways
    assert stick_pixels_at(0.08) == 15 and stick_pixels_at(0.5) == 2


def test_ir_reads_high_next_to_a_wall_and_about_zero_in_the_open():
    world = World()
    rng = np.random.default_rng(0)
    world.reset((ARENA_HALF - ROBOT_RADIUS - 0.002, 0.0, 0.0), np.array(FAR_BALLS))
    world.drive(0.0, 0.0)  # after a physics step: rays must not see the robot itself
    ir, _ = _sense(world, rng)
    assert ir[2] > 0.9 * IR_MAX and ir[3] > 0.9 * IR_MAX  # the two front sensors
    assert ir[6] < 50 and ir[7] < 50  # nothing behind
    world.reset((0.0, 0.0, 1.0), np.array(FAR_BALLS))
    for _ in range(5):
        world.drive(0.05, -0.05)
    ir, _ = _sense(world, rng)
    assert ir.max() < 50
    world.close()


def test_camera_sees_the_stick_dark_when_facing_it_and_never_sees_a_ball():
    world = World()
    rng = np.random.default_rng(0)
    world.reset((0.0, 0.0, TOWARD_STICK), np.array(FAR_BALLS))
    world.drive(0.0, 0.0)
    _, grey = _sense(world, rng)
    _, kind = world.cast()
    assert (
        (grey < 80).sum() >= 2
        and (grey[kind == STICK] < 80).all()
        and (grey[kind != STICK] > 80).all()
    )
    assert abs(np.flatnonzero(kind == STICK).mean() - 31.5) < 3  # straight ahead: mid-image
    world.reset((0.0, 0.0, TOWARD_STICK + math.pi), np.array(FAR_BALLS))
    world.drive(0.0, 0.0)
    _, grey = _sense(world, rng)
    assert (grey > 80).all()
    # A ball 10 cm ahead, right in the view: IR-invisible at that range, camera-invisible always.
    world.reset((0.0, 0.0, 0.0), np.array([(0.1, 0.0), (0.0, 0.15), (0.0, -0.15)]))
    world.drive(0.0, 0.0)
    ir_range, kind = world.cast()
    assert (kind == WALL).all()  # every pixel shows the white wall behind the ball
    world.reset((0.06, 0.0, 0.0), np.array([(0.1, 0.0), (0.0, 0.15), (0.0, -0.15)]))
    world.drive(0.0, 0.0)
    ir_range, kind = world.cast()
    assert ir_range[2] < 0.02 and (kind == WALL).all()  # IR sees it, the camera does not
    world.close()


def _sense(world, rng):
    distance, seen = world.cast()
    return (
        ir_readings(distance, rng.standard_normal(N_IR), 10.0),
        grey_levels(seen, rng.standard_normal(len(seen)), 5.0),
    )


def _placed(env, robot, balls):
    obs, info = env.reset(seed=0, options={"robot": robot, "balls": balls})
    return obs, info


def test_a_ball_in_front_is_grasped_by_module_3():
    env = KheperaForagingEnv()
    ahead = ROBOT_RADIUS + BALL_RADIUS + 0.008
    obs, info = _placed(env, (0.0, 0.0, 0.0), [(ahead, 0.0), (0.0, 0.18), (0.0, -0.18)])
    assert obs[2] == 1.0 and obs[5] == 0.0 and info["admissible"][EXAMINE_GRASP]
    obs, reward, terminated, truncated, info = env.step(EXAMINE_GRASP)
    assert obs[5] == 1.0 and reward == -1.0 and not (terminated or truncated)
    assert not info["fallback"]
    assert not info["admissible"][EXAMINE_GRASP]  # no second grasp with a full gripper
    # Near a wall instead, the grasp closes on nothing and the robot backs off.
    obs, info = _placed(env, (ARENA_HALF - ROBOT_RADIUS - 0.01, 0.0, 0.0), FAR_BALLS)
    obs, *_ = env.step(EXAMINE_GRASP)
    assert obs[5] == 0.0
    env.close()


def test_a_ball_that_slips_out_is_no_goal():
    env = KheperaForagingEnv(slip_prob=1.0)
    ahead = ROBOT_RADIUS + BALL_RADIUS + 0.008
    obs, info = _placed(env, (0.0, 0.0, 0.0), [(ahead, 0.0), (0.0, 0.18), (0.0, -0.18)])
    obs, reward, terminated, truncated, info = env.step(EXAMINE_GRASP)
    assert obs[5] == 0.0 and obs[6] == 0.0 and not terminated and reward == -1.0
    assert info["ball_positions"][0, 2] == pytest.approx(BALL_RADIUS, abs=2e-3)  # on the floor
    env.close()


def test_an_inadmissible_module_falls_back_to_explore():
    env = KheperaForagingEnv()
    obs, info = _placed(env, (0.0, 0.0, 0.0), FAR_BALLS)
    assert not info["admissible"][4]
    *_, info = env.step(4)
    assert info["fallback"] and info["module"] == EXPLORE
    env.close()


def test_the_hit_module_next_to_the_stick_reaches_the_goal():
    env = KheperaForagingEnv(slip_prob=0.0)
    # The robot 8 cm from the stick, facing it, a ball right in front of its gripper.
    d = 0.075
    x, y = STICK_XY[0] + d / math.sqrt(2.0), STICK_XY[1] + d / math.sqrt(2.0)
    heading = math.atan2(STICK_XY[1] - y, STICK_XY[0] - x)
    reach = ROBOT_RADIUS + BALL_RADIUS + 0.008
    ball = (x + reach * math.cos(heading), y + reach * math.sin(heading))
    obs, info = _placed(env, (x, y, heading), [ball, (0.15, 0.15), (0.15, -0.15)])
    assert obs[3] == 1.0  # stick near
    obs, reward, terminated, truncated, info = env.step(EXAMINE_GRASP)
    assert obs[5] == 1.0
    obs, reward, terminated, truncated, info = env.step(3)
    assert terminated and not truncated and reward == 0.0 and info["outcome"] == "goal"
    assert obs[6] == 1.0
    gap = math.dist(ball, STICK_XY) - STICK_RADIUS - BALL_RADIUS
    assert gap < env.hit_distance
    env.close()


def test_jam_ends_the_trial_with_the_cost_of_never_reaching_the_goal():
    env = KheperaForagingEnv()
    # Pressed against the stick and heading for it: "go to the stick" cannot move.
    d = ROBOT_RADIUS + STICK_RADIUS + 0.001
    x, y = STICK_XY[0] + d / math.sqrt(2.0), STICK_XY[1] + d / math.sqrt(2.0)
    obs, info = _placed(env, (x, y, TOWARD_STICK), FAR_BALLS)
    assert info["admissible"][GO_TO_STICK]
    total, terminated, truncated = 0.0, False, False
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(GO_TO_STICK)
        total += reward
        if terminated or truncated:
            break
    assert terminated and not truncated and info["outcome"] == "jammed"
    assert reward == JAM_REWARD == -100.0
    env.close()


def test_terminated_and_truncated_kept_apart():
    env = gym.make(ENV_ID)
    # Exploring only never grasps a ball, so never reaches the goal: the time limit truncates.
    obs, info = env.reset(seed=0)
    for decision in range(1, MAX_EPISODE_STEPS + 1):
        obs, reward, terminated, truncated, info = env.step(EXPLORE)
        if terminated:
            break
        assert truncated == (decision == MAX_EPISODE_STEPS)
        assert info["outcome"] == ("timeout" if truncated else "running")
    assert truncated and not terminated and info["decisions"] == MAX_EPISODE_STEPS
    trace, terminated, truncated, info = _episode(env, HandcraftedSwitch(), seed=0)
    assert terminated and not truncated and info["outcome"] == "goal" and trace[-1][1] == 0.0
    env.close()


def test_the_handcrafted_switch_reaches_the_goal_in_most_trials():
    env = gym.make(ENV_ID)
    outcomes, decisions = [], []
    for seed in range(12):
        trace, terminated, truncated, info = _episode(env, HandcraftedSwitch(), seed=seed)
        outcomes.append(info["outcome"])
        if info["outcome"] == "goal":
            decisions.append(info["decisions"])
        assert all(t[1] in (-1.0, 0.0, JAM_REWARD) for t in trace[1:])
    env.close()
    rate = outcomes.count("goal") / len(outcomes)
    print(f"handcrafted: goal in {rate:.0%} of trials, {np.mean(decisions):.1f} decisions")
    assert rate > 0.5


def test_resets_rebuild_the_same_scene():
    env = KheperaForagingEnv()
    for seed in range(20):
        env.reset(seed=seed)
    # Floor, walls, stick, three balls, robot: nothing piles up across resets.
    assert pybullet.getNumBodies(physicsClientId=env._world._cid) == 7
    env.close()


def test_close_is_idempotent_and_clients_do_not_leak():
    client_ids = []
    for _ in range(30):
        env = gym.make(ENV_ID)
        env.reset(seed=0)
        env.step(EXPLORE)
        client_ids.append(env.unwrapped._world._cid)
        env.close()
        env.close()
    assert not any(pybullet.getConnectionInfo(physicsClientId=c)["isConnected"] for c in client_ids)
