"""Active-sensing reproductions on ``zenrl/ActiveSensing-v0`` (Kwok and Fox, IROS 2004).

``zenrl figures active_sensing fig3 [--experiment experiments/active_sensing_lspi.toml]
[--episodes 1500] [--baselines POLICY,...] [--baseline-episodes 300] [--eval-episodes 300]``
    Fig. 3(a)(b): LSPI learning online, one policy evaluation per batch of episodes (the
    experiment's ``batch_episodes``), epsilon-greedy as the actors explore; average reward and
    success ratio per batch, with the hand-tuned baselines' levels over the same kind of
    episodes drawn as lines. Then the learned policy, frozen and greedy, on ``--eval-episodes``
    episodes, and its policy file. Writes ``<tag>_fig3.csv``, ``.png``, ``.json`` and
    ``<tag>_policy.msgpack`` under ``--out`` (default ``docs/results/active_sensing``).

``zenrl figures active_sensing table1 [--policies P,...] [--episodes 45] [--hard]``
    Table 1's columns for each policy on the same seeded episodes: goals, misses, average miss
    distance with its sd, kick failures (failed grabs) and lost balls; ``--hard`` plays them in
    ``zenrl/ActiveSensingHard-v0``, the stand-in for the real robots. ``<tag>_table1.md/.json``.
``zenrl figures active_sensing opponent [--policy FILE] [--episodes 1000]``
    Fig. 3(c): with a randomly placed opponent that walks to the ball and kicks it, the fraction
    of episodes with the ball lost per batch: the no-opponent policy ``--policy`` (a level),
    LSPI warm-started from its A and b (embedded into the ``eq6_opponent`` features) and LSPI
    from scratch. ``<tag>_opponent.csv`` / ``.png`` / ``.json``.
``zenrl figures active_sensing ceiling [--episodes 300] [--error-deg 2.5] [--task-arg K=V ...]``
    how well *any* sensing strategy could do: an oracle that knows its true pose error looks at
    the landmark nearest ahead (alternating with the second) whenever the heading error exceeds
    ``--error-deg`` or the position error 15 cm, and at the ball otherwise and below 30 cm - the
    pointing rule with a perfect trigger. ``<tag>_ceiling.json``.
``zenrl figures active_sensing looks [--policy P] [--episodes 200]``
    what a policy looks at as a function of the ball's estimated distance (the paper's analysis:
    landmarks at 25-30 cm before docking): ``<tag>_looks.csv`` / ``.png``.

The learner is the one the learner service hosts, fed the same transition batches an actor
sends (:mod:`services.evaluator.trials`); the bus is left out so the run is one process.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluator.contenders import resolve_policy
from services.evaluator.figure_files import pyplot, write_csv
from services.evaluator.trials import greedy_controller, learning_trials
from shared.bus.messages import Weights, encode_message
from shared.evaluation import evaluate
from shared.experiment import load_experiment
from shared.policies.loading import TASK_ARGS_META
from shared.tasks import get_task
from shared.tasks.active_sensing.env import OBS_BEARINGS

TASK = "active_sensing"
OUT = "docs/results/active_sensing"
DEFAULT_BASELINES = (
    "checkpoint:policies/active_sensing/pointing_tuned.msgpack,"
    "checkpoint:policies/active_sensing/panning_tuned.msgpack,ball"
)


def per_batch(trials: Sequence[Any], size: int) -> list[dict[str, float]]:
    rows = []
    for start in range(0, len(trials), size):
        block = trials[start : start + size]
        rows.append({"episodes": float(start + len(block)),
                     "average_reward": float(np.mean([t.episode_return for t in block])),
                     "success_ratio": float(np.mean([t.success for t in block]))})  # fmt: skip
    return rows


def fig3(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    experiment = load_experiment(args.experiment)
    if experiment.task != TASK or experiment.algorithm.name != "lspi":
        raise SystemExit(f"{args.experiment}: needs task {TASK!r} and algorithm 'lspi'")
    config = dict(experiment.algorithm.config)
    batch = int(config.get("batch_episodes", 50))
    seed = experiment.seed if args.seed is None else args.seed
    started = time.monotonic()
    trials, learner = learning_trials(task, "lspi", config, seed, args.episodes,
                                      experiment.task_args)  # fmt: skip
    learn_s = time.monotonic() - started
    rows = per_batch(trials, batch)
    names = [n.strip() for n in args.baselines.split(",") if n.strip()]
    baselines = {}
    for name in names:
        row = evaluate(task, name, resolve_policy(task, name), args.baseline_episodes,
                       10_000 + seed, experiment.task_args)  # fmt: skip
        baselines[_label(name)] = {
            "average_reward": row.mean_return,
            "success_ratio": row.success_rate,
            "outcomes": row.outcomes,
        }
    learned = evaluate(task, "learned", lambda env: greedy_controller(learner),
                       args.eval_episodes, 10_000 + seed, experiment.task_args)  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_fig3.csv")
    params, meta = learner.variables()
    meta = dict(
        meta,
        experiment=Path(args.experiment).name,
        seed=seed,
        episodes=args.episodes,
        **{TASK_ARGS_META: dict(experiment.task_args)},
    )  # what `learned` played on
    version = max(1, int(meta.get("updates", 1)))
    policy = Weights(job_id=f"figures-{experiment.name}", learner_id="figures", seq=0,
                     version=version, params=params, meta=meta)  # fmt: skip
    (out / f"{args.tag}_policy.msgpack").write_bytes(encode_message(policy))
    _plot(rows, baselines, out / f"{args.tag}_fig3.png")
    summary = {
        "experiment": args.experiment, "seed": seed, "episodes": args.episodes,
        "batch_episodes": batch, "learn_seconds": round(learn_s, 1), "batches": rows,
        "updates": int(meta.get("updates", 0)), "converged": bool(meta.get("converged", False)),
        "baselines": baselines,
        "learned_greedy": {"episodes": args.eval_episodes, "average_reward": learned.mean_return,
                           "ci95_reward": learned.ci95_return,
                           "success_ratio": learned.success_rate, "outcomes": learned.outcomes},
        "eval_seed": 10_000 + seed,
    }  # fmt: skip
    (out / f"{args.tag}_fig3.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    return summary


DEFAULT_POLICIES = (
    "checkpoint:policies/active_sensing/active_sensing_lspi_seed0.msgpack,"
    "checkpoint:policies/active_sensing/pointing_tuned.msgpack,"
    "checkpoint:policies/active_sensing/panning_tuned.msgpack"
)


def play(task: Any, name: str, episodes: int, seed: int, task_args: dict[str, Any]
         ) -> list[dict[str, Any]]:  # fmt: skip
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
            records.append({"outcome": outcome, "return": total, "looks": looks,
                            "miss_distance": float(info.get("miss_distance", 0.0))})  # fmt: skip
    finally:
        env.close()
    return records


def table1(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    task_args = {"hard": True} if args.hard else {}
    rows = []
    for name in [n.strip() for n in args.policies.split(",") if n.strip()]:
        records = play(task, name, args.episodes, args.seed, task_args)
        misses = [r["miss_distance"] for r in records if r["outcome"] == "miss"]
        count = {k: sum(r["outcome"] == k for r in records)
                 for k in ("goal", "miss", "failed_grab", "lost", "timeout")}  # fmt: skip
        spread = float(np.std(misses, ddof=1)) if len(misses) > 1 else 0.0
        rows.append({"policy": _label(name), **count,
                     "miss_distance_mean": float(np.mean(misses)) if misses else 0.0,
                     "miss_distance_sd": spread,
                     "average_reward": float(np.mean([r["return"] for r in records]))})  # fmt: skip
    lines = ["| policy | goals | misses | average miss distance | kick failures | lost | reward |",
             "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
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


def opponent(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    experiment = load_experiment(args.experiment)
    config = dict(experiment.algorithm.config, features="eq6_opponent")
    batch = int(config.get("batch_episodes", 50))
    task_args = dict(experiment.task_args, opponent=True)
    path = args.policy.removeprefix("checkpoint:")
    level = evaluate(task, "no-opponent policy", resolve_policy(task, f"checkpoint:{path}"),
                     args.level_episodes, 10_000 + args.seed, task_args)  # fmt: skip
    level_lost = level.outcomes.get("lost", 0) / max(1, level.episodes)
    curves: dict[str, list[float]] = {}
    for label, extra in (("warm start", {"warm_start": path}), ("from scratch", {})):
        trials, _ = learning_trials(task, "lspi", dict(config, **extra), args.seed,
                                    args.episodes, task_args)  # fmt: skip
        curves[label] = [float(np.mean([t.outcome == "lost" for t in trials[i : i + batch]]))
                         for i in range(0, len(trials), batch)]  # fmt: skip
    rows = [{"episodes": float((i + 1) * batch), "lost_warm_start": w, "lost_from_scratch": f,
             "lost_no_opponent_policy": level_lost}
            for i, (w, f) in enumerate(zip(curves["warm start"], curves["from scratch"],
                                           strict=True))]  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_opponent.csv")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    xs = [r["episodes"] for r in rows]
    ax.plot(xs, curves["warm start"], "k-", lw=2.0, label="LSPI, warm start (A, b)")
    ax.plot(xs, curves["from scratch"], "-", lw=1.0, label="LSPI, from scratch")
    ax.axhline(level_lost, ls="--", lw=1.0, label="no-opponent policy")
    ax.set_xlabel("episodes")
    ax.set_ylabel("fraction of episodes with the ball lost")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{args.tag}_opponent.png", dpi=120)
    plt.close(fig)
    summary = {"policy": path, "episodes": args.episodes, "seed": args.seed, "batch": batch,
               "no_opponent_policy": {"episodes": level.episodes, "lost": level_lost,
                                      "outcomes": level.outcomes},
               "curves": curves}  # fmt: skip
    (out / f"{args.tag}_opponent.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    print(f"no-opponent policy loses the ball in {level_lost:.0%}; last 5 batches: warm start "
          f"{np.mean(curves['warm start'][-5:]):.0%}, from scratch "
          f"{np.mean(curves['from scratch'][-5:]):.0%}", file=sys.stderr)  # fmt: skip
    return summary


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
                estimate, truth = info["pose_estimate"], info["robot_pose"]
                heading_error = abs(math.degrees(math.remainder(estimate[2] - truth[2], math.tau)))
                position_error = float(np.hypot(*(estimate[:2] - truth[:2])))
                action = 0
                if obs[0] > 30.0 and (heading_error > args.error_deg or position_error > 15.0):
                    nearest = np.argsort(np.abs(obs[OBS_BEARINGS][1:]), kind="stable") + 1
                    action, turn = int(nearest[turn % 2]), turn + 1
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
            label = task.outcome(bool(terminated), bool(truncated), info, 0.0).label
            counts[label] = counts.get(label, 0) + 1
    finally:
        env.close()
    summary = {"episodes": args.episodes, "seed": args.seed, "error_deg": args.error_deg,
               "task_args": task_args, "outcomes": dict(sorted(counts.items())),
               "success_ratio": counts.get("goal", 0) / args.episodes,
               "average_reward": total / args.episodes}  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}_ceiling.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    print(f"oracle-triggered pointing: {summary['success_ratio']:.0%} goals, reward "
          f"{summary['average_reward']:+.2f}, {summary['outcomes']}", file=sys.stderr)  # fmt: skip
    return summary


LOOK_GROUPS = (("ball", (0,)), ("markers", (1, 2, 3, 4, 5, 6)), ("goals", (7, 8)))
DISTANCE_BINS = np.array([0, 20, 25, 30, 35, 40, 50, 60, 80, 100, 150, 1000.0])


def looks(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    records = play(task, args.policy, args.episodes, args.seed, {})
    pairs = np.array([look for r in records for look in r["looks"]])
    bins = np.digitize(pairs[:, 0], DISTANCE_BINS[1:-1])
    rows = []
    for b in range(DISTANCE_BINS.size - 1):
        chosen = pairs[bins == b, 1].astype(int)
        row = {"from_cm": float(DISTANCE_BINS[b]), "to_cm": float(DISTANCE_BINS[b + 1]),
               "decisions": int(chosen.size)}  # fmt: skip
        for label, targets in LOOK_GROUPS:
            row[label] = float(np.isin(chosen, targets).mean()) if chosen.size else 0.0
        rows.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_looks.csv")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    centres = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for label, _ in LOOK_GROUPS:
        share = np.array([r[label] for r in rows])
        ax.bar(centres, share, bottom=bottom, label=label)
        bottom += share
    ticks = [f"{r['from_cm']:.0f}-{r['to_cm']:.0f}" if r["to_cm"] < 1000
             else f">{r['from_cm']:.0f}" for r in rows]  # fmt: skip
    ax.set_xticks(centres, ticks, rotation=45, fontsize=7)
    ax.set_xlabel("estimated distance to the ball (cm)")
    ax.set_ylabel("share of decisions")
    ax.set_title(f"what {_label(args.policy)} looks at", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{args.tag}_looks.png", dpi=120)
    plt.close(fig)
    return {"rows": rows}


def _label(name: str) -> str:
    return Path(name.removeprefix("checkpoint:")).stem.removesuffix("_tuned")


def _plot(rows: list[dict[str, float]], baselines: dict[str, dict], path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    xs = [r["episodes"] for r in rows]
    styles = iter(("--", "-", ":", "-."))
    for ax, key, label in ((axes[0], "average_reward", "average reward per episode"),
                           (axes[1], "success_ratio", "fraction of goals")):  # fmt: skip
        ax.plot(xs, [r[key] for r in rows], "k-", lw=2.0, label="LSPI (learning)")
        for name, level in baselines.items():
            ax.axhline(level[key], lw=1.0, ls=next(styles, "-"), label=name)
        styles = iter(("--", "-", ":", "-."))
        ax.set_xlabel("episodes")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _output_arguments(parser: argparse.ArgumentParser, tag: str) -> None:
    """Every figure's ``--tag`` (file name prefix) and ``--out`` (folder)."""
    parser.add_argument("--tag", default=tag)
    parser.add_argument("--out", default=OUT)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="zenrl figures active_sensing",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="figure", required=True)
    p = sub.add_parser("fig3", help="Fig. 3(a)(b): LSPI learning curves against tuned baselines")
    p.add_argument("--experiment", default="experiments/active_sensing_lspi.toml")
    p.add_argument("--episodes", type=int, default=1500)
    p.add_argument("--seed", type=int, default=None, help="default: the experiment's")
    p.add_argument("--baselines", default=DEFAULT_BASELINES)
    p.add_argument("--baseline-episodes", type=int, default=300)
    p.add_argument("--eval-episodes", type=int, default=300)
    _output_arguments(p, "fig3")
    p = sub.add_parser("table1", help="Table 1's columns (goals, misses, ...) per policy")
    p.add_argument("--policies", default=DEFAULT_POLICIES)
    p.add_argument("--episodes", type=int, default=45)
    p.add_argument("--seed", type=int, default=20_000)
    p.add_argument("--hard", action="store_true", help="zenrl/ActiveSensingHard-v0")
    _output_arguments(p, "table1")
    p = sub.add_parser("opponent", help="Fig. 3(c): ball lost with an opponent")
    p.add_argument("--experiment", default="experiments/active_sensing_lspi.toml")
    p.add_argument("--policy", default=DEFAULT_POLICIES.split(",")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--level-episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    _output_arguments(p, "fig3c")
    p = sub.add_parser("ceiling", help="an oracle-triggered pointing rule: the attainable rate")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--error-deg", type=float, default=2.5)
    p.add_argument(
        "--task-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an env argument, TOML value (world={kick_direction_noise_deg=1.5})",
    )
    _output_arguments(p, "oracle")
    p = sub.add_parser("looks", help="what a policy looks at against the ball distance")
    p.add_argument("--policy", default=DEFAULT_POLICIES.split(",")[0])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=30_000)
    _output_arguments(p, "learned")
    args = parser.parse_args(argv)
    if args.figure == "table1":
        table1(args)
        return 0
    if args.figure == "opponent":
        opponent(args)
        return 0
    if args.figure == "ceiling":
        ceiling(args)
        return 0
    if args.figure == "looks":
        looks(args)
        return 0
    summary = fig3(args)
    learned = summary["learned_greedy"]
    print(f"LSPI: {summary['updates']} updates in {summary['learn_seconds']} s; learned greedy "
          f"policy {learned['success_ratio']:.0%} goals, reward {learned['average_reward']:+.2f} "
          f"over {learned['episodes']} episodes", file=sys.stderr)  # fmt: skip
    for name, level in summary["baselines"].items():
        print(f"  {name}: {level['success_ratio']:.0%} goals, reward "
              f"{level['average_reward']:+.2f}", file=sys.stderr)  # fmt: skip
    return 0
