"""``zenrl/Emitter-v0``: the gymnasium contract, Table I defaults, features, rewards, curriculum."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from shared.tasks import get_task
from shared.tasks.emitter import ENV_ID, EmitterEnv, register_env
from shared.tasks.emitter.env import (
    curriculum_threshold,
    heading_changes,
    move_platform,
    relative_features,
)
from shared.tasks.emitter.localizer import LocalizerState

STRAIGHT = 5  # the middle of 11 actions: no turn


def _check(env: gym.Env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # The only complaint allowed: relative positions have no finite bound.
    assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]


@pytest.mark.parametrize("kwargs", [{}, {"reward": "gain"}, {"curriculum": True}, {"n_actions": 7}])
def test_check_env(kwargs):
    _check(gym.make(ENV_ID, **kwargs).unwrapped)


def test_registration_is_idempotent_and_limits_time():
    register_env()
    register_env()
    spec = gym.spec(ENV_ID)
    assert spec.max_episode_steps == 500
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):  # flying straight east never localizes the emitter
        _, reward, terminated, truncated, _ = env.step(STRAIGHT)
        steps += 1
        assert reward == -1.0
    assert (steps, terminated, truncated) == (500, False, True)
    task = get_task("emitter")
    assert task.outcome(False, True, {}, -500.0).label == "timeout"
    assert task.outcome(True, False, {}, -60.0) == task.outcome(True, True, {}, -500.0)
    assert task.outcome(True, False, {}, -60.0).success


def _rollout(seed: int, actions: list[int]) -> list:
    env = gym.make(ENV_ID, reward="gain")
    trace = [env.reset(seed=seed)]
    trace += [env.step(a) for a in actions]
    return trace


def test_same_seed_same_episode_other_seed_other_episode():
    actions = list(np.random.default_rng(0).integers(11, size=40))
    first, second, other = _rollout(7, actions), _rollout(7, actions), _rollout(8, actions)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    assert not np.array_equal(first[-1][0], other[-1][0])


def test_starting_state_is_table_one():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=0)
    # Platform at the origin heading along x: the prior (0, 2000) is 2000 m to the left.
    np.testing.assert_allclose(obs, [0.0, 2000.0, 100.0**2, 300.0**2, 0.0], atol=1e-3)
    assert info == {"rmse": pytest.approx(math.hypot(100.0, 300.0)), "threshold": 10.0}
    view = env.unwrapped.planner_view()
    assert view.platform == (0.0, 0.0, 0.0)
    assert view.step_length == 50.0 and view.bearing_std == pytest.approx(math.radians(10.0))
    np.testing.assert_allclose(np.degrees(view.heading_changes), np.arange(-20.0, 21.0, 4.0))


def test_targets_are_drawn_from_the_prior():
    env = EmitterEnv()
    env.reset(seed=0)
    targets = []
    for _ in range(4000):
        env.reset()
        targets.append(env._target)
    targets = np.array(targets)
    np.testing.assert_allclose(targets.mean(axis=0), [0.0, 2000.0], atol=15.0)
    np.testing.assert_allclose(targets.std(axis=0), [100.0, 300.0], rtol=0.05)


def test_movement_model_eq_2_to_4():
    x, y, heading = move_platform((10.0, 20.0, math.radians(70.0)), math.radians(20.0), 50.0)
    assert (x, y) == pytest.approx((10.0, 70.0))
    assert heading == pytest.approx(math.pi / 2)
    # Headings stay wrapped.
    assert move_platform((0.0, 0.0, math.radians(170.0)), math.radians(20.0), 1.0)[2] == (
        pytest.approx(math.radians(-170.0))
    )
    with pytest.raises(ValueError):
        heading_changes(-20.0, 20.0, 1)


def test_relative_features_rotate_into_the_platform_frame():
    empty = np.zeros(0)
    # Covariance diag(100^2, 300^2) as information; the estimate 2000 m north of the platform.
    state = LocalizerState(0.0, 2000.0, 1e-4, 0.0, 1.0 / 9e4, empty, empty, empty)
    facing_north = relative_features((0.0, 0.0, math.pi / 2), state)
    np.testing.assert_allclose(facing_north, [2000.0, 0.0, 9e4, 1e4, 0.0], atol=1e-2)
    facing_south = relative_features((0.0, 0.0, -math.pi / 2), state)
    np.testing.assert_allclose(facing_south, [-2000.0, 0.0, 9e4, 1e4, 0.0], atol=1e-2)
    # 45 deg: equal variances; cov = u1^T P u2 = (var_y - var_x) / 2 with u1, u2 the frame's axes.
    diag = relative_features((0.0, 0.0, math.pi / 4), state)
    assert diag[2] == pytest.approx(diag[3])
    assert diag[4] == pytest.approx((9e4 - 1e4) / 2 / 5e4)
    assert diag.dtype == np.float32


def test_rewards_time_and_gain():
    actions = [10] * 5 + [STRAIGHT] * 30
    time_env, gain_env = gym.make(ENV_ID), gym.make(ENV_ID, reward="gain")
    _, info = gain_env.reset(seed=3)
    time_env.reset(seed=3)
    start_rmse, total = info["rmse"], 0.0
    for action in actions:
        assert time_env.step(action)[1] == -1.0
        _, reward, _, _, info = gain_env.step(action)
        total += reward
    assert total == pytest.approx(start_rmse - info["rmse"])  # eq. 19 telescopes


def test_reset_can_place_the_emitter_and_planner_view_hides_it():
    env = gym.make(ENV_ID)
    env.reset(seed=0, options={"target": (123.0, 1800.0)})
    assert env.unwrapped._target == (123.0, 1800.0)
    env.step(STRAIGHT)
    view = env.unwrapped.planner_view()
    assert not hasattr(view, "target")
    assert not view.localizer.bearings.flags.writeable
    assert not view.heading_changes.flags.writeable
    assert view.localizer.count == 1


def test_invalid_action_is_refused():
    env = EmitterEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(11)
    with pytest.raises(ValueError):
        EmitterEnv(reward="distance")


def test_curriculum_schedule_and_progress_hook():
    assert curriculum_threshold(0.0, 100.0, 10.0) == pytest.approx(100.0)
    assert curriculum_threshold(0.25, 100.0, 10.0) == pytest.approx(math.sqrt(1000.0))
    assert curriculum_threshold(0.5, 100.0, 10.0) == 10.0
    assert curriculum_threshold(0.9, 100.0, 10.0) == 10.0
    values = [curriculum_threshold(p, 100.0, 10.0) for p in np.linspace(0.0, 1.0, 21)]
    assert all(a >= b for a, b in zip(values, values[1:], strict=False))

    env = gym.make(ENV_ID, curriculum=True, curriculum_start_threshold=80.0)
    assert env.reset(seed=0)[1]["threshold"] == pytest.approx(80.0)
    env.unwrapped.set_training_progress(100_000, 400_000)
    assert env.reset()[1]["threshold"] == pytest.approx(curriculum_threshold(0.25, 80.0, 10.0))
    env.unwrapped.set_training_progress(300_000, 400_000)
    assert env.reset()[1]["threshold"] == 10.0
    # Without the curriculum the hook changes nothing.
    plain = gym.make(ENV_ID)
    plain.unwrapped.set_training_progress(0, 400_000)
    assert plain.reset(seed=0)[1]["threshold"] == 10.0
