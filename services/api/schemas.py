"""Request and response bodies: ``JobCreate`` in, ``JobPublic`` and ``CurvePublic`` out."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

JobState = Literal["queued", "running", "done", "failed", "stopped"]


class JobCreate(BaseModel):
    """A job to run: an experiment (the TOML file as JSON) and optional overrides."""

    model_config = ConfigDict(extra="forbid")
    experiment: dict[str, Any] = Field(description="the experiment table, as in a TOML file")
    seed: int | None = Field(default=None, description="replaces experiment.seed")
    actors: int | None = Field(default=None, description="replaces experiment.actors.count")

    def experiment_data(self) -> dict[str, Any]:
        """The experiment table with the overrides applied, not yet validated."""
        data = dict(self.experiment)
        if self.seed is not None:
            data["seed"] = self.seed
        if self.actors is not None:
            actors = data.get("actors", {})
            # A non-table "actors" is left as it is for the experiment schema to reject.
            if isinstance(actors, dict):
                data["actors"] = {**actors, "count": self.actors}
        return data


class EvaluationRowPublic(BaseModel):
    policy: str
    episodes: int
    mean_return: float
    ci95_return: float
    mean_length: float
    success_rate: float
    outcomes: dict[str, int]


class MatchRowPublic(BaseModel):
    policy: str
    opponent: str
    matches: int
    matches_won: int
    score: int
    hit_rate: float
    turns: int


class EvaluationPublic(BaseModel):
    phase: Literal["periodic", "final"]
    weights_version: int
    env_steps: int
    rows: list[EvaluationRowPublic]
    matches: list[MatchRowPublic] = Field(
        default_factory=list,
        description="a two-player task's final matches against each baseline, a row per side",
    )


class JobPublic(BaseModel):
    id: str
    name: str
    task: str
    algorithm: str
    state: JobState
    phase: str | None = Field(description="waiting, starting, training or final_evaluation")
    progress: float = Field(ge=0.0, le=1.0, description="env_steps / budget.env_steps")
    env_steps: int
    episodes: int
    updates: int
    weights_version: int
    actors_alive: list[str]
    learners_alive: list[str]
    evaluators_alive: list[str]
    dropped: dict[str, int] = Field(description="drop reason -> count, learner's plus the API's")
    metrics: dict[str, float | None]
    last_evaluation: EvaluationPublic | None
    final_evaluation: EvaluationPublic | None
    message: str
    experiment: dict[str, Any]
    created_at: datetime
    updated_at: datetime


class EpisodePoint(BaseModel):
    env_steps: int = Field(description="sum of the lengths of the job's episodes up to this one")
    episode_return: float
    length: int
    actor_id: str
    policy_version: int
    success: bool
    outcome: str


class EvaluationPoint(BaseModel):
    env_steps: int
    weights_version: int
    phase: Literal["periodic", "final"]
    mean_return: float
    ci95_return: float
    success_rate: float
    policy: str


class CurvePublic(BaseModel):
    episodes: list[EpisodePoint]
    evaluations: list[EvaluationPoint]


class HealthPublic(BaseModel):
    status: Literal["ok", "unavailable"]
    bridge_running: bool
    jobs_active: int
    inbox_depth: int


def describe_errors(exc: ValidationError, prefix: str = "") -> str:
    """One line per error, each naming its field: ``budget.env_steps: Input should be ...``."""
    lines = []
    for error in exc.errors():
        field = ".".join([prefix, *map(str, error["loc"])] if prefix else map(str, error["loc"]))
        lines.append(f"{field}: {error['msg']}" if field else error["msg"])
    return "; ".join(lines)
