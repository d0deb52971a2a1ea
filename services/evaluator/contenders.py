"""Turning policy names into controllers: a task's hand-crafted controller or a checkpoint."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

from shared.bus.codec import DecodeError
from shared.bus.messages import Weights
from shared.policies.loading import (
    TASK_ARGS_META,
    decode_policy_file,
    learned_controller_factory,
)
from shared.tasks import Controller, TaskSpec

CHECKPOINT_PREFIX = "checkpoint:"


class PolicyNotFound(ValueError):
    """A policy name that is neither a controller of the task nor a readable checkpoint."""


def _checkpoint_weights(name: str) -> Weights:
    """The Weights in ``checkpoint:PATH`` (a job folder means its ``policy-final.msgpack``)."""
    path = Path(name[len(CHECKPOINT_PREFIX) :])
    if path.is_dir():
        path = path / "policy-final.msgpack"
    try:
        payload = path.read_bytes()
    except OSError as exc:
        raise PolicyNotFound(f"checkpoint {path}: {exc.strerror or exc}") from None
    try:
        return decode_policy_file(payload)
    except DecodeError as exc:
        raise PolicyNotFound(f"checkpoint {path} is not a policy file: {exc}") from None


def resolve_policy(task: TaskSpec, name: str) -> Callable[[gym.Env], Controller]:
    if name.startswith(CHECKPOINT_PREFIX):
        return learned_controller_factory(_checkpoint_weights(name))
    if name in task.controllers:
        return task.controllers[name]
    known = ", ".join(sorted(task.controllers)) or "none"
    raise PolicyNotFound(
        f"unknown policy {name!r} for task {task.name}: hand-crafted controllers are {known}, "
        f"or use {CHECKPOINT_PREFIX}PATH"
    )


def recorded_task_args(name: str) -> dict[str, Any] | None:
    """The env arguments a policy file says it plays on (its meta's ``task_args``: the
    evaluation task args of the experiment that trained it), or None for a hand-crafted
    controller or a file that records none (written before files carried them)."""
    if not name.startswith(CHECKPOINT_PREFIX):
        return None
    recorded = _checkpoint_weights(name).meta.get(TASK_ARGS_META)
    if recorded is None:
        return None
    if not isinstance(recorded, dict):
        raise PolicyNotFound(f"{name}: meta {TASK_ARGS_META!r} is {recorded!r}, not a map")
    return dict(recorded)


def play_task_args(names: Sequence[str], given: Mapping[str, Any]) -> dict[str, Any]:
    """The env arguments to play ``names`` on: what their policy files record, with ``given``
    (the user's ``--task-arg``) over it, key by key. As RLlib restores a checkpoint's env_config:
    a file trained on other observations (a context of 36 numbers, say) plays on them without
    the user retyping its experiment. Two files that record different values for a key the user
    did not give are a ``ValueError`` naming both."""
    merged: dict[str, Any] = {}
    source: dict[str, str] = {}
    for name in names:
        for key, value in (recorded_task_args(name) or {}).items():
            if key in given:
                continue
            if key in merged and merged[key] != value:
                raise ValueError(
                    f"{source[key]} records task arg {key}={merged[key]!r} and {name} records "
                    f"{value!r}; choose one with --task-arg {key}=..."
                )
            merged[key], source[key] = value, name
    return {**merged, **given}
