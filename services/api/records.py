"""A job as the store holds it, and the rules of its state.

Job states: ``queued`` (created) → ``running`` (the learner reports running) → ``done`` (the final
evaluation arrives). ``failed`` and ``stopped`` come from the learner, or ``stopped`` at once when
a queued job is stopped. Terminal states never change again.
"""

from __future__ import annotations

import json
import math
import sqlite3
from dataclasses import dataclass
from typing import Any

JOB_STATES = ("queued", "running", "done", "failed", "stopped")
TERMINAL_STATES = ("done", "failed", "stopped")


@dataclass(frozen=True)
class JobRecord:
    """One row of ``jobs`` with its JSON columns decoded."""

    id: str
    name: str
    spec: dict[str, Any]  # the validated experiment, as JSON
    state: str
    learner_state: str  # the learner's last reported state, "" before its first report
    created_at: float
    updated_at: float
    env_steps: int
    episodes: int
    updates: int
    weights_version: int
    metrics: dict[str, float | None]  # None where the learner reported NaN or inf
    dropped: dict[str, int]  # drop counts reported by the learner
    message: str
    last_evaluation: dict[str, Any] | None  # {phase, weights_version, env_steps, rows}
    final_evaluation: dict[str, Any] | None  # the same for the final evaluation
    stop_requested_at: float | None = None  # when POST /stop came for the live job
    learner_done_at: float | None = None  # when the learner first reported done

    @property
    def phase(self) -> str | None:
        """What a live job is doing now; None once it has ended."""
        if self.state == "queued":
            return "starting" if self.learner_state == "starting" else "waiting"
        if self.state == "running":
            return "final_evaluation" if self.learner_state == "done" else "training"
        return None


def state_after_status(state: str, learner_state: str) -> str:
    """The job state after a learner status report (the learner saying done keeps it running)."""
    if state in TERMINAL_STATES:
        return state
    if learner_state in ("running", "done"):
        return "running"
    if learner_state in ("failed", "stopped"):
        return learner_state
    return state


def finite_or_none(metrics: dict[str, float]) -> dict[str, float | None]:
    # JSON has no NaN; a diverged loss shows as null rather than breaking every response.
    return {k: v if math.isfinite(v) else None for k, v in metrics.items()}


def job_from_row(row: sqlite3.Row) -> JobRecord:
    def decoded(name: str) -> Any:
        return json.loads(row[name]) if row[name] is not None else None

    return JobRecord(
        id=row["id"],
        name=row["name"],
        spec=decoded("spec"),
        state=row["state"],
        learner_state=row["learner_state"],
        created_at=row["created_at"],
        updated_at=row["updated_at"],
        env_steps=row["env_steps"],
        episodes=row["episodes"],
        updates=row["updates"],
        weights_version=row["weights_version"],
        metrics=decoded("metrics"),
        dropped=decoded("dropped"),
        message=row["message"],
        last_evaluation=decoded("last_evaluation"),
        final_evaluation=decoded("final_evaluation"),
        stop_requested_at=row["stop_requested_at"],
        learner_done_at=row["learner_done_at"],
    )
