"""Figs. 3-6: contextual REPS learning curves, one per setting of what the figure varies."""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from shared.experiment import load_experiment
from studies.common.figure_files import pyplot, write_csv
from studies.tetherball.learning import reps_run

# Each figure: the setting it varies, where it lives, and the values (the paper's).
SWEEPS: dict[str, tuple[str, str, tuple[Any, ...]]] = {
    "fig3": ("bases per joint", "task_args.n_basis", (3, 4, 5)),
    "fig4": ("demonstrations", "config.demonstrations", (1, 5, 10, 20)),
    "fig5": ("rollouts per iteration", "config.rollouts_per_iteration", (10, 25, 50)),
    "fig6": ("value features", "config.value_features", ("linear", "squared", "kernel")),
}

Curves = dict[str, list[list[tuple[float, float]]]]  # setting -> per run, per block


def _setting(experiment: Any, path: str, value: Any) -> tuple[dict, dict]:
    config, task_args = dict(experiment.algorithm.config), dict(experiment.task_args)
    where, key = path.split(".", 1)
    (config if where == "config" else task_args)[key] = value
    return config, task_args


def _run_one(job: tuple[dict, dict, int, int]) -> list[dict[str, float]]:
    config, task_args, seed, episodes = job
    return reps_run(config, task_args, seed, episodes)["rows"]


def _blocks(rows: list[dict[str, float]], block: int, episodes: int) -> list[tuple[float, float]]:
    """(mean return, hit rate) per block of ``block`` episodes, weighting iterations by their
    rollouts."""
    edges = np.arange(block, episodes + 1, block)
    played = np.array([r["episodes"] for r in rows])
    sizes = np.diff(np.concatenate([[0.0], played]))
    out = []
    for hi in edges:
        mask = (played > hi - block) & (played <= hi)
        weight = sizes[mask]
        ret = np.array([r["mean_return"] for r in rows])[mask]
        hit = np.array([r["hit_rate"] for r in rows])[mask]
        out.append((float(np.average(ret, weights=weight)), float(np.average(hit, weights=weight))))
    return out


def _curves(args: argparse.Namespace, path: str, values: tuple[Any, ...]) -> Curves:
    """Every setting's runs (``--seeds`` each, in parallel), as blocks of episodes."""
    experiment = load_experiment(args.experiment)
    jobs = [
        (*_setting(experiment, path, v), args.seed + s, args.episodes)
        for v in values
        for s in range(args.seeds)
    ]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        runs = list(pool.map(_run_one, jobs))
    curves: Curves = {}
    for (config, task_args, _, _), rows in zip(jobs, runs, strict=True):
        value = (config if path.startswith("config") else task_args)[path.split(".", 1)[1]]
        curves.setdefault(str(value), []).append(_blocks(rows, args.block, args.episodes))
    return curves


def _plot(args: argparse.Namespace, label: str, table: list[dict], curves: Curves) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    xs = [r["episodes"] for r in table]
    for value in curves:
        axes[0].plot(xs, [r[f"return_{value}"] for r in table], label=f"{value}")
        axes[1].plot(xs, [r[f"hit_rate_{value}"] for r in table], label=f"{value}")
    axes[0].set_ylabel("average return")
    axes[1].set_ylabel("hit rate")
    for ax in axes:
        ax.set_xlabel("episodes")
        ax.grid(alpha=0.3)
    axes[1].legend(title=label, fontsize=8)
    fig.suptitle(f"{args.figure}: {label} ({args.seeds} seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(Path(args.out) / f"{args.tag}_{args.figure}.png", dpi=120)
    plt.close(fig)


def sweep(args: argparse.Namespace) -> dict[str, Any]:
    label, path, values = SWEEPS[args.figure]
    curves = _curves(args, path, values)
    table = []
    for i, episodes in enumerate(range(args.block, args.episodes + 1, args.block)):
        row: dict[str, Any] = {"episodes": episodes}
        for value, runs_of in curves.items():
            row[f"return_{value}"] = float(np.mean([r[i][0] for r in runs_of]))
            row[f"hit_rate_{value}"] = float(np.mean([r[i][1] for r in runs_of]))
        table.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(table, out / f"{args.tag}_{args.figure}.csv")
    _plot(args, label, table, curves)
    final_block = {
        v: {
            "return": float(np.mean([r[-1][0] for r in c])),
            "hit_rate": float(np.mean([r[-1][1] for r in c])),
        }
        for v, c in curves.items()
    }
    summary = {
        "figure": args.figure,
        "varies": path,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "block": args.block,
        "experiment": args.experiment,
        "final_block": final_block,
    }
    (out / f"{args.tag}_{args.figure}.json").write_text(json.dumps(summary, indent=2))
    for value, final in final_block.items():
        print(
            f"{args.figure} {value}: last {args.block} episodes return "
            f"{final['return']:+.2f}, hit rate {final['hit_rate']:.0%}",
            file=sys.stderr,
        )
    return summary
