"""Active-sensing reproductions on ``zenrl/ActiveSensing-v0`` (Kwok and Fox, IROS 2004).

``zenrl figures active_sensing fig3 [--experiment experiments/active_sensing_lspi.toml]
[--episodes 1500] [--baselines POLICY,...] [--baseline-episodes 300] [--eval-episodes 300]``
    Fig. 3(a)(b): LSPI learning online, one policy evaluation per batch of episodes (the
    experiment's ``batch_episodes``), epsilon-greedy as the actors explore; average reward and
    success ratio per batch, with the hand-tuned baselines' levels over the same kind of
    episodes drawn as lines. Then the learned policy, frozen and greedy, on ``--eval-episodes``
    episodes, and its policy file. Writes ``<tag>_fig3.csv``, ``.png``, ``.json`` and
    ``<tag>_policy.msgpack`` under ``--out`` (default ``docs/results/active_sensing``).

The learner is the one the learner service hosts, fed the same transition batches an actor
sends (:mod:`services.evaluator.trials`); the bus is left out so the run is one process.
"""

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
from services.evaluator.figure_files import pyplot, write_csv
from services.evaluator.trials import greedy_controller, learning_trials
from shared.bus.messages import Weights, encode_message
from shared.evaluation import evaluate
from shared.experiment import load_experiment
from shared.tasks import get_task

TASK = "active_sensing"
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
    params, meta = learner.get_variables()
    meta = dict(meta, experiment=Path(args.experiment).name, seed=seed, episodes=args.episodes)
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
    p.add_argument("--tag", default="fig3")
    p.add_argument("--out", default="docs/results/active_sensing")
    args = parser.parse_args(argv)
    summary = fig3(args)
    learned = summary["learned_greedy"]
    print(f"LSPI: {summary['updates']} updates in {summary['learn_seconds']} s; learned greedy "
          f"policy {learned['success_ratio']:.0%} goals, reward {learned['average_reward']:+.2f} "
          f"over {learned['episodes']} episodes", file=sys.stderr)  # fmt: skip
    for name, level in summary["baselines"].items():
        print(f"  {name}: {level['success_ratio']:.0%} goals, reward "
              f"{level['average_reward']:+.2f}", file=sys.stderr)  # fmt: skip
    return 0
