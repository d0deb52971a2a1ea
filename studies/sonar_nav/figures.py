"""Sonar navigation reproductions: the thesis's Tables 3-4 and Figs. 16-18, with RuleNavigation.

``zenrl figures sonar_nav protocol --experiment A.toml --experiment B.toml [--runs 5]
[--phases 20] [--train-episodes 10] [--eval-episodes 5] [--seed 0] [--set PATH=VALUE ...]
[--tag NAME] [--out DIR] [--workers 2] [--rule-episodes 100]``

runs the protocol of :mod:`studies.common.phases` ``--runs`` times (the thesis's "5
independent experiments", seeds ``seed .. seed+runs-1``) for each experiment file's learner and
task arguments (``--set`` overrides them all, e.g. ``task_args.randomize=true``), plays the
RuleNavigation teacher for ``--rule-episodes`` episodes on the same task, and writes into
``DIR``:

- ``<tag>_phases.csv``: per variant and phase, Tables 3-4's columns averaged over the runs;
- ``<tag>_runs.csv``: the same per run;
- ``<tag>_tables.md``: Tables 3-4 as markdown, plus the summary lines;
- ``<tag>_summary.json``: per variant the final goal percentage and the first phase reaching 60%;
- ``<tag>_fig16_goal.png``, ``<tag>_fig17_collision.png``, ``<tag>_fig18_goal_steps.png``;
- with ``--compare-thesis RL,TEACHER``, ``<tag>_vs_thesis.md``: those two variants' goal
  percentages per phase next to the thesis's Tables 3 and 4.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from shared.evaluation import run_episode
from shared.experiment import Experiment, parse_experiment
from shared.sweep import parse_set_items, set_path
from shared.tasks import get_task
from studies.common.figure_files import pyplot, write_csv
from studies.common.phases import PhaseResult, first_phase_reaching, phase_table, run_experiment

TASK = "sonar_nav"
COLUMNS = (
    ("goal_pct", "Percentage of times goal reached", "fig16_goal"),
    ("steps_before_collision", "Average steps before collision", "fig17_collision"),
    ("steps_to_goal", "Average steps to reach goal", "fig18_goal_steps"),
)


# The thesis's Tables 3 (RL alone) and 4 (RL with the teacher): goal-reached % per evaluation.
THESIS_GOAL_PCT = {
    "rl": (20, 0, 60, 0, 20, 0, 0, 40, 20, 40, 20, 20, 50, 60, 45, 53.33, 66.67, 65, 76, 80),
    "teacher": (
        20,
        20,
        60,
        33.33,
        60,
        40,
        100,
        53.33,
        60,
        60,
        72,
        80,
        80,
        80,
        80,
        80,
        80,
        80,
        80,
        80,
    ),
}


def thesis_comparison(tables: Mapping[str, list[dict[str, Any]]], rl: str, teacher: str) -> str:
    """Per phase, the thesis's goal % next to ours for the two table learners."""

    def cell(value: Any) -> str:
        return "na" if value is None else f"{value:.1f}"

    lines = [
        "| phase | thesis RL goal % | zenrl RL goal % | RL steps before collision | "
        "RL steps to goal | thesis teacher goal % | zenrl teacher goal % | "
        "teacher steps before collision | teacher steps to goal |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for i, (a, b) in enumerate(zip(tables[rl], tables[teacher], strict=True)):
        if i >= len(THESIS_GOAL_PCT["rl"]):
            break
        cells = [
            str(a["phase"]),
            f"{THESIS_GOAL_PCT['rl'][i]:g}",
            cell(a["goal_pct"]),
            cell(a["steps_before_collision"]),
            cell(a["steps_to_goal"]),
            f"{THESIS_GOAL_PCT['teacher'][i]:g}",
            cell(b["goal_pct"]),
            cell(b["steps_before_collision"]),
            cell(b["steps_to_goal"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def load_variant(path: str, overrides: Mapping[str, Any]) -> Experiment:
    import tomllib

    with open(path, "rb") as handle:
        data = tomllib.load(handle)
    for dotted, value in overrides.items():
        set_path(data, dotted, value)
    experiment = parse_experiment(data)
    if experiment.task != TASK:
        raise SystemExit(f"zenrl figures sonar_nav: {path} is a {experiment.task!r} experiment")
    return experiment


def _one_run(args: tuple[dict[str, Any], int, int, int, int]) -> list[PhaseResult]:
    experiment_map, seed, phases, train_episodes, eval_episodes = args
    import torch

    torch.set_num_threads(1)  # one worker per core: small nets only lose by threading
    experiment = parse_experiment(experiment_map)
    return run_experiment(
        get_task(TASK),
        experiment.algorithm.name,
        experiment.algorithm.config,
        seed,
        experiment.task_args,
        phases,
        train_episodes,
        eval_episodes,
    )


def rule_navigation_line(task_args: Mapping[str, Any], episodes: int, seed: int) -> dict:
    """The teacher's own level on the same task, as the figures' horizontal line."""
    task = get_task(TASK)
    env = task.make_env(**dict(task_args))
    try:
        controller = task.controllers["rule_navigation"](env)
        results = [run_episode(task, env, controller, seed + 10_000 + i) for i in range(episodes)]
    finally:
        env.close()

    def mean_of(label: str) -> float | None:
        steps = [r.length for r in results if r.outcome == label]
        return float(np.mean(steps)) if steps else None

    return {
        "episodes": episodes,
        "goal_pct": 100.0 * float(np.mean([r.outcome == "goal" for r in results])),
        "steps_before_collision": mean_of("bump"),
        "steps_to_goal": mean_of("goal"),
    }


def _cell(value: Any) -> str:
    if value is None:
        return "na"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def tables_markdown(variants: Mapping[str, list[dict[str, Any]]], summary: Mapping) -> str:
    lines = []
    for name, table in variants.items():
        lines += [
            f"### {name}",
            "",
            "| Evaluation No. | Runs | Goal reached (%) | Steps before collision | "
            "Steps to goal | Timeouts (%) |",
            "|---:|---:|---:|---:|---:|---:|",
        ]
        for row in table:
            lines.append(
                "| "
                + " | ".join(
                    _cell(row[k])
                    for k in (
                        "phase",
                        "runs",
                        "goal_pct",
                        "steps_before_collision",
                        "steps_to_goal",
                        "timeout_pct",
                    )
                )
                + " |"
            )
        s = summary["variants"][name]
        lines += [
            "",
            f"Final goal reached: {s['final_goal_pct']:.1f}%; first phase at >= 60%: "
            f"{s['first_phase_60'] or 'never'}.",
            "",
        ]
    rule = summary["rule_navigation"]
    lines.append(
        f"RuleNavigation over {rule['episodes']} episodes: goal {rule['goal_pct']:.1f}%, "
        f"steps to goal {_cell(rule['steps_to_goal'])}."
    )
    return "\n".join(lines) + "\n"


def plot_columns(
    variants: Mapping[str, list[dict[str, Any]]], rule: Mapping[str, Any], out: Path, tag: str
) -> list[Path]:
    plt = pyplot()
    paths = []
    for column, label, stem in COLUMNS:
        fig, ax = plt.subplots(figsize=(6.0, 3.8))
        for name, table in variants.items():
            xs = [r["phase"] for r in table if r[column] is not None]
            ax.plot(
                xs,
                [r[column] for r in table if r[column] is not None],
                marker="o",
                ms=3,
                label=name,
            )
        if rule.get(column) is not None:
            ax.axhline(rule[column], color="k", ls="--", lw=1, label="RuleNavigation")
        if column == "goal_pct":
            ax.set_ylim(-3, 105)  # keep a 100% line off the frame
        ax.set_xlabel("evaluation phase (after 10 training episodes each)")
        ax.set_ylabel(label)
        ax.set_xticks(range(0, len(next(iter(variants.values()))) + 1, 2))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{tag}_{stem}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def protocol(args: argparse.Namespace) -> int:
    overrides = parse_set_items(args.set)
    variants = [load_variant(path, overrides) for path in args.experiment]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (
            v.model_dump(mode="json"),
            args.seed + run,
            args.phases,
            args.train_episodes,
            args.eval_episodes,
        )
        for v in variants
        for run in range(args.runs)
    ]
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        results = list(pool.map(_one_run, jobs))
    tables: dict[str, list[dict[str, Any]]] = {}
    run_rows = []
    for i, variant in enumerate(variants):
        runs = results[i * args.runs : (i + 1) * args.runs]
        tables[variant.name] = phase_table(runs)
        for run, phases in enumerate(runs):
            for row in phase_table([phases]):
                run_rows.append(
                    {"variant": variant.name, "run": run, "seed": args.seed + run, **row}
                )
    rule = rule_navigation_line(variants[0].task_args, args.rule_episodes, args.seed)
    summary = {
        "command": "zenrl figures sonar_nav " + " ".join(args.argv),
        "runs": args.runs,
        "phases": args.phases,
        "train_episodes": args.train_episodes,
        "eval_episodes": args.eval_episodes,
        "task_args": variants[0].task_args,
        "rule_navigation": rule,
        "variants": {
            name: {
                "final_goal_pct": table[-1]["goal_pct"],
                "last5_goal_pct": float(np.mean([r["goal_pct"] for r in table[-5:]])),
                "first_phase_60": first_phase_reaching(table, 60.0),
                "first_phase_80": first_phase_reaching(table, 80.0),
            }
            for name, table in tables.items()
        },
    }
    write_csv(
        [{"variant": n, **r} for n, t in tables.items() for r in t], out / f"{args.tag}_phases.csv"
    )
    write_csv(run_rows, out / f"{args.tag}_runs.csv")
    (out / f"{args.tag}_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / f"{args.tag}_tables.md").write_text(tables_markdown(tables, summary))
    plot_columns(tables, rule, out, args.tag)
    if args.compare_thesis:
        rl, _, teacher = args.compare_thesis.partition(",")
        if rl not in tables or teacher not in tables:
            raise SystemExit(
                f"zenrl figures sonar_nav: --compare-thesis names {rl!r}, {teacher!r}; "
                f"variants: {sorted(tables)}"
            )
        (out / f"{args.tag}_vs_thesis.md").write_text(thesis_comparison(tables, rl, teacher))
    print(json.dumps(summary["variants"], indent=2))
    print(f"RuleNavigation: {rule}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zenrl figures sonar_nav")
    sub = parser.add_subparsers(dest="figure", required=True)
    p = sub.add_parser("protocol", help="Tables 3-4 and Figs. 16-18")
    p.add_argument("--experiment", action="append", required=True, help="an experiment TOML")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--phases", type=int, default=20)
    p.add_argument("--train-episodes", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], help="PATH=VALUE for every variant")
    p.add_argument("--tag", default="paper")
    p.add_argument("--out", default="docs/results/sonar_navigation")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rule-episodes", type=int, default=100)
    p.add_argument(
        "--compare-thesis",
        metavar="RL,TEACHER",
        help="write <tag>_vs_thesis.md: these two variants against Tables 3-4",
    )
    args = parser.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    return protocol(args)


if __name__ == "__main__":
    sys.exit(main())
