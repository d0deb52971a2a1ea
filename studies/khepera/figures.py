"""Modular-RL reproductions on ``zenrl/KheperaForaging-v0``: Fig. 2, Table 3, the 300-trial study.

``zenrl figures khepera fig2 [--runs 5] [--trials 100] [--algorithm ADP] [--t0 100]``
    learning curves of one learner against the handcrafted switch: successes per ten trials and
    decisions per trial (means over ``--runs`` experiments); ``<tag>_fig2.csv`` / ``.png``.
``zenrl figures khepera regret [--runs 3] [--trials 100] [--algorithms ADP,...] [--t0 100,50,25,0]``
    Table 3: unsuccessful trials among the first ``--trials``, per algorithm and T0 (mean; sd;
    count), and Student's t-test of ADP against RTQL-3 over all T0; ``<tag>_regret.csv`` / ``.md``.
``zenrl figures khepera compare [--learn-trials 100] [--trials 300] [--algorithm ADP]``
    the learned switch (frozen, greedy) against the handcrafted one over ``--trials`` trials:
    decisions to the goal (mean, sd), success rates, the feature configurations visited while
    learning, and what the learned switch does where the handcrafted one explores;
    ``<tag>_compare.json`` / ``.md``.

Every command takes ``--seed``, ``--set PATH=VALUE`` (task arguments, e.g.
``task_args.tilt_deg=3``), ``--tag``, ``--out`` (default ``docs/results/khepera``) and
``--workers``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from shared.stats import student_t_test
from shared.sweep import parse_set_items
from shared.tasks import get_task
from studies.common.figure_files import pyplot, write_csv
from studies.common.trials import Trial, controller_trials, greedy_controller, learning_trials

TASK = "khepera"
# The paper's five learners (Section 3.4): ADP and ARTDP differ in the inner loop, the RTQLs in
# the learning rate (RTQL-1: 50 / (100 + n), RTQL-2: 0.1, RTQL-3: 0.25).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "ADP": ("adp", {}),
    "ARTDP": ("artdp", {}),
    "RTQL-1": ("rtql", {"schedule": "search_then_converge"}),
    "RTQL-2": ("rtql", {"schedule": "constant", "learning_rate": 0.1}),
    "RTQL-3": ("rtql", {"schedule": "constant", "learning_rate": 0.25}),
}
PAPER_REGRET = {  # Table 3: mean unsuccessful trials of the first 100 (one run where no sd)
    "ADP": (61, 52, 45, 44),
    "ARTDP": (36, 29, 50, 24),
    "RTQL-1": (53, 69, 47, 66),
    "RTQL-2": (71, 65, 63, 73),
    "RTQL-3": (83, 79, 65, 61),
}
PAPER_T0 = (100.0, 50.0, 25.0, 0.0)


def _handcrafted(task: Any, task_args: Mapping[str, Any]) -> Any:
    """The task's hand-crafted switching controller (built, as any controller, for an env)."""
    env = task.make_env(**task_args)
    try:
        return task.controllers["handcrafted"](env)
    finally:
        env.close()


def _task_args(items: list[str]) -> dict[str, Any]:
    values = parse_set_items(items)
    out = {}
    for dotted, value in values.items():
        prefix, _, key = dotted.partition(".")
        if prefix != "task_args" or not key:
            raise SystemExit(
                f"zenrl figures khepera: --set takes task_args.NAME=VALUE, got {dotted!r}"
            )
        out[key] = value
    return out


def _learn(job: tuple[str, float, int, int, dict[str, Any]]) -> list[Trial]:
    variant, t0, seed, trials, task_args = job
    algorithm, config = VARIANTS[variant]
    results, _ = learning_trials(
        get_task(TASK), algorithm, dict(config, temperature0=t0), seed, trials, task_args
    )
    return results


def _pool_map(jobs: list, workers: int) -> list:
    if workers <= 1:
        return [_learn(job) for job in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_learn, jobs))


def per_ten(trials: Sequence[Trial]) -> list[dict[str, float]]:
    rows = []
    for start in range(0, len(trials), 10):
        block = trials[start : start + 10]
        decisions = float(np.mean([t.decisions for t in block]))
        rows.append(
            {
                "trials": start + len(block),
                "decisions_per_trial": decisions,
                "successes_of_10": float(sum(t.success for t in block)),
            }
        )
    return rows


def fig2(args: argparse.Namespace, task_args: dict[str, Any], out: Path) -> dict:
    task = get_task(TASK)
    jobs = [
        (args.algorithm, args.t0, args.seed + r, args.trials, task_args) for r in range(args.runs)
    ]
    learned = [per_ten(runs) for runs in _pool_map(jobs, args.workers)]
    handcrafted = [
        per_ten(
            controller_trials(
                task, _handcrafted(task, task_args), args.seed + r, args.trials, task_args
            )
        )
        for r in range(args.runs)
    ]
    rows = []
    for i, block in enumerate(learned[0]):
        rows.append(
            {
                "trials": block["trials"],
                "learned_successes_of_10": float(
                    np.mean([r[i]["successes_of_10"] for r in learned])
                ),
                "learned_decisions": float(np.mean([r[i]["decisions_per_trial"] for r in learned])),
                "handcrafted_successes_of_10": float(
                    np.mean([r[i]["successes_of_10"] for r in handcrafted])
                ),
                "handcrafted_decisions": float(
                    np.mean([r[i]["decisions_per_trial"] for r in handcrafted])
                ),
            }
        )
    write_csv(rows, out / f"{args.tag}_fig2.csv")
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    xs = [r["trials"] for r in rows]
    for who, style in (("learned", "o-"), ("handcrafted", "s--")):
        label = f"{args.algorithm}, T0={args.t0:g}" if who == "learned" else "handcrafted"
        axes[0].plot(xs, [r[f"{who}_successes_of_10"] for r in rows], style, ms=3, label=label)
        axes[1].plot(xs, [r[f"{who}_decisions"] for r in rows], style, ms=3, label=label)
    axes[0].set_ylabel("successful trials of 10")
    axes[1].set_ylabel("decisions per trial")
    for ax in axes:
        ax.set_xlabel("trials")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{args.tag}_fig2.png", dpi=120)
    plt.close(fig)
    return {"rows": rows}


def regret(args: argparse.Namespace, task_args: dict[str, Any], out: Path) -> dict:
    variants = [v.strip() for v in args.algorithms.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(
            f"zenrl figures khepera: unknown algorithms {unknown}; known {list(VARIANTS)}"
        )
    t0s = [float(t) for t in args.t0_list.split(",")]
    jobs = [
        (v, t0, args.seed + r, args.trials, task_args)
        for v in variants
        for t0 in t0s
        for r in range(args.runs)
    ]
    results = _pool_map(jobs, args.workers)
    cells: dict[tuple[str, float], list[int]] = {}
    for job, trials in zip(jobs, results, strict=True):
        cells.setdefault((job[0], job[1]), []).append(sum(not t.success for t in trials))
    rows = []
    for (variant, t0), regrets in cells.items():
        rows.append(
            {
                "algorithm": variant,
                "T0": t0,
                "mean": float(np.mean(regrets)),
                "sd": float(np.std(regrets, ddof=1)) if len(regrets) > 1 else 0.0,
                "count": len(regrets),
                "values": " ".join(map(str, regrets)),
            }
        )
    write_csv(rows, out / f"{args.tag}_regret.csv")
    summary: dict[str, Any] = {"rows": rows}
    if "ADP" in variants and "RTQL-3" in variants:
        adp = [x for (v, _), r in cells.items() if v == "ADP" for x in r]
        rtql3 = [x for (v, _), r in cells.items() if v == "RTQL-3" for x in r]
        test = student_t_test(adp, rtql3)
        summary["t_test_adp_vs_rtql3"] = dataclasses.asdict(test)
    (out / f"{args.tag}_regret.md").write_text(regret_markdown(rows, t0s, variants, summary))
    return summary


def regret_markdown(
    rows: list[dict], t0s: list[float], variants: list[str], summary: Mapping[str, Any]
) -> str:
    by = {(r["algorithm"], r["T0"]): r for r in rows}
    head = "| method | " + " | ".join(f"T0 = {t:g}" for t in t0s) + " | paper (T0 = 100/50/25/0) |"
    lines = [head, "|---|" + "---:|" * (len(t0s) + 1)]
    for v in variants:
        cells = [
            f"({by[(v, t)]['mean']:.1f}; {by[(v, t)]['sd']:.1f}; {by[(v, t)]['count']})"
            for t in t0s
        ]
        paper = " / ".join(str(x) for x in PAPER_REGRET[v])
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {paper} |")
    test = summary.get("t_test_adp_vs_rtql3")
    if test:
        lines += [
            "",
            f"Student's t-test, ADP against RTQL-3 over all T0: t = {test['t']:.2f}, "
            f"df = {test['df']:g}, two-sided p = {test['p_two_sided']:.3g} (ADP mean "
            f"{test['mean_a']:.1f}, RTQL-3 mean {test['mean_b']:.1f}).",
        ]
    return "\n".join(lines) + "\n"


def compare(args: argparse.Namespace, task_args: dict[str, Any], out: Path) -> dict:
    task = get_task(TASK)
    algorithm, config = VARIANTS[args.algorithm]
    learning, learner = learning_trials(
        task, algorithm, dict(config, temperature0=args.t0), args.seed, args.learn_trials, task_args
    )
    visited = sorted({s for t in learning for s in t.states})
    seed = args.seed + 1000
    learned = controller_trials(task, greedy_controller(learner), seed, args.trials, task_args)
    handcrafted = controller_trials(
        task, _handcrafted(task, task_args), seed, args.trials, task_args
    )

    def stats(trials: list[Trial]) -> dict[str, float]:
        goals = [t.decisions for t in trials if t.success]
        return {
            "success_rate": float(np.mean([t.success for t in trials])),
            "decisions_to_goal_mean": float(np.mean(goals)) if goals else float("nan"),
            "decisions_to_goal_sd": float(np.std(goals, ddof=1)) if len(goals) > 1 else 0.0,
            "trials": len(trials),
        }

    greedy = {int(s): learner.greedy_action(int(s)) + 1 for s in visited}
    summary = {
        "learn_trials": args.learn_trials,
        "algorithm": args.algorithm,
        "T0": args.t0,
        "task_args": task_args,
        "learned": stats(learned),
        "handcrafted": stats(handcrafted),
        "configurations_visited": len(visited),
        "configurations_possible": 128,
        "learned_module_per_configuration": greedy,
        "regret_while_learning": sum(not t.success for t in learning),
    }
    (out / f"{args.tag}_compare.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zenrl figures khepera")
    sub = parser.add_subparsers(dest="figure", required=True)
    for name in ("fig2", "regret", "compare"):
        p = sub.add_parser(name)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--set", action="append", default=[], help="task_args.NAME=VALUE")
        p.add_argument("--tag", default="khepera")
        p.add_argument("--out", default="docs/results/khepera")
        p.add_argument("--workers", type=int, default=2)
        p.add_argument("--t0", type=float, default=100.0)
        p.add_argument("--algorithm", default="ADP", choices=list(VARIANTS))
        if name == "fig2":
            p.add_argument("--runs", type=int, default=5)
            p.add_argument("--trials", type=int, default=100)
        if name == "regret":
            p.add_argument("--runs", type=int, default=3)
            p.add_argument("--trials", type=int, default=100)
            p.add_argument("--algorithms", default=",".join(VARIANTS))
            p.add_argument("--t0-list", default="100,50,25,0")
        if name == "compare":
            p.add_argument("--learn-trials", type=int, default=100)
            p.add_argument("--trials", type=int, default=300)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    task_args = _task_args(args.set)
    result = {"fig2": fig2, "regret": regret, "compare": compare}[args.figure](args, task_args, out)
    command = "zenrl figures khepera " + " ".join(list(argv) if argv is not None else sys.argv[1:])
    print(json.dumps({"command": command, **result}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
