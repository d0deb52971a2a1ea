"""Every policy file shipped under ``policies/<task>/`` still loads and plays its task: a change
to an env's observation, a feature set or the policy codec that breaks a shipped file fails here,
not in a user's ``zenrl eval``."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.evaluator.contenders import CHECKPOINT_PREFIX, resolve_policy
from shared.evaluation import evaluate
from shared.tasks import get_task

POLICIES = Path(__file__).resolve().parents[1] / "policies"
SHIPPED = sorted(POLICIES.glob("*/*.msgpack"))


def test_policies_are_shipped_for_the_paper_tasks():
    assert {path.parent.name for path in SHIPPED} >= {
        "active_sensing", "emitter", "khepera", "sonar_nav", "tetherball"
    }  # fmt: skip


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_a_shipped_policy_plays_an_episode_of_its_task(path: Path):
    task = get_task(path.parent.name)
    name = CHECKPOINT_PREFIX + str(path)
    row = evaluate(task, name, resolve_policy(task, name), episodes=1, seed=0)
    assert row.episodes == 1 and row.mean_length >= 1
