"""Fixed policies played on seeded episodes: Table 1's columns, what a policy looks at, and the
oracle-triggered ceiling."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluator.contenders import resolve_policy
from shared.tasks import get_task
from shared.tasks.active_sensing.env import OBS_BEARINGS
from studies.common.figure_files import pyplot, write_csv

TASK = "active_sensing"
OUTCOMES = ("goal", "miss", "failed_grab", "lost", "timeout")
LOOK_GROUPS = (("ball", (0,)), ("markers", (1, 2, 3, 4, 5, 6)), ("goals", (7, 8)))
DISTANCE_BINS = np.array([0, 20, 25, 30, 35, 40, 50, 60, 80, 100, 150, 1000.0])


def policy_label(name: str) -> str:
    """A policy's name in tables and legends: its file's stem, without ``_tuned``."""
    return Path(name.removeprefix("checkpoint:")).stem.removesuffix("_tuned")


def play(
    task: Any, name: str, episodes: int, seed: int, task_args: dict[str, Any]
) -> list[dict[str, Any]]:
    """One record per seeded episode: outcome, miss distance, and (distance, action) looks."""
    env = task.make_env(**task_args)
    controller = resolve_policy(task, name)(env)
    records = []
    try:
        for i in range(episodes):
            rng = np.random.default_rng(seed + i)
            obs, info = env.reset(seed=seed + i)
            controller.reset()
            looks, total, done = [], 0.0, False
            while not done:
                action = int(controller.act(obs, rng))
                looks.append((float(obs[0]), action))
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
            outcome = task.outcome(bool(terminated), bool(truncated), info, total).label
            miss = float(info.get("miss_distance", 0.0))
            records.append(
                {"outcome": outcome, "return": total, "looks": looks, "miss_distance": miss}
            )
    finally:
        env.close()
    return records


def _table1_row(name: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    misses = [r["miss_distance"] for r in records if r["outcome"] == "miss"]
    count = {k: sum(r["outcome"] == k for r in records) for k in OUTCOMES}
    return {
        "policy": policy_label(name),
        **count,
        "miss_distance_mean": float(np.mean(misses)) if misses else 0.0,
        "miss_distance_sd": float(np.std(misses, ddof=1)) if len(misses) > 1 else 0.0,
        "average_reward": float(np.mean([r["return"] for r in records])),
    }


def table1(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    task_args = {"hard": True} if args.hard else {}
    rows = [
        _table1_row(name, play(task, name, args.episodes, args.seed, task_args))
        for name in [n.strip() for n in args.policies.split(",") if n.strip()]
    ]
    lines = [
        "| policy | goals | misses | average miss distance | kick failures | lost | reward |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        miss = f"{r['miss_distance_mean']:.1f} +- {r['miss_distance_sd']:.1f} cm"
        lines.append(
            f"| {r['policy']} | {r['goal']} | {r['miss']} | {miss} | "
            f"{r['failed_grab']} | {r['lost']} | {r['average_reward']:+.2f} |"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}_table1.md").write_text("\n".join(lines) + "\n")
    summary = {"episodes": args.episodes, "seed": args.seed, "hard": args.hard, "rows": rows}
    (out / f"{args.tag}_table1.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    print("\n".join(lines))
    return summary


def _oracle_action(obs: Any, info: dict[str, Any], error_deg: float, turn: int) -> tuple[int, int]:
    """The pointing rule with a perfect trigger: the landmark nearest ahead (alternating with
    the second) when the true pose error is large and the ball is not yet close, else the ball;
    the action and the next alternation count."""
    estimate, truth = info["pose_estimate"], info["robot_pose"]
    heading_error = abs(math.degrees(math.remainder(estimate[2] - truth[2], math.tau)))
    position_error = float(np.hypot(*(estimate[:2] - truth[:2])))
    if obs[0] > 30.0 and (heading_error > error_deg or position_error > 15.0):
        nearest = np.argsort(np.abs(obs[OBS_BEARINGS][1:]), kind="stable") + 1
        return int(nearest[turn % 2]), turn + 1
    return 0, turn


def ceiling(args: argparse.Namespace) -> dict[str, Any]:
    from shared.sweep import parse_set_items

    task = get_task(TASK)
    try:
        task_args = parse_set_items(args.task_arg)
        env = task.make_env(**task_args)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"zenrl figures active_sensing ceiling: --task-arg: {exc}") from None
    counts: dict[str, int] = {}
    total = 0.0
    try:
        for i in range(args.episodes):
            obs, info = env.reset(seed=args.seed + i)
            turn, done = 0, False
            while not done:
                action, turn = _oracle_action(obs, info, args.error_deg, turn)
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
            label = task.outcome(bool(terminated), bool(truncated), info, 0.0).label
            counts[label] = counts.get(label, 0) + 1
    finally:
        env.close()
    summary = {
        "episodes": args.episodes,
        "seed": args.seed,
        "error_deg": args.error_deg,
        "task_args": task_args,
        "outcomes": dict(sorted(counts.items())),
        "success_ratio": counts.get("goal", 0) / args.episodes,
        "average_reward": total / args.episodes,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}_ceiling.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    print(
        f"oracle-triggered pointing: {summary['success_ratio']:.0%} goals, reward "
        f"{summary['average_reward']:+.2f}, {summary['outcomes']}",
        file=sys.stderr,
    )
    return summary


def _plot_looks(rows: list[dict[str, Any]], title: str, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    centres = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for label, _ in LOOK_GROUPS:
        share = np.array([r[label] for r in rows])
        ax.bar(centres, share, bottom=bottom, label=label)
        bottom += share
    ticks = [
        f"{r['from_cm']:.0f}-{r['to_cm']:.0f}" if r["to_cm"] < 1000 else f">{r['from_cm']:.0f}"
        for r in rows
    ]
    ax.set_xticks(centres, ticks, rotation=45, fontsize=7)
    ax.set_xlabel("estimated distance to the ball (cm)")
    ax.set_ylabel("share of decisions")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def looks(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    records = play(task, args.policy, args.episodes, args.seed, {})
    pairs = np.array([look for r in records for look in r["looks"]])
    bins = np.digitize(pairs[:, 0], DISTANCE_BINS[1:-1])
    rows = []
    for b in range(DISTANCE_BINS.size - 1):
        chosen = pairs[bins == b, 1].astype(int)
        row = {
            "from_cm": float(DISTANCE_BINS[b]),
            "to_cm": float(DISTANCE_BINS[b + 1]),
            "decisions": int(chosen.size),
        }
        for label, targets in LOOK_GROUPS:
            row[label] = float(np.isin(chosen, targets).mean()) if chosen.size else 0.0
        rows.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_looks.csv")
    title = f"what {policy_label(args.policy)} looks at"
    _plot_looks(rows, title, out / f"{args.tag}_looks.png")
    return {"rows": rows}
