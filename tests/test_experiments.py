"""Every experiment file in experiments/ validates: schema, task, algorithm config, baselines."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.cli import main as cli_main
from shared.algorithms.registry import algorithm_config
from shared.experiment import load_experiment
from shared.tasks import get_task

EXPERIMENTS = sorted((Path(__file__).resolve().parents[1] / "experiments").glob("*.toml"))
SWEEPS = {"emitter_seeds.toml", "emitter_sweep.toml", "emitter_tuned_seeds.toml"}


def test_there_are_experiments():
    assert len(EXPERIMENTS) >= 8


@pytest.mark.parametrize("path", [p for p in EXPERIMENTS if p.name not in SWEEPS],
                         ids=lambda p: p.name)  # fmt: skip
def test_experiment_file_is_valid(path):
    experiment = load_experiment(path)
    task = get_task(experiment.task)
    algorithm_config(experiment)  # raises naming the bad field
    for baseline in experiment.evaluation.baselines:
        assert baseline in task.controllers, f"{path.name}: unknown baseline {baseline!r}"
    env = task.make_env(**experiment.task_args)
    env.close()


@pytest.mark.parametrize("name", sorted(SWEEPS))
def test_sweep_file_expands_to_valid_experiments(name):
    from shared.experiment import parse_experiment
    from shared.sweep import expand, load_sweep

    sweep, base = load_sweep(EXPERIMENTS[0].parent / name)
    runs = expand(sweep, base)
    assert runs
    for run in runs[:3]:
        parse_experiment(run.experiment)


@pytest.mark.parametrize(
    ("task_arg", "named"),
    [("nope=1", "unexpected keyword argument 'nope'"), ("world=1.5", "float")],
)
def test_zenrl_eval_names_a_bad_task_argument(task_arg: str, named: str) -> None:
    with pytest.raises(SystemExit) as raised:
        cli_main(["eval", "--task", "active_sensing", "--policy", "pointing", "--episodes", "1",
                  "--task-arg", task_arg])  # fmt: skip
    assert str(raised.value).startswith("zenrl: --task-arg") and named in str(raised.value)


def test_final_matches_need_a_two_player_task():
    from pydantic import ValidationError

    from shared.experiment import parse_experiment
    from tests.fakes import tiny_cartpole_experiment

    single = tiny_cartpole_experiment()
    single["evaluation"]["final_matches"] = 5
    with pytest.raises(ValidationError, match="task 'cartpole' has no two-player matches"):
        parse_experiment(single)
    single["evaluation"]["final_matches"] = 0
    parse_experiment(single)
    two_player = load_experiment(EXPERIMENTS[0].parent / "tetherball_reps.toml").model_dump()
    two_player["evaluation"]["final_matches"] = 5
    assert parse_experiment(two_player).evaluation.final_matches == 5
