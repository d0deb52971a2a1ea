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


class ControllerPolicy:
    """A task's named controller built with stored parameters, behind the Policy interface."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller

    @classmethod
    def from_weights(
        cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any]
    ) -> ControllerPolicy:
        from shared.tasks import get_task  # the task owns its controllers

        task = get_task(str(meta.get("task")))
        name = str(meta.get("controller"))
        if name not in task.controllers:
            raise ValueError(f"task {task.name!r} has no controller {name!r}")
        settings = dict(meta.get("params") or {})
        try:
            controller = task.controllers[name](None, **settings)  # type: ignore[call-arg, arg-type]
        except TypeError as exc:
            raise ValueError(f"controller {name!r} rejects {sorted(settings)}: {exc}") from None
        return cls(controller)

    def reset(self) -> None:
        self.controller.reset()

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[Any, float]:
        return self.controller.act(obs, rng), 0.0
