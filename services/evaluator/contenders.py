"""Turning policy names into controllers: a task's hand-crafted controller or a checkpoint."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import gymnasium as gym

from shared.bus.codec import DecodeError
from shared.policies.loading import decode_policy_file, learned_controller_factory
from shared.tasks import Controller, TaskSpec

CHECKPOINT_PREFIX = "checkpoint:"


class PolicyNotFound(ValueError):
    """A policy name that is neither a controller of the task nor a readable checkpoint."""


def resolve_policy(task: TaskSpec, name: str) -> Callable[[gym.Env], Controller]:
    if name.startswith(CHECKPOINT_PREFIX):
        path = Path(name[len(CHECKPOINT_PREFIX) :])
        if path.is_dir():
            path = path / "policy-final.msgpack"
        try:
            payload = path.read_bytes()
        except OSError as exc:
            raise PolicyNotFound(f"checkpoint {path}: {exc.strerror or exc}") from None
        try:
            weights = decode_policy_file(payload)
        except DecodeError as exc:
            raise PolicyNotFound(f"checkpoint {path} is not a policy file: {exc}") from None
        return learned_controller_factory(weights)
    if name in task.controllers:
        return task.controllers[name]
    known = ", ".join(sorted(task.controllers)) or "none"
    raise PolicyNotFound(
        f"unknown policy {name!r} for task {task.name}: hand-crafted controllers are {known}, "
        f"or use {CHECKPOINT_PREFIX}PATH"
    )
