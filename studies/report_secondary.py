"""The cross-task table's secondary results (issue 27, item 7): the papers' other figures, each
replayed on report episodes beside the paper's, with the gap between them.

A row plays one policy (``policy``) on report episodes and gives the mean of a per-episode
metric with a bootstrap 95% interval over the episodes. With ``versus``, both play the same
episodes and the row's figure is the paired difference, policy minus versus. ``paper_value``
is the paper's figure in the same units; the gap is ours minus it. Why the gap is there, or
what would close it, is the row's ``note``: words, while every number comes from the replay.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.evaluator.contenders import play_task_args, resolve_policy
from shared import aggregate_stats as st
from shared.evaluation import EpisodeResult, play_episodes
from shared.tasks import get_task

SecondaryMetric = Literal["success", "length", "return", "lost"]
BOOTSTRAP_SEED = 7  # fixed resamples, so that a rerun writes the same table


class SecondaryEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    label: str
    task: str
    paper: str = Field(description="the paper's figure, in words")
    paper_value: float | None = Field(None, description="the paper's figure in the row's units")
    metric: SecondaryMetric = Field(
        description="success rate, episode length, return, or lost: the share of episodes "
        "whose outcome is 'lost' (the ball, in active sensing)"
    )
    policy: str
    versus: str | None = Field(
        None, description="with it, the row's figure is policy minus versus on the same episodes"
    )
    episodes: int = Field(gt=0)
    task_args: dict[str, Any] = Field(default_factory=dict)
    note: str = Field(
        "", description="the gap's cause, or the paper-faithful change that would close it"
    )


@dataclass(frozen=True)
class SecondaryResult:
    label: str
    paper: str
    paper_value: float | None
    metric: str
    policy: str
    versus: str | None
    episodes: int
    first_seed: int
    policy_score: st.Interval
    versus_score: st.Interval | None
    figure: st.Interval  # the policy's score, or the paired difference with versus
    gap: float | None  # figure minus the paper's value
    note: str


def _metric(results: Sequence[EpisodeResult], metric: SecondaryMetric) -> np.ndarray:
    if metric == "success":
        return np.array([float(r.success) for r in results])
    if metric == "length":
        return np.array([float(r.length) for r in results])
    if metric == "lost":
        return np.array([float(r.outcome == "lost") for r in results])
    return np.array([r.episode_return for r in results])


def evaluate_secondary(entry: SecondaryEntry, seed: int, resamples: int = 2000) -> SecondaryResult:
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    task = get_task(entry.task)
    names = [entry.policy] + ([entry.versus] if entry.versus else [])
    args = play_task_args(names, entry.task_args)  # one env for both, so the episodes pair

    def per_episode(name: str) -> np.ndarray:
        played = play_episodes(task, resolve_policy(task, name), entry.episodes, seed, args)
        return _metric(played, entry.metric)

    ours = per_episode(entry.policy)
    score = st.stratified_bootstrap_ci(ours, st.mean, rng, resamples)
    versus_score, figure = None, score
    if entry.versus is not None:
        theirs = per_episode(entry.versus)
        versus_score = st.stratified_bootstrap_ci(theirs, st.mean, rng, resamples)
        figure = st.paired_bootstrap_ci(ours, theirs, rng, resamples=resamples)
    gap = None if entry.paper_value is None else figure.estimate - entry.paper_value
    return SecondaryResult(
        entry.label, entry.paper, entry.paper_value, entry.metric, entry.policy, entry.versus,
        entry.episodes, seed, score, versus_score, figure, gap, entry.note,
    )  # fmt: skip


def _value(value: float, metric: str, signed: bool = False) -> str:
    sign = "+" if signed else ""
    if metric in ("success", "lost"):
        return f"{100 * value:{sign}.1f}" + ("%" if not signed else " pts")
    return f"{value:{sign}.2f}"


def _cell(interval: st.Interval, metric: str, signed: bool = False) -> str:
    low, high = _value(interval.low, metric, signed), _value(interval.high, metric, signed)
    return f"{_value(interval.estimate, metric, signed)} [{low}, {high}]"


def _label(policy: str) -> str:
    return policy.removeprefix("checkpoint:").rsplit("/", 1)[-1].removesuffix(".msgpack")


def secondary_markdown(results: Sequence[SecondaryResult]) -> list[str]:
    """The section's lines: one table row per result, then each row's note."""
    if not results:
        return []
    lines = [
        "",
        "## Secondary results",
        "",
        "Each paper's other figures, replayed on report episodes from the same first seed. With "
        "two policies the figure is the paired difference on the same episodes (first minus "
        "second); the gap is ours minus the paper's.",
        "",
        "| result | the paper | policy (vs) | episodes | ours [95%] | gap |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        paired = r.versus is not None
        played = _label(r.policy) + (f" vs {_label(r.versus)}" if r.versus else "")
        gap = "-" if r.gap is None else _value(r.gap, r.metric, signed=True)
        lines.append(
            f"| {r.label} | {r.paper} | {played} | {r.episodes} "
            f"| {_cell(r.figure, r.metric, signed=paired)} | {gap} |"
        )
    lines.append("")
    for r in results:
        scores = f"{_label(r.policy)} {_cell(r.policy_score, r.metric)}"
        if r.versus is not None and r.versus_score is not None:
            scores += f", {_label(r.versus)} {_cell(r.versus_score, r.metric)}"
        lines.append(f"- **{r.label}** ({scores}). {r.note}".rstrip())
    return lines
