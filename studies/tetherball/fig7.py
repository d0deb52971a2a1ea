"""Fig. 7: the learned player's single-player hit rate against the analytical player's, on the
same fixed throws (and, optionally, in turns of their own matches), while REPS learns."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from shared.bus.messages import Weights, encode_message
from shared.experiment import load_experiment
from shared.policies.loading import TASK_ARGS_META
from studies.common.figure_files import pyplot, write_csv
from studies.tetherball.defaults import EVAL_SEEDS
from studies.tetherball.learning import greedy_hit_rate, own_match_hit_rate, reps_run


def _analytical_levels(eval_args: dict[str, Any], args: argparse.Namespace) -> tuple[float, float]:
    """The analytical player's hit rate on the fixed throws and in its own matches (NaN
    unless ``--own-match-turns``)."""
    from shared.tasks.tetherball.env import TetherballEnv

    env = TetherballEnv(**eval_args)
    try:
        env.use_analytical_player()
        fixed = greedy_hit_rate(env, None, [EVAL_SEEDS + i for i in range(args.eval_episodes)])
    finally:
        env.close()
    own = float("nan")
    if args.own_match_turns:
        own_env = TetherballEnv(**{**eval_args, "opening": "rally"})
        try:
            own_env.use_analytical_player()
            own = own_match_hit_rate(own_env, None, args.own_match_turns)[0]
        finally:
            own_env.close()
    return fixed, own


def _rows(run: dict[str, Any], levels: tuple[float, float], args: argparse.Namespace) -> list:
    """One row per evaluated iteration."""
    rows = []
    for k, r in enumerate(run["rows"]):
        if r["greedy_hit_rate"] != r["greedy_hit_rate"]:
            continue  # not an evaluation: reps_run evaluates every eval_every iterations
        row = {
            "iteration": r["iteration"],
            "episodes": r["episodes"],
            "learned_hit_rate": r["greedy_hit_rate"],
            "analytical_hit_rate": levels[0],
            # the exploring strokes' hit rate from this evaluation to the next
            "exploring_hit_rate": float(
                np.mean([q["hit_rate"] for q in run["rows"][k : k + args.eval_every]])
            ),
        }
        if args.own_match_turns:
            row.update(
                learned_own_match_hit_rate=r["own_match_hit_rate"],
                analytical_own_match_hit_rate=levels[1],
                analytical_returns_hit_rate=r["opponent_own_match_hit_rate"],
            )
        rows.append(row)
    return rows


def _save_policies(
    run: dict[str, Any], experiment: Any, eval_args: dict, args: argparse.Namespace
) -> None:
    """The final policy, the start (eq. 9's fit, before any update) and, with
    ``--keep-evaluated``, every evaluated one, each recording what it plays on."""
    meta = dict(
        run["meta"],
        experiment=experiment.name,
        seed=args.seed,
        episodes=args.episodes,
        **{TASK_ARGS_META: eval_args},
    )
    start = dict(meta, updates=0, episodes=0)
    saved = [("policy", run["params"], meta), ("start_policy", run["start_params"], start)]
    if args.keep_evaluated:  # the start is iteration 0's, already saved as start_policy
        saved += [
            (f"policy_iter{i:03d}", params, dict(meta, **its_meta))
            for i, params, its_meta in run["evaluated"]
            if i > 0
        ]
    for name, params, its_meta in saved:
        updates = its_meta.get("updates", 0)
        assert isinstance(updates, int)  # the learner's update count
        weights = Weights(
            job_id=f"figures-{args.tag}",
            learner_id="figures",
            seq=0,
            version=updates,
            params=params,
            meta=its_meta,
        )
        (Path(args.out) / f"{args.tag}_{name}.msgpack").write_bytes(encode_message(weights))


def _plot(rows: list[dict], levels: tuple[float, float], args: argparse.Namespace) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    iterations = [r["iteration"] for r in rows]
    learned = [r["learned_hit_rate"] for r in rows]
    ax.plot(
        iterations,
        learned,
        "k-o",
        ms=3,
        label=f"learned (greedy), {args.eval_episodes} fixed turns",
    )
    ax.axhline(levels[0], ls="--", label="analytical, the same turns")
    if args.own_match_turns:
        own = [r["learned_own_match_hit_rate"] for r in rows]
        label = f"learned (greedy), {args.own_match_turns} own-match turns"
        ax.plot(iterations, own, "b-s", ms=3, label=label)
        ax.axhline(levels[1], ls=":", color="b", label="analytical, its own matches")
        returns = [r["analytical_returns_hit_rate"] for r in rows]
        ax.plot(
            iterations, returns, "r-^", ms=3, label="analytical, returning the learned player's"
        )
    ax.set_xlabel("iteration")
    ax.set_ylabel("hit rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(args.out) / f"{args.tag}_fig7.png", dpi=120)
    plt.close(fig)


def fig7(args: argparse.Namespace) -> dict[str, Any]:
    experiment = load_experiment(args.experiment)
    config, task_args = dict(experiment.algorithm.config), dict(experiment.task_args)
    if args.start_policy is not None:  # the experiment's REPS from a saved start instead
        config.update(init_policy=args.start_policy, demonstrations=0, demonstration_rounds=0)
    eval_args = dict(experiment.evaluation_task_args)
    run = reps_run(
        config,
        task_args,
        args.seed,
        args.episodes,
        args.eval_every,
        args.eval_episodes,
        eval_args,
        args.own_match_turns,
    )
    levels = _analytical_levels(eval_args, args)
    rows = _rows(run, levels, args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_fig7.csv")
    _save_policies(run, experiment, eval_args, args)
    _plot(rows, levels, args)
    summary = {
        "episodes": args.episodes,
        "seed": args.seed,
        "eval_episodes": args.eval_episodes,
        "analytical_hit_rate": levels[0],
        "learned_hit_rate": [r["learned_hit_rate"] for r in rows],
    }
    if args.own_match_turns:
        summary.update(
            own_match_turns=args.own_match_turns,
            analytical_own_match_hit_rate=levels[1],
            learned_own_match_hit_rate=[r["learned_own_match_hit_rate"] for r in rows],
            analytical_returns_hit_rate=[r["analytical_returns_hit_rate"] for r in rows],
        )
    (out / f"{args.tag}_fig7.json").write_text(json.dumps(summary, indent=2))
    print(
        f"fig7: analytical {levels[0]:.0%}; learned from {rows[0]['learned_hit_rate']:.0%} "
        f"to {rows[-1]['learned_hit_rate']:.0%}",
        file=sys.stderr,
    )
    return summary
