"""Emitter planners: eq. 20 on hand-computed cases, the rollout's maths, never the target."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from shared.evaluation import evaluate, run_episode
from shared.tasks import get_task
from shared.tasks.base import RandomController
from shared.tasks.emitter import ENV_ID
from shared.tasks.emitter.env import heading_changes, move_platform
from shared.tasks.emitter.localizer import LocalizerState
from shared.tasks.emitter.planners import (
    MyopicController,
    PlannerModel,
    RolloutController,
    myopic_action,
    rollout_action,
    rollout_values,
)

SIGMA = math.radians(10.0)
MODEL = PlannerModel(heading_changes(-20.0, 20.0, 11), 50.0, SIGMA)
EMPTY = np.zeros(0)
START = (0.0, 0.0, 0.0)


def _state(estimate, information) -> LocalizerState:
    (ixx, ixy), (_, iyy) = information
    return LocalizerState(estimate[0], estimate[1], ixx, ixy, iyy, EMPTY, EMPTY, EMPTY)


def _eq20_scores(pose, state, model):
    """det(P_k^-1 + I_{k+1}(a)) written out with numpy's det, action by action."""
    scores = []
    for u in model.heading_changes:
        x, y, _ = move_platform(pose, float(u), model.step_length)
        dx, dy = state.x - x, state.y - y
        info = np.array([[dy * dy, -dx * dy], [-dx * dy, dx * dx]]) / (
            model.bearing_std**2 * (dx * dx + dy * dy) ** 2
        )
        scores.append(np.linalg.det(state.information + info))
    return np.array(scores)


def test_myopic_with_isotropic_uncertainty_closes_the_range():
    # P = j^-1 I: det(jI + I(a)) = j^2 + j tr I(a) = j^2 + j / (sigma r_a)^2, largest at the
    # smallest next range r_a. Estimate dead ahead: fly straight (r = 950 m).
    j = 1.0 / 100.0**2
    ahead = _state((1000.0, 0.0), [[j, 0.0], [0.0, j]])
    assert myopic_action(START, ahead, MODEL) == 5
    assert _eq20_scores(START, ahead, MODEL)[5] == pytest.approx(j * j + j / (SIGMA * 950.0) ** 2)
    # Estimate to the left: turn left as hard as allowed (+20 deg, action 10).
    left = _state((0.0, 1000.0), [[j, 0.0], [0.0, j]])
    assert myopic_action(START, left, MODEL) == 10


def test_myopic_turns_to_see_the_long_axis_of_the_ellipse():
    # Uncertain only along the line of sight (x): a bearing informs across it, so the planner
    # turns hard to rotate the line of sight. The estimate 1 m left of the axis makes the right
    # turn (-20 deg, action 0) rotate it more: |dy| 18.1 m against 16.1 m for the left turn.
    along_los = _state((1000.0, 1.0), [[1.0 / 300.0**2, 0.0], [0.0, 1.0]])
    scores = _eq20_scores(START, along_los, MODEL)
    assert int(np.argmax(scores)) == 0
    assert myopic_action(START, along_los, MODEL) == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_myopic_matches_eq_20_on_random_states(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(2, 2))
    info = a @ a.T / 50.0**2 + np.eye(2) / 300.0**2
    state = _state(rng.uniform(-500, 500, 2) + [0.0, 1500.0], info)
    pose = (*rng.uniform(-200, 200, 2), rng.uniform(-math.pi, math.pi))
    assert myopic_action(pose, state, MODEL) == int(np.argmax(_eq20_scores(pose, state, MODEL)))


def test_believed_steering_limit_scores_other_controls_on_the_same_indices():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    view = env.unwrapped.planner_view()
    model = PlannerModel.from_view(view, steering_limit_deg=5.0)
    np.testing.assert_allclose(np.degrees(model.heading_changes), np.linspace(-5.0, 5.0, 11))
    # The prior is to the left: the planner picks "+5 deg" (index 10); the platform turns +20.
    controller = MyopicController(env, steering_limit_deg=5.0)
    action = controller.act(None, np.random.default_rng(0))
    assert action == 10
    env.step(action)
    assert env.unwrapped.planner_view().platform[2] == pytest.approx(math.radians(20.0))


def test_rollout_values_match_a_scalar_simulation():
    state = _state((100.0, 1800.0), [[1.0 / 100.0**2, 0.0], [0.0, 1.0 / 300.0**2]])
    threshold, horizon = 60.0, 25
    steps, final_rmse = rollout_values(START, state, MODEL, threshold, horizon)
    for first in (0, 5, 10):
        pose, s, reached = START, state, math.inf
        for t in range(1, horizon + 1):
            action = first if t == 1 else myopic_action(pose, s, MODEL)
            pose = move_platform(pose, float(MODEL.heading_changes[action]), MODEL.step_length)
            dx, dy = s.x - pose[0], s.y - pose[1]
            c = 1.0 / (SIGMA**2 * (dx * dx + dy * dy) ** 2)
            s = LocalizerState(
                s.x,
                s.y,
                s.info_xx + c * dy * dy,
                s.info_xy - c * dx * dy,
                s.info_yy + c * dx * dx,
                EMPTY,
                EMPTY,
                EMPTY,
            )
            if s.rmse < threshold:
                reached = t
                break
        assert steps[first] == reached
        assert final_rmse[first] == pytest.approx(s.rmse)


def test_rollout_branches_and_picks_the_first_action_of_the_best_sequence():
    state = _state((300.0, 1500.0), [[1.0 / 100.0**2, 0.0], [0.0, 1.0 / 300.0**2]])
    steps, final_rmse = rollout_values(START, state, MODEL, 10.0, 3, branch_depth=2)
    assert steps.shape == final_rmse.shape == (121,)
    best = int(np.lexsort((final_rmse, steps))[0])
    action = rollout_action(START, state, MODEL, 10.0, 3, branch_depth=2)
    assert action == best // 11
    with pytest.raises(ValueError):
        rollout_values(START, state, MODEL, 10.0, 1, branch_depth=2)


@pytest.mark.parametrize("name", ["myopic", "rollout", "random"])
def test_controllers_never_read_the_true_emitter(name):
    task = get_task("emitter")
    env = task.make_env()
    controller = task.controllers[name](env)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(controller.act(obs, np.random.default_rng(0)))
    env.unwrapped._target = None  # any read of the target by a planner now fails
    assert 0 <= controller.act(obs, np.random.default_rng(0)) < 11


def test_planners_need_the_emitter_env():
    with pytest.raises(TypeError):
        MyopicController(gym.make("CartPole-v1"))
    assert RandomController(gym.make(ENV_ID)).act(None, np.random.default_rng(0)) in range(11)


def test_myopic_over_100_episodes_is_near_the_papers_60_steps():
    # The paper: 60.845 +- 0.655 over 1000 runs; 100 episodes have a CI of about +-1.6.
    task = get_task("emitter")
    row = evaluate(task, "myopic", task.controllers["myopic"], episodes=100, seed=0)
    assert row.success_rate == 1.0
    assert 56.0 < row.mean_length < 65.0


def test_rollout_beats_myopic_on_the_same_episodes():
    task = get_task("emitter")
    env = task.make_env()
    myopic, rollout = MyopicController(env), RolloutController(env, horizon=30)
    seeds = range(1000, 1030)
    myopic_steps = [run_episode(task, env, myopic, s).length for s in seeds]
    rollout_steps = [run_episode(task, env, rollout, s).length for s in seeds]
    assert np.mean(rollout_steps) < np.mean(myopic_steps) - 8.0


def test_steering_mismatch_study_and_figures_smoke(tmp_path):
    from studies.emitter import figures as emitter_figures

    rows = emitter_figures.steering_mismatch_study([10.0, 20.0], episodes=3, seed=0)
    assert [r["believed_limit_deg"] for r in rows] == [10.0, 20.0]
    assert all(r["episodes"] == 3 and r["mean_steps"] > 0 for r in rows)
    # Same episodes for every U: the paired difference is the difference of the means.
    assert rows[1]["paired_diff_steps"] == 0.0 and rows[1]["paired_diff_ci95"] == 0.0
    assert rows[0]["paired_diff_steps"] == pytest.approx(
        rows[0]["mean_steps"] - rows[1]["mean_steps"]
    )
    emitter_figures.write_csv(rows, tmp_path / "mismatch.csv")
    assert (tmp_path / "mismatch.csv").read_text().startswith("believed_limit_deg,")
    pytest.importorskip("matplotlib")
    assert (
        emitter_figures.main(
            ["mismatch", "--limits", "20", "--episodes", "2", "--out", str(tmp_path)]
        )
        == 0
    )
    assert (tmp_path / "steering_mismatch.png").stat().st_size > 0
    assert (
        emitter_figures.main(["trajectories", "--policies", "myopic", "--out", str(tmp_path)]) == 0
    )
    assert (tmp_path / "trajectories.png").stat().st_size > 0


def test_env_benchmark_smoke():
    from bench.env_speed import measure_env_steps_per_second

    result = measure_env_steps_per_second(seconds=0.2, warmup_steps=10)
    assert result["steps"] > 0 and result["steps_per_s"] > 0
