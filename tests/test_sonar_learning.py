"""Sonar navigation learners end to end: the phase protocol, its figures, and a job on the bus."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.bus.messages import Weights, WeightsDelta, decode_message
from shared.lessons import record_lessons
from shared.policies.loading import decode_policy_file, policy_from_weights
from shared.tasks import get_task
from studies.common.learners import build_learner
from studies.common.phases import phase_table, run_experiment
from studies.sonar_nav import figures as sonar_figures
from tests.test_pipeline_memory import run_job

ROOT = Path(__file__).resolve().parent.parent
TASK = get_task("sonar_nav")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _algorithm(name: str) -> dict:
    with open(ROOT / "experiments" / "sonar_nav" / name, "rb") as handle:
        return tomllib.load(handle)["algorithm"]


def test_the_teacher_records_successful_lessons():
    lessons = record_lessons(TASK, {}, 3, seed=0)
    assert len(lessons) == 3
    assert sum(lesson.outcome == "goal" for lesson in lessons) >= 2
    for lesson in lessons:
        assert lesson.obs.shape == (len(lesson), 27)
        assert lesson.terminated[-1] != lesson.truncated[-1]


def test_lessons_make_the_greedy_table_policy_follow_the_teacher():
    algorithm = _algorithm("q_teacher.toml")
    env = TASK.make_env()
    learner = build_learner(
        TASK, {}, "replay_q", algorithm["config"], 0, env.observation_space, env.action_space
    )
    policy = policy_from_weights(*learner.variables())
    rng = np.random.default_rng(0)
    agree = total = 0
    for lesson in learner.lessons:
        for state, action in zip(lesson.state, lesson.action, strict=True):
            q_row = policy.table.row(int(state))
            agree += int(np.argmax(q_row) == action)
            total += 1
    env.close()
    assert total > 0 and agree / total > 0.8
    assert policy.select_action(np.zeros(27, np.float32), rng)[0] in (0, 1, 2)


@pytest.mark.parametrize("algorithm", ["q_teacher.toml", "neural.toml"])
def test_protocol_runs_phases_and_tables_them(algorithm):
    section = _algorithm(algorithm)
    config = (
        dict(section["config"], lessons=2) if "lessons" in section["config"] else section["config"]
    )
    results = run_experiment(
        TASK, section["name"], config, seed=1, phases=2, train_episodes=3, eval_episodes=2
    )
    assert [r.phase for r in results] == [1, 2]
    assert [r.train_episodes_so_far for r in results] == [3, 6]
    assert all(
        len(r.outcomes) == 2 and set(r.outcomes) <= {"goal", "bump", "timeout"} for r in results
    )
    table = phase_table([results, results])
    assert table[0]["runs"] == 4 and 0.0 <= table[1]["goal_pct"] <= 100.0


def test_protocol_is_reproducible_for_a_seed():
    config = _algorithm("q.toml")["config"]
    kwargs = {"seed": 4, "phases": 2, "train_episodes": 3, "eval_episodes": 2}
    a = run_experiment(TASK, "replay_q", config, **kwargs)
    b = run_experiment(TASK, "replay_q", config, **kwargs)
    assert a == b


def test_figures_command_writes_tables_and_plots(tmp_path):
    code = sonar_figures.main(
        [
            "protocol",
            "--experiment",
            str(ROOT / "experiments" / "sonar_nav" / "q.toml"),
            "--experiment",
            str(ROOT / "experiments" / "sonar_nav" / "q_teacher.toml"),
            "--runs",
            "2",
            "--phases",
            "2",
            "--train-episodes",
            "2",
            "--eval-episodes",
            "2",
            "--rule-episodes",
            "3",
            "--workers",
            "1",
            "--tag",
            "t",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    summary = json.loads((tmp_path / "t_summary.json").read_text())
    assert set(summary["variants"]) == {"sonar_nav_q", "sonar_nav_q_teacher"}
    assert summary["rule_navigation"]["episodes"] == 3
    for stem in (
        "phases.csv",
        "runs.csv",
        "tables.md",
        "fig16_goal.png",
        "fig17_collision.png",
        "fig18_goal_steps.png",
    ):
        assert (tmp_path / f"t_{stem}").stat().st_size > 0
    assert "| Evaluation No." in (tmp_path / "t_tables.md").read_text()


def test_a_replay_q_job_streams_table_deltas_to_actors(tmp_path):
    seen: list[object] = []
    experiment = {
        "name": "tiny-sonar",
        "task": "sonar_nav",
        "seed": 2,
        "algorithm": {"name": "replay_q", "config": {"lessons": 2, "lesson_replays": 3}},
        "budget": {"env_steps": 300},
        "actors": {"count": 2, "batch_size": 16},
        "evaluation": {
            "every_updates": 5,
            "episodes": 2,
            "final_episodes": 3,
            "baselines": ["rule_navigation"],
        },
        "checkpoint": {"every_updates": 5},
    }

    def watch(bus, statuses):
        bus.subscribe("zenrl/v1/jobs/job-1/weights", lambda k, p: seen.append(decode_message(p)))

    statuses, evaluations = run_job(tmp_path, experiment, inject=watch)
    assert statuses[-1].state == "done", statuses[-1].message
    deltas = [m for m in seen if isinstance(m, WeightsDelta)]
    assert deltas, "the learner pushed no deltas"
    assert all(d.base_version == d.version - 1 for d in deltas)
    assert not any(isinstance(m, Weights) and m.version > 0 for m in seen[1:]), (
        "a later version was pushed whole"
    )
    final = [e for e in evaluations if e.phase == "final"]
    assert final and [r.policy for r in final[0].rows] == ["learned", "rule_navigation"]
    policy_file = tmp_path / "job-1" / "policy-final.msgpack"
    weights = decode_policy_file(policy_file.read_bytes())
    assert weights.meta["family"] == "q_table" and len(weights.params["rows"]) > 0
    assert not statuses[-1].dropped.get("delta")
