"""The task registry: every task zenrl can train and evaluate, by name."""

from __future__ import annotations

from shared.tasks.active_sensing import ACTIVE_SENSING
from shared.tasks.base import Controller, Outcome, TaskSpec
from shared.tasks.cartpole import CARTPOLE
from shared.tasks.emitter import EMITTER
from shared.tasks.khepera import KHEPERA
from shared.tasks.mountain_car import MOUNTAIN_CAR
from shared.tasks.sonar_nav import SONAR_NAV
from shared.tasks.tetherball import TETHERBALL

TASKS: dict[str, TaskSpec] = {
    task.name: task
    for task in (CARTPOLE, EMITTER, SONAR_NAV, KHEPERA, ACTIVE_SENSING, TETHERBALL, MOUNTAIN_CAR)
}


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known: {sorted(TASKS)}") from None


__all__ = ["TASKS", "Controller", "Outcome", "TaskSpec", "get_task"]
