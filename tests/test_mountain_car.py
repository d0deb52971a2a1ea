"""The mountain-car task: the env (MountainCar-v0 itself from the standard starts), the
energy-pumping controller, the RBF features, LSPI learning them in process and as a job over
the bus, the experiment file and the shipped policy."""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from shared.algorithms.loop import TrainingLoop
from shared.algorithms.registry import build_algorithm
from shared.evaluation import evaluate
from shared.experiment import load_experiment, parse_experiment
from shared.policies.loading import TASK_ARGS_META, LearnedController, decode_policy_file
from shared.tasks import TASKS, get_task
from shared.tasks.mountain_car import ENV_ID, RBF5, MountainCarStartsEnv, rbf_features
from shared.tasks.mountain_car.features import HIGH, LOW

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = ROOT / "experiments" / "mountain_car" / "lspi.toml"
SHIPPED = ROOT / "policies" / "mountain_car" / "mountain_car_lspi_seed0.msgpack"
TASK = get_task("mountain_car")


# -- the env -----------------------------------------------------------------------------------
@pytest.mark.parametrize("starts", ["standard", "uniform"])
def test_check_env(starts):
    # Rendering is MountainCarEnv's own and needs pygame, which zenrl does not install; every
    # other check runs, and any warning fails (as tests.fakes.check_env_without_warnings).
    env = gym.make(ENV_ID, starts=starts)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert not caught, [str(w.message) for w in caught]


def test_the_task_is_registered_with_its_controllers_and_features():
    assert TASKS["mountain_car"] is TASK
    assert set(TASK.controllers) == {"energy_pumping", "random"}
    assert set(TASK.linear_features) == {"rbf5"}
    assert TASK.make_env().spec.max_episode_steps == 200


def test_standard_starts_are_mountain_car_v0_step_for_step():
    ours, theirs = TASK.make_env(), gym.make("MountainCar-v0")
    for seed in range(3):
        a, _ = ours.reset(seed=seed)
        b, _ = theirs.reset(seed=seed)
        np.testing.assert_array_equal(a, b)
        actions = np.random.default_rng(seed).integers(3, size=200)
        for action in actions:
            got, expected = ours.step(int(action)), theirs.step(int(action))
            np.testing.assert_array_equal(got[0], expected[0])
            assert got[1:4] == expected[1:4]
            if got[2] or got[3]:
                break


def test_uniform_starts_spread_over_the_state_space_and_are_seeded():
    env = TASK.make_env(starts="uniform")
    starts = np.array([env.reset(seed=seed)[0] for seed in range(300)])
    assert starts[:, 0].min() < -1.0 and starts[:, 0].max() > 0.3  # the valley is ~[-0.6, -0.4]
    assert starts[:, 0].max() < 0.5  # never at the goal already
    assert starts[:, 1].min() < -0.05 and starts[:, 1].max() > 0.05
    np.testing.assert_array_equal(env.reset(seed=7)[0], starts[7])


def test_an_unknown_start_distribution_is_refused():
    with pytest.raises(ValueError, match="starts"):
        MountainCarStartsEnv(starts="anywhere")  # type: ignore[arg-type]


def test_outcome_is_goal_when_terminated_and_timeout_when_truncated():
    assert TASK.outcome(True, False, {}, -120.0).label == "goal"
    assert TASK.outcome(True, False, {}, -120.0).success
    timeout = TASK.outcome(False, True, {}, -200.0)
    assert timeout.label == "timeout" and not timeout.success


# -- the controllers ---------------------------------------------------------------------------
def test_energy_pumping_reaches_the_goal_from_every_seeded_standard_start():
    row = evaluate(TASK, "energy_pumping", TASK.controllers["energy_pumping"], 20, seed=100)
    assert row.success_rate == 1.0 and row.outcomes == {"goal": 20}
    assert row.mean_length < 160  # measured 128 over 100 seeds


def test_random_never_reaches_the_goal_in_200_steps():
    row = evaluate(TASK, "random", TASK.controllers["random"], 10, seed=100)
    assert row.success_rate == 0.0 and row.mean_length == 200


# -- the features ------------------------------------------------------------------------------
def test_rbf_features_have_one_block_per_action_with_a_bias():
    rng = np.random.default_rng(0)
    obs = rng.uniform(LOW, HIGH, size=(64, 2)).astype(np.float32)
    phi = RBF5.phi(obs)
    assert phi.shape == (64, 3, RBF5.n_features) and RBF5.n_features == 3 * 26
    assert np.all(np.isfinite(phi)) and np.all((phi >= 0) & (phi <= 1))
    blocks = phi.reshape(64, 3, 3, 26)
    for action in range(3):
        others = [b for b in range(3) if b != action]
        assert np.all(blocks[:, action, others] == 0.0)
        assert np.all(blocks[:, action, action, -1] == 1.0)  # the bias
    # a centre's own Gaussian peaks at 1 there: the corner (LOW) is centre 0
    assert rbf_features(LOW[None], 5, 0.2)[0, 0, 0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"\[n, 2\]"):
        RBF5.phi(np.zeros((4, 3)))


# -- learning ----------------------------------------------------------------------------------
def lspi_experiment(**config) -> dict:
    return {
        "name": "mc-test",
        "task": "mountain_car",
        "seed": 0,
        "task_args": {"starts": "uniform"},
        "algorithm": {
            "name": "lspi",
            "config": {
                "features": "rbf5",
                "gamma": 0.99,
                "epsilon": 0.1,
                "batch_episodes": 50,
                "stop_on_convergence": False,
                **config,
            },
        },
        "budget": {"env_steps": 1_000_000},
    }


def greedy_success(policy, episodes: int = 20) -> float:
    # Episode seeds 5,000+: the in-process tuning seeds, apart from the jobs' 10,000+.
    row = evaluate(TASK, "learned", lambda env: LearnedController(policy), episodes, seed=5_000)
    return row.success_rate


def test_lspi_learns_to_reach_the_goal_in_process():
    experiment = parse_experiment(lspi_experiment())
    env = TASK.make_env(starts="uniform")
    learner = build_algorithm(experiment, env.observation_space, env.action_space)
    loop = TrainingLoop(env, learner, np.random.default_rng(0), batch_rows=64)
    before = greedy_success(loop.policy)  # w = 0: every action ties, push left for ever
    loop.run(200, itertools.count())  # seeded throughout: the same run every time
    assert len(loop.updates) == 4
    assert before == 0.0 and greedy_success(loop.policy) >= 0.9


def test_a_small_lspi_job_runs_over_the_bus_to_its_final_match(tmp_path):
    """The same services `zenrl train` starts (learner, evaluator, two actors), on the
    in-memory bus, with the experiment file's settings and a small budget."""
    from tests.test_pipeline_memory import run_job

    experiment = load_experiment(EXPERIMENT).model_dump(mode="json")
    experiment["budget"] = {"env_steps": 15_000}  # the first batch of 50 is ~9,000 steps
    experiment["evaluation"].update(every_updates=1, episodes=2, final_episodes=10)
    statuses, evaluations = run_job(tmp_path, experiment, sync_wait_s=5.0)
    assert statuses[-1].state == "done", statuses[-1].message
    # Plumbing, not learning (the test above and the shipped policy's are about learning): how
    # many batches of 50 fit in the budget, and so what the final policy is, depends on the
    # actors' episode seeds and timing.
    assert statuses[-1].episodes >= 50 and statuses[-1].weights_version >= 1
    assert any(e.phase == "periodic" for e in evaluations)
    final = [e for e in evaluations if e.phase == "final"]
    assert len(final) == 1
    rows = {row.policy: row for row in final[0].rows}
    assert list(rows) == ["learned", "energy_pumping", "random"]
    assert rows["energy_pumping"].success_rate == 1.0 and rows["random"].success_rate == 0.0
    assert sum(rows["learned"].outcomes.values()) == 10
    weights = decode_policy_file((tmp_path / "job-1" / "policy-final.msgpack").read_bytes())
    assert weights.meta["family"] == "linear_q" and weights.meta["features"] == "rbf5"
    assert weights.meta[TASK_ARGS_META] == {"starts": "standard"}  # evaluation's, not training's
    assert weights.meta["episodes"] >= 50 and np.any(weights.params["w"] != 0)


# -- the experiment and the shipped policy -----------------------------------------------------
def test_the_experiment_trains_on_spread_starts_and_evaluates_on_the_standard_ones():
    experiment = load_experiment(EXPERIMENT)
    assert experiment.task == "mountain_car" and experiment.algorithm.name == "lspi"
    assert experiment.task_args == {"starts": "uniform"}
    assert experiment.evaluation_task_args == {"starts": "standard"}
    assert set(experiment.evaluation.baselines) <= set(TASK.controllers)
    env = TASK.make_env(**experiment.task_args)
    build_algorithm(experiment, env.observation_space, env.action_space)  # the config is valid


def test_the_shipped_policy_beats_energy_pumping_on_unseen_seeds():
    weights = decode_policy_file(SHIPPED.read_bytes())
    assert weights.job_id.startswith(load_experiment(EXPERIMENT).name + "-")
    assert weights.meta[TASK_ARGS_META] == load_experiment(EXPERIMENT).evaluation_task_args
    from services.evaluator.contenders import resolve_policy

    learned = evaluate(TASK, "learned", resolve_policy(TASK, f"checkpoint:{SHIPPED}"), 30, 20_000)
    pumping = evaluate(TASK, "energy_pumping", TASK.controllers["energy_pumping"], 30, 20_000)
    assert learned.success_rate >= 0.95
    assert learned.mean_length < pumping.mean_length
