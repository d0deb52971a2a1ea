"""Every policy file shipped under ``policies/<task>/`` still loads and plays its task: a change
to an env's observation, a feature set or the policy codec that breaks a shipped file fails here,
not in a user's ``zenrl eval``."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from services.evaluator.contenders import (
    CHECKPOINT_PREFIX,
    play_task_args,
    recorded_task_args,
    resolve_policy,
)
from shared.evaluation import evaluate
from shared.experiment import load_experiment
from shared.policies.loading import decode_policy_file
from shared.tasks import get_task

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "policies"
SHIPPED = sorted(POLICIES.glob("*/*.msgpack"))


def experiment_named(name: str) -> Path:
    """The file under experiments/<task>/ of the experiment called ``name``; a policy file
    written before experiments were grouped names the old file, ``<name>.toml``."""
    name = name.removesuffix(".toml")
    found = []
    for path in (ROOT / "experiments").rglob("*.toml"):
        with path.open("rb") as handle:
            data = tomllib.load(handle)
        if "task" in data and data.get("name") == name:  # a sweep file has no task
            found.append(path)
    assert len(found) == 1, f"experiment {name!r}: {found}"
    return found[0]


def evaluation_task_args(path: Path) -> dict:
    """The env arguments its experiment evaluates with: the experiment a ``figures`` run named
    in the file's meta, or for a file a ``zenrl train`` job wrote the job id's (the experiment's
    name and a suffix); for a tuned controller those it was tuned on."""
    policy = decode_policy_file(path.read_bytes())
    if "tuning" in policy.meta:
        return dict(policy.meta["tuning"]["task_args"])
    named = policy.meta.get("experiment") or policy.job_id.rsplit("-", 1)[0]
    return dict(load_experiment(experiment_named(named)).evaluation_task_args)


def test_policies_are_shipped_for_the_paper_tasks():
    assert {path.parent.name for path in SHIPPED} >= {
        "active_sensing",
        "emitter",
        "khepera",
        "sonar_nav",
        "tetherball",
    }


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_a_shipped_policy_plays_an_episode_of_its_task(path: Path):
    task = get_task(path.parent.name)
    name = CHECKPOINT_PREFIX + str(path)
    row = evaluate(
        task,
        name,
        resolve_policy(task, name),
        episodes=1,
        seed=0,
        task_args=play_task_args([name], {}),
    )
    assert row.episodes == 1 and row.mean_length >= 1


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_a_shipped_policy_records_the_task_args_it_was_made_on(path: Path):
    """What `zenrl eval` plays a file on when given no --task-arg: its experiment's evaluation
    args, as the learner records them, not a copy that drifted from the experiment."""
    assert recorded_task_args(CHECKPOINT_PREFIX + str(path)) == evaluation_task_args(path)
