"""A tuned hand-crafted controller as a policy file (family ``controller``).

``zenrl tune`` searches a controller's parameters (the active-sensing paper's thresholds, "tuned
to give optimal performance") and stores the best ones as an ordinary policy file: a Weights
message with no arrays and ``meta = {"family": "controller", "task", "controller", "params",
"tuning"}``. So a tuned baseline is played, matched and shipped exactly like a learned policy
(``checkpoint:policies/<task>/<name>_tuned.msgpack``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def build_controller(task: Any, name: str, params: Mapping[str, Any], env: Any = None) -> Any:
    """The task's controller ``name`` built with ``params``; ``ValueError`` naming what is wrong
    if the task has no such controller or the controller does not take those parameters."""
    if name not in task.controllers:
        raise ValueError(
            f"task {task.name!r} has no controller {name!r}; known: {sorted(task.controllers)}"
        )
    settings = dict(params)
    try:
        return task.controllers[name](env, **settings)
    except TypeError as exc:
        raise ValueError(f"controller {name!r} does not take {sorted(settings)}: {exc}") from None


class ControllerPolicy:
    """A task's named controller built with stored parameters, behind the Policy interface."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller

    @classmethod
    def from_weights(
        cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any], env: Any = None
    ) -> ControllerPolicy:
        """``env``: the env the controller will play, for controllers that act through it
        (tetherball's analytical player); None for those that only read observations."""
        from shared.tasks import get_task  # the task owns its controllers

        task = get_task(str(meta.get("task")))
        settings = meta.get("params") or {}
        return cls(build_controller(task, str(meta.get("controller")), settings, env))

    def reset(self) -> None:
        self.controller.reset()

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[Any, float]:
        return self.controller.act(obs, rng), 0.0
