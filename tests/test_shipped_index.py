"""policies/index.toml: each task's one shipped policy, what made it, and the seeds it was
chosen on, none of them report seeds; ``--policy shipped`` plays that file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.evaluator.shipped import policies_dir, resolve_shipped, shipped_index
from shared.bus.messages import decode_message
from shared.seeds import SeedRole, check_choice_seeds
from shared.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]
INDEX = shipped_index()


def test_every_task_with_policy_files_names_one_that_exists() -> None:
    assert policies_dir() == ROOT / "policies"
    shipping = {path.parent.name for path in (ROOT / "policies").glob("*/*.msgpack")}
    assert set(INDEX) == shipping
    for task, entry in INDEX.items():
        assert task in TASKS, task
        assert (ROOT / "policies" / entry["file"]).is_file(), entry
        assert (ROOT / entry["experiment"]).is_file(), entry
        assert isinstance(entry["seed"], int) and entry["made_by"], entry


@pytest.mark.parametrize("task", sorted(INDEX))
def test_no_shipped_policy_was_chosen_on_report_seeds(task: str) -> None:
    for chosen in INDEX[task]["chosen_on"]:
        check_choice_seeds(chosen["first"], chosen["count"], f"{task}: {chosen['what']}")


@pytest.mark.parametrize("path", sorted((ROOT / "policies").glob("*/*.msgpack")), ids=str)
def test_every_tuned_file_was_tuned_on_select_seeds(path: Path) -> None:
    meta = decode_message(path.read_bytes()).meta
    if meta.get("family") == "controller":  # a `zenrl tune` file records its episodes
        tuning = meta["tuning"]
        what = f"{path.name}'s grid search"
        assert check_choice_seeds(tuning["seed"], tuning["episodes"], what) is SeedRole.SELECT
        assert tuning["seed_role"] == "select"


def test_shipped_plays_the_index_s_file() -> None:
    def result(policy: str) -> dict[str, object]:
        done = subprocess.run(
            [sys.executable, "-m", "services.cli", "eval", "--task", "khepera", "--policy",
             policy, "--episodes", "3", "--json"],
            cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        return dict(json.loads(done.stdout.strip().splitlines()[-1]))

    shipped, by_path = result("shipped"), result(resolve_shipped("khepera", "shipped"))
    assert shipped == by_path and shipped["seed_role"] == "report"
    refused = subprocess.run(
        [sys.executable, "-m", "services.cli", "eval", "--task", "cartpole", "--policy", "shipped"],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert refused.returncode != 0 and "ships no policy" in refused.stderr
