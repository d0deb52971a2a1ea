"""``zenrl tune``: grid-search a hand-crafted controller's parameters and store the best.

Every combination plays the same seeded episodes (common random numbers, so differences are
the parameters', not the luck's); the best by mean return (or success rate) is written as a
``controller`` policy file (:mod:`shared.policies.controller`) with the whole grid in its meta,
so the tuned baseline that a results doc reports can be replayed by anyone.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

from shared.bus.messages import Weights
from shared.evaluation import EvaluationRow, evaluate
from shared.policies.controller import build_controller
from shared.policies.loading import TASK_ARGS_META
from shared.tasks import TaskSpec

OBJECTIVES = ("return", "success")


def parse_grid(items: Sequence[str]) -> dict[str, list[float]]:
    """``["threshold=0.5,1,1.5", "close_cm=30"]`` -> ``{"threshold": [0.5, 1, 1.5], ...}``."""
    grid: dict[str, list[float]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--grid takes NAME=V1,V2,..., got {item!r}")
        try:
            grid[key.strip()] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--grid {key}: values must be numbers, got {values!r}") from None
        if not grid[key.strip()]:
            raise ValueError(f"--grid {key}: no values")
    if not grid:
        raise ValueError("--grid: give at least one NAME=V1,V2,...")
    return grid


def tune(
    task: TaskSpec,
    controller: str,
    grid: Mapping[str, Sequence[float]],
    episodes: int,
    seed: int,
    task_args: Mapping[str, Any] | None = None,
    objective: str = "return",
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """The best parameters and one row per combination (params, return, success, outcomes)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    names = list(grid)
    rows: list[dict[str, Any]] = []
    for values in itertools.product(*(grid[n] for n in names)):
        params = dict(zip(names, values, strict=True))
        build_controller(task, controller, params)  # a bad name or parameter fails before play

        def make(env: Any, p: dict[str, Any] = params) -> Any:
            return build_controller(task, controller, p, env)

        row: EvaluationRow = evaluate(
            task,
            controller,
            make,
            episodes,
            seed,
            dict(task_args or {}),
        )
        rows.append(
            {
                "params": params,
                "mean_return": row.mean_return,
                "ci95_return": row.ci95_return,
                "success_rate": row.success_rate,
                "mean_length": row.mean_length,
                "outcomes": row.outcomes,
            }
        )
    key = "mean_return" if objective == "return" else "success_rate"
    best = max(rows, key=lambda r: (r[key], r["mean_return"]))
    return dict(best["params"]), rows


def tuned_weights(
    task: TaskSpec,
    controller: str,
    params: Mapping[str, float],
    rows: list[dict[str, Any]],
    tuning: Mapping[str, Any],
) -> Weights:
    """The tuned controller as a policy file's Weights message."""
    meta = {
        "family": "controller",
        "task": task.name,
        "controller": controller,
        "params": dict(params),
        "tuning": {**dict(tuning), "grid_results": rows},
        TASK_ARGS_META: dict(tuning.get("task_args", {})),
    }
    return Weights(
        job_id=f"tune-{task.name}-{controller}",
        learner_id="zenrl-tune",
        seq=0,
        version=1,
        params={},
        meta=meta,
    )
