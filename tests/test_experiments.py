"""Every experiment file under experiments/<task>/ validates: schema, task, algorithm config,
baselines; every sweep file there expands to valid experiments."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from services.cli import main as cli_main
from shared.algorithms.registry import algorithm_config
from shared.experiment import load_experiment
from shared.tasks import get_task

ROOT = Path(__file__).resolve().parents[1] / "experiments"
FILES = sorted(ROOT.rglob("*.toml"))


def _is_sweep(path: Path) -> bool:
    with path.open("rb") as handle:
        return "task" not in tomllib.load(handle)  # a sweep names its base experiment instead


SWEEPS = [p for p in FILES if _is_sweep(p)]
EXPERIMENTS = [p for p in FILES if p not in SWEEPS]


def _id(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def test_there_are_experiments():
    assert len(EXPERIMENTS) >= 8 and len(SWEEPS) >= 3


def test_experiments_are_grouped_by_task_and_named_apart():
    """experiments/<task>/..., the task the file trains; the experiment names (which name jobs,
    policy files and result tables) stay unique across the folders."""
    names = [load_experiment(p).name for p in EXPERIMENTS]
    assert len(names) == len(set(names))
    for path in EXPERIMENTS:
        assert load_experiment(path).task == path.relative_to(ROOT).parts[0], _id(path)


@pytest.mark.parametrize("path", EXPERIMENTS, ids=_id)
def test_experiment_file_is_valid(path):
    experiment = load_experiment(path)
    task = get_task(experiment.task)
    algorithm_config(experiment)  # raises naming the bad field
    for baseline in experiment.evaluation.baselines:
        assert baseline in task.controllers, f"{path.name}: unknown baseline {baseline!r}"
    env = task.make_env(**experiment.task_args)
    env.close()


@pytest.mark.parametrize("path", SWEEPS, ids=_id)
def test_sweep_file_expands_to_valid_experiments(path):
    from shared.experiment import parse_experiment
    from shared.sweep import expand, load_sweep

    sweep, base = load_sweep(path)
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
        cli_main(
            [
                "eval",
                "--task",
                "active_sensing",
                "--policy",
                "pointing",
                "--episodes",
                "1",
                "--task-arg",
                task_arg,
            ]
        )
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
    two_player = load_experiment(ROOT / "tetherball" / "reps.toml").model_dump()
    two_player["evaluation"]["final_matches"] = 5
    assert parse_experiment(two_player).evaluation.final_matches == 5
