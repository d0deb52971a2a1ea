"""What an open-loop stroke can know when a tetherball turn starts: why the learned player plateaus.

``zenrl figures tetherball openloop [--turns 60] [--demos 20] [--commit-s 0.5,0.75] [--seed 0]``

The learned player (Section IV) chooses its whole stroke, theta ~ N(a + A s, Sigma), from the
context s read when its turn starts; the analytical player replans from fresh estimates until
just before the hit. This command plays the same held-out turns (seeds from ``EVAL_SEEDS``),
once as in a match (``opening="opponent"``: the turn starts when the other player's hit leaves
its paddle) and once after a referee's throw (``opening="throw"``), with:

- ``analytical``: the analytical player as it plays;
- ``analytical, first plan``: the same player committed to its first plan, made from the
  turn's first estimate (``commit_s`` longer than any turn): an open-loop stroke chosen by the
  mechanical model;
- ``analytical, committed C s before the hit``, for each C of ``--commit-s``: the player
  replans until the interception is C s away and then strokes open-loop. How far ahead a stroke
  is committed, from its 0.25 s to the whole turn, is what separates it from the learned
  player;
- ``eq. 9 fit, UKF context``: the mean a + A s of the policy that eq. 9 fits to ``--demos``
  demonstrations of the analytical player (the learned player before REPS), from the context
  the env gives;
- ``eq. 9 fit, true ball state``: the same fit and play with the ball's true position and
  velocity in place of the filter's, in the demonstrations and in the turns: what the policy
  class could do with a perfect camera.

It also reports the filter's velocity error when the turn starts. ``<tag>_openloop.json`` and
``.md``; the ridge of the fit is the experiment's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from shared.algorithms.reps_math import from_demonstrations
from shared.experiment import load_experiment
from shared.tasks.tetherball.demonstrations import DEMONSTRATION_SEEDS, demonstrate_turn
from shared.tasks.tetherball.env import CONTEXT_HIGH, CONTEXT_LOW, TetherballEnv
from shared.tasks.tetherball.players import AnalyticalSettings
from studies.tetherball.defaults import EVAL_SEEDS

OPENINGS = ("opponent", "throw")
NEVER_COMMIT_S = 60.0  # longer than any turn: the first plan is the only one


def true_context(env: TetherballEnv, context: np.ndarray) -> np.ndarray:
    """``context`` with the ball's true position and velocity (the first six entries)."""
    position, velocity = env.court.sim.ball_state()
    out = np.asarray(context, np.float64).copy()
    out[:3], out[3:6] = position, velocity
    return np.clip(out, CONTEXT_LOW, CONTEXT_HIGH)


def _fit(contexts: np.ndarray, thetas: np.ndarray, ridge: float) -> Any:
    return from_demonstrations(contexts, thetas, init_sd=1.0, ridge=ridge, min_variance=1e-6)


def _play_mean(env: TetherballEnv, fit: Any, context: np.ndarray) -> bool:
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    low, high = space.low, space.high
    theta = np.clip(fit.a + fit.A @ context, low, high).astype(np.float32)
    return bool(env.step(theta)[4]["outcome"] == "hit")


def _analytical_hits(task_args: dict[str, Any], seeds: list[int], commit_s: float | None) -> int:
    env = TetherballEnv(**task_args)
    try:
        env.use_analytical_player(
            None if commit_s is None else AnalyticalSettings(commit_s=commit_s)
        )
        rest = np.zeros(env.action_space.shape or (), np.float32)
        hits = 0
        for seed in seeds:
            env.reset(seed=seed)
            hits += env.step(rest)[4]["outcome"] == "hit"
        return hits
    finally:
        env.close()


def opening_row(
    task_args: dict[str, Any],
    turns: int,
    demos: int,
    seed: int,
    ridge: float,
    commits: tuple[float, ...] = (),
) -> dict[str, Any]:
    """One opening's row: hit rates of the strokes on ``turns`` turns, velocity errors."""
    seeds = [EVAL_SEEDS + i for i in range(turns)]
    if (
        task_args.get("context_frame", "cartesian") != "cartesian"
        or task_args.get("context_features", "plain") != "plain"
    ):
        # true_context and the velocity error read x, y, z and their rates from the context.
        raise ValueError(
            "the open-loop diagnostic needs context_frame = 'cartesian' and "
            "context_features = 'plain'"
        )
    env = TetherballEnv(**task_args)
    try:
        shown, truths = [], []
        for i in range(demos):
            demo_seed = DEMONSTRATION_SEEDS + 1000 * seed + i  # the learner's demonstrations
            context, _ = env.reset(seed=demo_seed)
            truths.append(true_context(env, context))
            shown.append(demonstrate_turn(env, context))
        thetas = np.stack([d.theta for d in shown])
        fit_ukf = _fit(np.stack([d.context for d in shown]), thetas, ridge)
        fit_true = _fit(np.stack(truths), thetas, ridge)
        ukf_hits = true_hits = 0
        velocity_errors = []
        for turn_seed in seeds:
            context, _ = env.reset(seed=turn_seed)
            _, velocity = env.court.sim.ball_state()
            velocity_errors.append(float(np.linalg.norm(context[3:6] - velocity)))
            ukf_hits += _play_mean(env, fit_ukf, np.asarray(context, np.float64))
            context, _ = env.reset(seed=turn_seed)
            true_hits += _play_mean(env, fit_true, true_context(env, context))
    finally:
        env.close()
    return {
        "opening": task_args["opening"],
        "turns": turns,
        "demonstrations": demos,
        "demonstration_hit_rate": float(np.mean([d.outcome == "hit" for d in shown])),
        "analytical": _analytical_hits(task_args, seeds, None) / turns,
        "analytical_first_plan": _analytical_hits(task_args, seeds, NEVER_COMMIT_S) / turns,
        "analytical_committed": {
            f"{c:g}": _analytical_hits(task_args, seeds, c) / turns for c in commits
        },
        "eq9_ukf_context": ukf_hits / turns,
        "eq9_true_state": true_hits / turns,
        "velocity_error_median": float(np.median(velocity_errors)),
        "velocity_error_p90": float(np.percentile(velocity_errors, 90)),
    }


def _markdown(rows: list[dict[str, Any]]) -> str:
    commits = list(rows[0]["analytical_committed"]) if rows else []
    lines = [
        "| turn starts after | analytical | "
        + "".join(f"analytical, committed {c} s before the hit | " for c in commits)
        + "analytical, first plan | eq. 9 fit, UKF context | eq. 9 fit, true ball state "
        "| UKF velocity error at the start (median / p90) |",
        "|---|---:|" + "---:|" * len(commits) + "---:|---:|---:|---:|",
    ]
    for r in rows:
        after = "the opponent's hit" if r["opening"] == "opponent" else "a referee's throw"
        committed = "".join(f" {r['analytical_committed'][c]:.0%} |" for c in commits)
        lines.append(
            f"| {after} | {r['analytical']:.0%} |{committed} {r['analytical_first_plan']:.0%} "
            f"| {r['eq9_ukf_context']:.0%} | {r['eq9_true_state']:.0%} "
            f"| {r['velocity_error_median']:.2f} / {r['velocity_error_p90']:.2f} m/s |"
        )
    return "\n".join(lines) + "\n"


def openloop(args: argparse.Namespace) -> dict[str, Any]:
    experiment = load_experiment(args.experiment)
    ridge = float(dict(experiment.algorithm.config).get("ridge", 1e-6))
    base = dict(experiment.task_args)
    commits = tuple(float(c) for c in str(args.commit_s).split(",") if c.strip())
    rows = [
        opening_row(dict(base, opening=opening), args.turns, args.demos, args.seed, ridge, commits)
        for opening in OPENINGS
    ]
    summary = {"experiment": experiment.name, "seed": args.seed, "rows": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}_openloop.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    table = _markdown(rows)
    (out / f"{args.tag}_openloop.md").write_text(table)
    print(table, end="")
    return summary
