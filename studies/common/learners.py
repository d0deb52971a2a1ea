"""The learner a study trains: the one the learner service would host for the same section."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from shared.algorithms.registry import ALGORITHMS, TaskContext, validate_algorithm
from shared.tasks.base import TaskSpec


def build_learner(
    task: TaskSpec,
    task_args: Mapping[str, Any],
    algorithm: str,
    config: Mapping[str, Any],
    seed: int,
    obs_space: Any,
    action_space: Any,
) -> Any:
    """The learner the service would host for this algorithm section and seed."""
    cfg = validate_algorithm(algorithm, dict(config), seed)
    context = TaskContext(task, dict(task_args), seed)
    return ALGORITHMS[algorithm]().build(cfg, obs_space, action_space, context)
