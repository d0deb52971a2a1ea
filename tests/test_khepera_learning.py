"""Module-level learning on the foraging task: online trials, the figure commands, a bus job."""

from __future__ import annotations

import json

import numpy as np

from shared.tasks import get_task
from studies.common.trials import controller_trials, learning_trials
from studies.khepera import figures as khepera_figures
from tests.test_pipeline_memory import run_job

TASK = get_task("khepera")


def test_the_task_masks_inadmissible_modules():
    assert TASK.action_mask is not None and TASK.discrete_state is not None
    obs = np.zeros(7, np.float32)
    obs[0] = 1.0  # only "always" on: only exploring is admissible
    assert TASK.action_mask(obs).tolist() == [True, False, False, False, False]


def test_online_trials_learn_and_only_choose_admissible_modules():
    trials, learner = learning_trials(TASK, "adp", {"temperature0": 100.0}, seed=0, trials=4)
    assert [t.trial for t in trials] == [0, 1, 2, 3]
    assert all(t.outcome in ("goal", "jammed", "timeout") for t in trials)
    assert learner.decisions == sum(t.decisions for t in trials)
    chosen = learner.visits > 0
    assert not np.any(chosen & ~learner.admissible), "a module was chosen where inadmissible"
    fixed = controller_trials(TASK, TASK.controllers["handcrafted"](None), seed=0, trials=2)
    assert len(fixed) == 2


def test_figure_commands_write_their_files(tmp_path):
    common = ["--out", str(tmp_path), "--workers", "1", "--tag", "t"]
    assert khepera_figures.main(["fig2", "--runs", "1", "--trials", "2", *common]) == 0
    assert (tmp_path / "t_fig2.csv").stat().st_size > 0 and (tmp_path / "t_fig2.png").exists()
    assert (
        khepera_figures.main(
            [
                "regret",
                "--runs",
                "2",
                "--trials",
                "2",
                "--algorithms",
                "ADP,RTQL-3",
                "--t0-list",
                "100",
                *common,
            ]
        )
        == 0
    )
    text = (tmp_path / "t_regret.md").read_text()
    assert "| ADP |" in text and "t-test" in text
    assert khepera_figures.main(["compare", "--learn-trials", "2", "--trials", "2", *common]) == 0
    summary = json.loads((tmp_path / "t_compare.json").read_text())
    assert summary["configurations_possible"] == 128 and summary["configurations_visited"] >= 1
    assert set(summary["learned"]) >= {"success_rate", "decisions_to_goal_mean"}


def test_an_adp_job_runs_on_the_bus(tmp_path):
    experiment = {
        "name": "tiny-khepera",
        "task": "khepera",
        "seed": 1,
        "algorithm": {"name": "adp", "config": {"temperature0": 50.0}},
        "budget": {"env_steps": 60},
        "actors": {"count": 2, "batch_size": 1},
        "evaluation": {
            "every_updates": 40,
            "episodes": 1,
            "final_episodes": 2,
            "baselines": ["handcrafted"],
        },
        "checkpoint": {"every_updates": 40},
    }
    # 60 decisions of pybullet foraging and a final match take 60-95 s alone, more under load.
    statuses, evaluations = run_job(tmp_path, experiment, learner_timeout_s=400.0)
    assert statuses[-1].state == "done", statuses[-1].message
    final = [e for e in evaluations if e.phase == "final"]
    assert final and [r.policy for r in final[0].rows] == ["learned", "handcrafted"]
