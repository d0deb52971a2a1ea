"""The golden set (issue 24): what `zenrl eval` and `zenrl match` print with ``--json`` for every
shipped policy and its task's hand-crafted controllers, on fixed seeds, and one seeded
in-process training run per algorithm (``tests/golden/training.py``). Recorded before the
redesign of the house; ``tests/test_golden.py`` keeps the behaviour identical.

Record again only on purpose, when behaviour is meant to change:
``python -m tests.golden.record``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).resolve().parent / "data"
# Tasks with no shipped policy still get their controllers' match.
CONTROLLER_ONLY_TASKS = ("cartpole",)
TWO_PLAYER_TASKS = ("tetherball",)
EPISODES = 3  # per policy; a two-player task plays one full match per pair
SEED = 0
EVAL_SEED = 10_000


@dataclass(frozen=True)
class Case:
    name: str  # the file under data/
    argv: tuple[str, ...]  # after `zenrl` (or after ``python -m module``)
    module: str = "services.cli"

    def run(self) -> dict[str, Any]:
        done = subprocess.run(
            [sys.executable, "-m", self.module, *self.argv],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=600,
            check=False,
        )
        if done.returncode != 0:
            raise RuntimeError(f"{self.module} {' '.join(self.argv)} failed: {done.stderr[-2000:]}")
        return dict(json.loads(done.stdout.strip().splitlines()[-1]))

    @property
    def path(self) -> Path:
        return DATA / f"{self.name}.json"


def _controllers(task: str) -> list[str]:
    from shared.tasks import get_task

    return sorted(get_task(task).controllers)


def cases() -> list[Case]:
    found: list[Case] = []
    for policy in sorted((ROOT / "policies").glob("*/*.msgpack")):
        task, checkpoint = policy.parent.name, f"checkpoint:{policy.relative_to(ROOT)}"
        stem = f"{task}__{policy.stem}"
        found.append(
            Case(
                f"eval__{stem}",
                (
                    "eval",
                    "--task",
                    task,
                    "--policy",
                    checkpoint,
                    "--episodes",
                    str(EPISODES),
                    "--seed",
                    str(EVAL_SEED),
                    "--json",
                ),
            )
        )
        if task in TWO_PLAYER_TASKS:
            for controller in _controllers(task):
                found.append(
                    Case(
                        f"match__{stem}__{controller}",
                        (
                            "match",
                            "--task",
                            task,
                            "--policies",
                            f"{controller},{checkpoint}",
                            "--episodes",
                            "1",
                            "--seed",
                            str(SEED),
                            "--json",
                        ),
                    )
                )
        else:
            policies = ",".join([checkpoint, *_controllers(task)])
            found.append(
                Case(
                    f"match__{stem}",
                    (
                        "match",
                        "--task",
                        task,
                        "--policies",
                        policies,
                        "--episodes",
                        str(EPISODES),
                        "--seed",
                        str(SEED),
                        "--json",
                    ),
                )
            )
    for task in CONTROLLER_ONLY_TASKS:
        found.append(
            Case(
                f"match__{task}__controllers",
                (
                    "match",
                    "--task",
                    task,
                    "--policies",
                    ",".join(_controllers(task)),
                    "--episodes",
                    str(EPISODES),
                    "--seed",
                    str(SEED),
                    "--json",
                ),
            )
        )
    from tests.golden.training import RUNS

    found += [Case(f"train__{name}", (name,), "tests.golden.training") for name in sorted(RUNS)]
    return found


def differences(expected: Any, got: Any, where: str = "") -> list[str]:
    """Where two JSON values differ. Floats may differ by 1e-9 relative (a different CPU's
    rounding); any other difference, a count, an outcome or a float beyond that, is one."""
    if isinstance(expected, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: only in one" for k in sorted(set(expected) ^ set(got))]
        for key in sorted(set(expected) & set(got)):
            out += differences(expected[key], got[key], f"{where}.{key}")
        return out
    if isinstance(expected, list) and isinstance(got, list):
        if len(expected) != len(got):
            return [f"{where}: {len(expected)} items, now {len(got)}"]
        return [
            d
            for i, (e, g) in enumerate(zip(expected, got, strict=True))
            for d in differences(e, g, f"{where}[{i}]")
        ]
    if isinstance(expected, float) and isinstance(got, float) and not isinstance(got, bool):
        if math.isclose(expected, got, rel_tol=1e-9, abs_tol=1e-12):
            return []
    elif expected == got and type(expected) is type(got):
        return []
    return [f"{where}: {expected!r}, now {got!r}"]
