"""LSPI learning online: Fig. 3(a)(b) against the tuned baselines, and Fig. 3(c) with an
opponent, warm-started from a policy learned without one or from scratch."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluator.contenders import resolve_policy
from shared.bus.messages import Weights, encode_message
from shared.evaluation import evaluate
from shared.experiment import load_experiment
from shared.policies.loading import TASK_ARGS_META
from shared.tasks import get_task
from studies.active_sensing.playing import TASK, policy_label
from studies.common.figure_files import pyplot, write_csv
from studies.common.trials import greedy_controller, learning_trials


def per_batch(trials: Sequence[Any], size: int) -> list[dict[str, float]]:
    rows = []
    for start in range(0, len(trials), size):
        block = trials[start : start + size]
        rows.append(
            {
                "episodes": float(start + len(block)),
                "average_reward": float(np.mean([t.episode_return for t in block])),
                "success_ratio": float(np.mean([t.success for t in block])),
            }
        )
    return rows


def _baselines(task: Any, names: str, episodes: int, seed: int, task_args: dict) -> dict:
    """Each hand-tuned baseline's level over the same kind of episodes."""
    levels = {}
    for name in [n.strip() for n in names.split(",") if n.strip()]:
        row = evaluate(task, name, resolve_policy(task, name), episodes, seed, task_args)
        levels[policy_label(name)] = {
            "average_reward": row.mean_return,
            "success_ratio": row.success_rate,
            "outcomes": row.outcomes,
        }
    return levels


def _save_policy(
    learner: Any,
    experiment: Any,
    seed: int,
    args: argparse.Namespace,
    tag: str,
    task_args: dict[str, Any],
) -> dict:
    """The learned policy's file, ``<tag>_policy.msgpack``, recording the task arguments it
    learned on (so that `zenrl eval` and `zenrl report` play it there); its meta."""
    params, meta = learner.variables()
    meta = dict(
        meta,
        **learner.spec.pacing_meta(),  # as the learner service publishes it
        experiment=experiment.name,
        seed=seed,
        episodes=args.episodes,
        **{TASK_ARGS_META: dict(task_args)},
    )
    policy = Weights(
        job_id=f"figures-{experiment.name}",
        learner_id="figures",
        seq=0,
        version=max(1, int(meta.get("updates", 1))),
        params=params,
        meta=meta,
    )
    (Path(args.out) / f"{tag}_policy.msgpack").write_bytes(encode_message(policy))
    return meta


def _report(summary: dict[str, Any]) -> None:
    learned = summary["learned_greedy"]
    print(
        f"LSPI: {summary['updates']} updates in {summary['learn_seconds']} s; learned greedy "
        f"policy {learned['success_ratio']:.0%} goals, reward {learned['average_reward']:+.2f} "
        f"over {learned['episodes']} episodes",
        file=sys.stderr,
    )
    for name, level in summary["baselines"].items():
        print(
            f"  {name}: {level['success_ratio']:.0%} goals, reward {level['average_reward']:+.2f}",
            file=sys.stderr,
        )


def fig3(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    experiment = load_experiment(args.experiment)
    if experiment.task != TASK or experiment.algorithm.name != "lspi":
        raise SystemExit(f"{args.experiment}: needs task {TASK!r} and algorithm 'lspi'")
    config = dict(experiment.algorithm.config)
    batch = int(config.get("batch_episodes", 50))
    seed = experiment.seed if args.seed is None else args.seed
    started = time.monotonic()
    trials, learner = learning_trials(
        task, "lspi", config, seed, args.episodes, experiment.task_args
    )
    learn_s = time.monotonic() - started
    rows = per_batch(trials, batch)
    baselines = _baselines(
        task, args.baselines, args.baseline_episodes, 10_000 + seed, experiment.task_args
    )
    learned = evaluate(
        task,
        "learned",
        lambda env: greedy_controller(learner),
        args.eval_episodes,
        10_000 + seed,
        experiment.task_args,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_fig3.csv")
    meta = _save_policy(learner, experiment, seed, args, args.tag, dict(experiment.task_args))
    _plot(rows, baselines, out / f"{args.tag}_fig3.png")
    summary = {
        "experiment": args.experiment,
        "seed": seed,
        "episodes": args.episodes,
        "batch_episodes": batch,
        "learn_seconds": round(learn_s, 1),
        "batches": rows,
        "updates": int(meta.get("updates", 0)),
        "converged": bool(meta.get("converged", False)),
        "baselines": baselines,
        "learned_greedy": {
            "episodes": args.eval_episodes,
            "average_reward": learned.mean_return,
            "ci95_reward": learned.ci95_return,
            "success_ratio": learned.success_rate,
            "outcomes": learned.outcomes,
        },
        "eval_seed": 10_000 + seed,
    }
    (out / f"{args.tag}_fig3.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    _report(summary)
    return summary


def _plot_opponent(xs: list[float], curves: dict, level_lost: float, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    ax.plot(xs, curves["warm start"], "k-", lw=2.0, label="LSPI, warm start (A, b)")
    ax.plot(xs, curves["from scratch"], "-", lw=1.0, label="LSPI, from scratch")
    ax.axhline(level_lost, ls="--", lw=1.0, label="no-opponent policy")
    ax.set_xlabel("episodes")
    ax.set_ylabel("fraction of episodes with the ball lost")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def opponent(args: argparse.Namespace) -> dict[str, Any]:
    task = get_task(TASK)
    experiment = load_experiment(args.experiment)
    config = dict(experiment.algorithm.config, features="eq6_opponent")
    batch = int(config.get("batch_episodes", 50))
    task_args = dict(experiment.task_args, opponent=True)
    path = args.policy.removeprefix("checkpoint:")
    level = evaluate(
        task,
        "no-opponent policy",
        resolve_policy(task, f"checkpoint:{path}"),
        args.level_episodes,
        10_000 + args.seed,
        task_args,
    )
    level_lost = level.outcomes.get("lost", 0) / max(1, level.episodes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    curves: dict[str, list[float]] = {}
    for label, extra in (("warm start", {"warm_start": path}), ("from scratch", {})):
        trials, learner = learning_trials(
            task, "lspi", dict(config, **extra), args.seed, args.episodes, task_args
        )
        # Each run's final policy, so that a report can replay it on episodes of its own
        # (docs/results/report.toml's secondary rows), beside the learning curve's trials.
        tag = f"{args.tag}_{label.replace(' ', '_')}"
        _save_policy(learner, experiment, args.seed, args, tag, task_args)
        curves[label] = [
            float(np.mean([t.outcome == "lost" for t in trials[i : i + batch]]))
            for i in range(0, len(trials), batch)
        ]
    pairs = zip(curves["warm start"], curves["from scratch"], strict=True)
    rows = [
        {
            "episodes": float((i + 1) * batch),
            "lost_warm_start": w,
            "lost_from_scratch": f,
            "lost_no_opponent_policy": level_lost,
        }
        for i, (w, f) in enumerate(pairs)
    ]
    write_csv(rows, out / f"{args.tag}_opponent.csv")
    _plot_opponent(
        [r["episodes"] for r in rows], curves, level_lost, out / f"{args.tag}_opponent.png"
    )
    summary = {
        "policy": path,
        "episodes": args.episodes,
        "seed": args.seed,
        "batch": batch,
        "no_opponent_policy": {
            "episodes": level.episodes,
            "lost": level_lost,
            "outcomes": level.outcomes,
        },
        "curves": curves,
    }
    (out / f"{args.tag}_opponent.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    print(
        f"no-opponent policy loses the ball in {level_lost:.0%}; last 5 batches: warm start "
        f"{np.mean(curves['warm start'][-5:]):.0%}, from scratch "
        f"{np.mean(curves['from scratch'][-5:]):.0%}",
        file=sys.stderr,
    )
    return summary


def _plot(rows: list[dict[str, float]], baselines: dict[str, dict], path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    xs = [r["episodes"] for r in rows]
    panels = (
        (axes[0], "average_reward", "average reward per episode"),
        (axes[1], "success_ratio", "fraction of goals"),
    )
    for ax, key, label in panels:
        ax.plot(xs, [r[key] for r in rows], "k-", lw=2.0, label="LSPI (learning)")
        styles = iter(("--", "-", ":", "-."))
        for name, level in baselines.items():
            ax.axhline(level[key], lw=1.0, ls=next(styles, "-"), label=name)
        ax.set_xlabel("episodes")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
