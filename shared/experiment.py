"""Experiment files: TOML validated by pydantic, unknown keys rejected at every level.

An experiment names a task, an algorithm with its config section, a budget, a stop rule and how
to evaluate. The algorithm section is validated against that algorithm's frozen config dataclass
by the learner registry (``shared.algorithms``); here it stays a plain table so that
``shared`` does not depend on torch.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AlgorithmSection(_Strict):
    name: str = Field(description="learner algorithm, e.g. 'ppo'")
    config: dict[str, Any] = Field(default_factory=dict, description="the algorithm's config")


class BudgetSection(_Strict):
    env_steps: int = Field(gt=0, description="stop after this many env steps reach the learner")
    wall_seconds: float = Field(default=3600.0, gt=0, description="stop after this long")


class StopSection(_Strict):
    eval_mean_return: float | None = Field(
        default=None, description="stop once a periodic evaluation's mean return reaches this"
    )


class ActorsSection(_Strict):
    """How many actors of the shared pool serve the job (``services/sim_actor/pool.py``)."""

    min: int = Field(
        default=1,
        ge=1,
        le=256,
        description="actors the job should keep: the pool moves actors from jobs above their "
        "minimum to a job below it",
    )
    count: int = Field(
        default=2,
        ge=1,
        le=256,
        description="most actors the job takes from the pool (and the launcher starts)",
    )
    batch_size: int = Field(default=256, ge=1, le=65536, description="transitions per message")
    envs_per_actor: int = Field(
        default=1,
        ge=1,
        le=256,
        description="envs one actor process steps side by side, choosing their actions in one "
        "batched policy call (a vectorised actor)",
    )

    @model_validator(mode="after")
    def _min_within_count(self) -> ActorsSection:
        if self.min > self.count:
            raise ValueError(f"actors.min ({self.min}) must not exceed actors.count ({self.count})")
        return self


class EvaluationSection(_Strict):
    every_updates: int = Field(default=5, ge=1, description="evaluate current weights every K")
    episodes: int = Field(default=10, ge=1, description="episodes per periodic evaluation")
    final_episodes: int = Field(default=25, ge=1, description="episodes per policy, final match")
    seed: int = Field(
        default=1_000_000,
        ge=0,
        description="first evaluation episode seed: the first select seed by default (a job's "
        "evaluation chooses when a stop target stops it, and which run a sweep keeps); never "
        "report seeds (shared/seeds.py)",
    )
    baselines: tuple[str, ...] = Field(
        default=(), description="hand-crafted controllers the final match plays against"
    )
    task_args: dict[str, Any] = Field(
        default_factory=dict,
        description="task arguments for evaluation episodes, over the experiment's task_args "
        "(e.g. score with the paper's reward while training on a shaped one)",
    )
    final_matches: int = Field(
        default=0,
        ge=0,
        le=1000,
        description="a two-player task's full matches the final weights play against each "
        "baseline after the final episodes (tetherball: Table I's matches), from seed",
    )

    @model_validator(mode="after")
    def _no_report_seeds(self) -> EvaluationSection:
        # A job's evaluation chooses (a stop target, a sweep's pick), so it plays select (or
        # train) seeds, never those a results table reports.
        from shared.seeds import reaches_report_seeds

        played = max(self.episodes, self.final_episodes, self.final_matches)
        problem = reaches_report_seeds(self.seed, played)
        if problem:
            raise ValueError(f"a job's evaluation (evaluation.seed) {problem}")
        return self


class CheckpointSection(_Strict):
    every_updates: int = Field(default=10, ge=1, description="checkpoint every N updates")


class Experiment(_Strict):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    task: str = Field(description="task name from the task registry, e.g. 'cartpole'")
    seed: int = Field(default=0, ge=0)
    task_args: dict[str, Any] = Field(default_factory=dict, description="task keyword arguments")
    algorithm: AlgorithmSection
    budget: BudgetSection
    stop: StopSection = StopSection()
    actors: ActorsSection = ActorsSection()
    evaluation: EvaluationSection = EvaluationSection()
    checkpoint: CheckpointSection = CheckpointSection()

    @property
    def evaluation_task_args(self) -> dict[str, Any]:
        return {**self.task_args, **self.evaluation.task_args}

    @field_validator("task")
    @classmethod
    def _known_task(cls, value: str) -> str:
        from shared.tasks import TASKS  # local: the registry imports the task packages

        if value not in TASKS:
            raise ValueError(f"unknown task {value!r}; known: {sorted(TASKS)}")
        return value

    @model_validator(mode="after")
    def _matches_need_a_two_player_task(self) -> Experiment:
        from shared.tasks import TASKS

        if self.evaluation.final_matches and TASKS[self.task].two_player_matches is None:
            raise ValueError(
                f"evaluation.final_matches: task {self.task!r} has no two-player "
                f"matches; only single-player episodes"
            )
        return self


def parse_experiment(data: dict[str, Any]) -> Experiment:
    """Validate a parsed TOML/JSON experiment; raises ``pydantic.ValidationError``."""
    return Experiment.model_validate(data)


def load_experiment(path: str | Path) -> Experiment:
    with open(path, "rb") as handle:
        return parse_experiment(tomllib.load(handle))
