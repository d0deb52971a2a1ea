"""``zenrl report``: the cross-task results table, ``docs/results/README.md``, on report seeds.

For each task of the report file (``docs/results/report.toml``): every learned policy (one file
per training seed: the shipped one and the recorded runs) and every baseline play the same
``report`` episodes (shared/seeds.py), and the table gives

- the learned policies' mean and IQM of the task's metric over the training seeds, with
  stratified bootstrap 95% intervals (shared/aggregate_stats.py);
- per baseline: the paired difference on the same episodes (per-episode metric, averaged over
  the seeds; bootstrap over episodes), McNemar's exact test on success for the shipped file,
  and the probability of improvement of a training seed over the baseline;
- the verdict: the headline holds where the mean meets the target (the paper's figure, or the
  issue's bar) and every claimed paired interval lies on the better side of zero, over at least
  three training seeds; otherwise it says by how much it misses.

Nothing here chooses: it plays fixed files on fixed seeds.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.evaluator.contenders import PolicyNotFound, play_task_args, resolve_policy
from shared import aggregate_stats as st
from shared.evaluation import play_episodes
from shared.seeds import SeedRole, first_seed, role_of
from shared.tasks import get_task
from studies.report_secondary import (
    SecondaryEntry,
    SecondaryResult,
    evaluate_secondary,
    secondary_markdown,
)

Metric = Literal["success", "length", "return", "match"]
BOOTSTRAP_SEED = 27  # the intervals' resamples: fixed, so the table is the same on a rerun


class TaskEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    task: str
    label: str | None = Field(None, description="the row's name (default: the task's)")
    paper: str
    headline: str
    metric: Metric = Field(
        description="success rate, episode length (lower is better), return, or match: the "
        "share of full two-player matches won (the paired comparison: won minus lost)"
    )
    target: float | None = Field(
        None, description="what the mean must reach: the paper's figure, or the issue's bar"
    )
    learned: list[str] = Field(
        min_length=1,
        description="one policy file per training seed; the first: the one McNemar compares",
    )
    baselines: list[str] = Field(min_length=1)
    must_beat: list[str] | None = Field(
        None,
        description="the baselines the headline says the learned policy beats (default: all); "
        "the others are compared and shown, not part of the verdict",
    )
    episodes: int = Field(gt=0, description="report episodes (matches) per policy")
    task_args: dict[str, Any] = Field(default_factory=dict)
    note: str = Field("", description="said under the task's section: how it is scored, say")


class RecordedRun(BaseModel):
    """A training run the report plays: ``make record-runs`` makes ``file`` with
    ``zenrl train EXPERIMENT --seed SEED`` where it is missing (studies/record_runs.py)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    file: str
    experiment: str
    seed: int


class ReportSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = first_seed(SeedRole.REPORT)
    tasks: list[TaskEntry] = Field(min_length=1)
    secondary: list[SecondaryEntry] = Field(default_factory=list)
    runs: list[RecordedRun] = Field(default_factory=list)


@dataclass(frozen=True)
class Comparison:
    baseline: str
    baseline_score: float
    difference: st.Interval  # learned minus baseline, oriented: above zero is better
    improvement: st.Interval  # P(a training seed scores better than the baseline)
    mcnemar_p: float | None  # the shipped file's success against the baseline's


@dataclass(frozen=True)
class TaskResult:
    task: str  # the row's label
    paper: str
    headline: str
    metric: str
    target: float | None
    seeds: int
    episodes: int
    first_seed: int
    per_seed: list[float]
    mean: st.Interval
    iqm: st.Interval
    comparisons: list[Comparison]
    holds: bool
    verdict: str
    # match: each training seed's share of the matches won, drawn and lost (first baseline)
    match_record: list[dict[str, float]] | None = None
    note: str = ""


def _higher_is_better(metric: Metric) -> bool:
    return metric != "length"


def _per_episode(
    task_name: str, policy: str, entry: TaskEntry, seed: int, args: dict[str, Any]
) -> np.ndarray:
    """The metric of each report episode for ``policy``, on the env of ``args``."""
    task = get_task(task_name)
    results = play_episodes(task, resolve_policy(task, policy), entry.episodes, seed, args)
    if entry.metric == "success":
        return np.array([float(r.success) for r in results])
    if entry.metric == "length":
        return np.array([float(r.length) for r in results])
    return np.array([r.episode_return for r in results])


def _per_match(
    task_name: str, policy: str, baseline: str, entry: TaskEntry, seed: int, args: dict[str, Any]
) -> np.ndarray:
    from shared.tasks.tetherball import tetherball_match_outcomes

    if task_name != "tetherball":
        raise ValueError(f"metric 'match' is for the two-player task, not {task_name}")
    task = get_task(task_name)
    contenders = {policy: resolve_policy(task, policy), baseline: resolve_policy(task, baseline)}
    if policy == baseline:
        raise ValueError(f"{policy} cannot play itself in the report")
    outcomes = tetherball_match_outcomes(contenders, entry.episodes, seed, args)
    return np.array(outcomes, dtype=np.float64)


def evaluate_task(entry: TaskEntry, seed: int, resamples: int = 2000) -> TaskResult:
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    # One env for every contender, so that the episodes pair: what the files record (a
    # context of 36 numbers, say), under the spec's task_args, as `zenrl match` plays them.
    args = play_task_args([*entry.learned, *entry.baselines], entry.task_args)
    sign = 1.0 if _higher_is_better(entry.metric) else -1.0
    comparisons: list[Comparison] = []
    if entry.metric == "match":  # each seed's won-minus-lost per match, per baseline
        per_baseline = {
            b: np.stack([_per_match(entry.task, p, b, entry, seed, args) for p in entry.learned])
            for b in entry.baselines
        }
        first = per_baseline[entry.baselines[0]]
        scores = np.mean(first == 1, axis=1)  # the share of matches won, against the first
        record = [
            {
                "won": float(np.mean(o == 1)),
                "drawn": float(np.mean(o == 0)),
                "lost": float(np.mean(o == -1)),
            }
            for o in first
        ]
        for baseline, outcomes in per_baseline.items():
            zero = np.zeros(outcomes.shape[1])
            comparisons.append(
                Comparison(
                    baseline,
                    0.0,
                    st.paired_bootstrap_ci(outcomes.mean(axis=0), zero, rng, resamples=resamples),
                    st.probability_of_improvement(
                        outcomes.mean(axis=1), np.zeros(1), rng, resamples
                    ),
                    None,
                )
            )
    else:
        record = None
        learned = np.stack([_per_episode(entry.task, p, entry, seed, args) for p in entry.learned])
        scores = learned.mean(axis=1)
        for baseline in entry.baselines:
            base = _per_episode(entry.task, baseline, entry, seed, args)
            mcnemar = None
            if entry.metric == "success":
                mcnemar = st.mcnemar_exact(learned[0] > 0.5, base > 0.5).p_value
            comparisons.append(
                Comparison(
                    baseline,
                    float(base.mean()),
                    st.paired_bootstrap_ci(
                        sign * learned.mean(axis=0), sign * base, rng, resamples=resamples
                    ),
                    st.probability_of_improvement(
                        sign * scores, np.array([sign * float(base.mean())]), rng, resamples
                    ),
                    mcnemar,
                )
            )
    mean = st.stratified_bootstrap_ci(scores, st.mean, rng, resamples)
    iqm = st.stratified_bootstrap_ci(scores, st.iqm, rng, resamples)
    holds, verdict = _verdict(entry, mean, comparisons, len(scores))
    return TaskResult(
        entry.label or entry.task, entry.paper, entry.headline, entry.metric, entry.target,
        len(scores), entry.episodes, seed, [float(s) for s in scores], mean, iqm, comparisons,
        holds, verdict, record, entry.note,
    )  # fmt: skip


def _verdict(
    entry: TaskEntry, mean: st.Interval, comparisons: list[Comparison], seeds: int
) -> tuple[bool, str]:
    metric, misses = entry.metric, []
    if entry.target is not None:
        gap = mean.estimate - entry.target
        if (gap < 0) if _higher_is_better(metric) else (gap > 0):
            misses.append(
                f"the mean, {_value(mean.estimate, metric)}, misses the target of "
                f"{_value(entry.target, metric)} by {_value(abs(gap), metric)}"
            )
    claimed = entry.baselines if entry.must_beat is None else entry.must_beat
    for c in comparisons:
        if c.baseline in claimed and c.difference.low <= 0:
            misses.append(
                f"against {_label(c.baseline)} the paired 95% interval, "
                f"{_interval(c.difference, metric)}, is not above zero"
            )
    plural = "s" if seeds != 1 else ""
    note = "" if seeds >= 3 else f" (only {seeds} training seed{plural}: 3 needed)"
    if misses:
        return False, "does not hold: " + "; ".join(misses) + note
    return seeds >= 3, ("holds" if seeds >= 3 else "holds on this seed") + note


def _label(policy: str) -> str:
    if policy.startswith("checkpoint:"):
        return Path(policy.removeprefix("checkpoint:")).stem
    return policy


def _value(value: float, metric: str) -> str:
    return f"{100 * value:.1f}%" if metric in ("success", "match") else f"{value:.2f}"


def _interval(interval: st.Interval, metric: str) -> str:
    return f"[{_value(interval.low, metric)}, {_value(interval.high, metric)}]"


def _cell(interval: st.Interval, metric: str) -> str:
    return f"{_value(interval.estimate, metric)} {_interval(interval, metric)}"


_INTRO = """# Results across tasks, on report seeds

Written by `{command}` (`zenrl report`, studies/report.py) from `docs/results/report.toml`:
every policy plays the same report episodes (seeds 2,000,000 and up, shared/seeds.py), never
used to train, tune or choose. Intervals are 95% bootstrap intervals: over the training seeds
for the mean and IQM (stratified), over the episodes for the paired differences (the learned
policies' per-episode metric, averaged over the seeds, minus the baseline's; for a length,
the other way round, so that above zero is always better). *P(better)*: the probability that a
training seed scores better than the baseline. *match*: the share of full matches won; its
paired comparison is matches won minus matches lost, as a share of the matches.

| task | paper's headline | metric | training seeds | mean [95%] | IQM [95%] | verdict |
|---|---|---|---|---|---|---|
"""


_COMPARISON_HEADER = """\
| against | its score | learned minus it, paired [95%] | P(better) [95%] | McNemar p |
|---|---|---|---|---|"""


def _record(result: TaskResult) -> str:
    if not result.match_record:
        return ""
    shares = ", ".join(
        f"{100 * r['won']:.0f}/{100 * r['drawn']:.0f}/{100 * r['lost']:.0f}%"
        for r in result.match_record
    )
    return f" Matches won/drawn/lost per training seed: {shares}."


def markdown(
    results: Sequence[TaskResult], command: str, secondary: Sequence[SecondaryResult] = ()
) -> str:
    lines = [_INTRO.format(command=command).rstrip("\n")]
    for r in results:
        verdict = "**holds**" if r.holds else r.verdict
        lines.append(
            f"| {r.task} | {r.headline} | {r.metric} | {r.seeds} | {_cell(r.mean, r.metric)} "
            f"| {_cell(r.iqm, r.metric)} | {verdict} |"
        )
    for r in results:
        played = "matches" if r.metric == "match" else "episodes"
        seeds = ", ".join(_value(score, r.metric) for score in r.per_seed)
        target = "" if r.target is None else f"; the target: {_value(r.target, r.metric)}"
        lines += [
            "",
            f"## {r.task} ({r.paper})",
            "",
            f"{r.episodes} report {played} from seed {r.first_seed}; per training seed: "
            f"{seeds}{target}.{_record(r)}",
            "",
            _COMPARISON_HEADER,
        ]
        for c in r.comparisons:
            score = "-" if r.metric == "match" else _value(c.baseline_score, r.metric)
            better = c.improvement
            p = "-" if c.mcnemar_p is None else f"{c.mcnemar_p:.3g}"
            lines.append(
                f"| {_label(c.baseline)} | {score} | {_cell(c.difference, r.metric)} "
                f"| {better.estimate:.2f} [{better.low:.2f}, {better.high:.2f}] | {p} |"
            )
        lines += ["", f"Verdict: {r.verdict}."]
        if r.note:
            lines += ["", r.note]
    lines += secondary_markdown(secondary)
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="zenrl report", description=__doc__.split("\n")[0])
    parser.add_argument("--spec", default="docs/results/report.toml")
    parser.add_argument("--out", default="docs/results/README.md")
    parser.add_argument("--json", help="also write every figure as JSON here")
    parser.add_argument("--task", action="append", default=[], help="only these tasks")
    parser.add_argument("--resamples", type=int, default=2000)
    args = parser.parse_args(argv)
    try:
        spec = ReportSpec.model_validate(tomllib.loads(Path(args.spec).read_text()))
    except (OSError, tomllib.TOMLDecodeError, ValidationError) as exc:
        raise SystemExit(f"zenrl report: {args.spec}: {exc}") from None
    seed = spec.seed
    last = max([e.episodes for e in spec.tasks] + [e.episodes for e in spec.secondary])
    if role_of(seed, last) is not SeedRole.REPORT:
        raise SystemExit(f"zenrl report: seeds {seed}..{seed + last - 1} are not report seeds")
    entries = [e for e in spec.tasks if not args.task or e.task in args.task]
    extras = [e for e in spec.secondary if not args.task or e.task in args.task]
    results = []
    for entry in entries:
        try:
            result = evaluate_task(entry, seed, args.resamples)
        except (PolicyNotFound, KeyError, ValueError) as exc:
            raise SystemExit(
                f"zenrl report: {entry.label or entry.task}: {exc.args[0]} "
                "(`make record-runs` trains the recorded runs that are missing)"
            ) from None
        print(f"{entry.task}: {result.verdict}", flush=True)
        results.append(result)
    secondary = []
    for extra in extras:
        try:
            secondary.append(evaluate_secondary(extra, seed, args.resamples))
        except (PolicyNotFound, KeyError, ValueError) as exc:
            raise SystemExit(f"zenrl report: {extra.label}: {exc.args[0]}") from None
        print(f"{extra.label}: {secondary[-1].figure.estimate:.4g}", flush=True)
    command = (
        "make report" if not args.task else f"zenrl report --task {' --task '.join(args.task)}"
    )
    Path(args.out).write_text(markdown(results, command, secondary))
    if args.json:
        figures = {
            "tasks": [asdict(r) for r in results],
            "secondary": [asdict(r) for r in secondary],
        }
        Path(args.json).write_text(json.dumps(figures, indent=1))
    print(f"wrote {args.out}")
    return 0
