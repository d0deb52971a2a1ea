"""Emitter figures: the steering-limit mismatch study (the paper's Fig. 10) and trajectory plots.

``zenrl figures emitter mismatch --out DIR [--limits 5,10,...]
[--episodes 1000] [--seed 0]`` runs the myopic planner believing the steering limit is U while
the platform turns +-20 deg (see :mod:`shared.tasks.emitter.planners`), and writes
``steering_mismatch.csv`` and ``steering_mismatch.png`` (mean steps to localization with 95%
intervals against U). Every U plays the same seeded episodes.

``zenrl figures emitter trajectories --out DIR [--policies myopic,rollout]``
plots each policy's platform path for two fixed emitter positions, as the paper's Figs. 8-9
(a policy is a controller name or ``checkpoint:PATH``), into ``trajectories.png``.

Plots need matplotlib (imported only when plotting).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluator.contenders import PolicyNotFound, resolve_policy
from shared.evaluation import ci95_half_width, run_episode
from shared.tasks.base import Controller, ControllerFactory
from shared.tasks.emitter import EMITTER
from shared.tasks.emitter.planners import MyopicController, emitter_env
from studies.common.figure_files import pyplot, write_csv

PAPER_LIMITS_DEG = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0)
# Two exemplary emitters inside the prior (the paper does not give Figs. 8-9's positions).
DEFAULT_TARGETS = ((-150.0, 1700.0), (120.0, 2350.0))


def steering_mismatch_study(
    limits_deg: Sequence[float] = PAPER_LIMITS_DEG,
    episodes: int = 1000,
    seed: int = 0,
    task_args: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """One row per believed limit U: mean steps to localization, its 95% CI, success rate.

    Every U plays the same episodes, so each row also gives the paired difference of its steps
    from those of the platform's true limit (``steering_upper_deg`` of ``task_args``, 20 deg
    by default) when that limit is among ``limits_deg``: a far tighter test of which U is best
    than the overlap of the rows' own intervals.
    """
    args = dict(task_args or {})
    true_limit_deg = float(args.get("steering_upper_deg", 20.0))
    env = EMITTER.make_env(**args)
    rows = []
    lengths_by_limit: list[np.ndarray] = []
    try:
        for limit in limits_deg:
            controller = MyopicController(env, steering_limit_deg=float(limit))
            results = [run_episode(EMITTER, env, controller, seed + i) for i in range(episodes)]
            lengths = [float(r.length) for r in results]
            lengths_by_limit.append(np.array(lengths))
            rows.append(
                {
                    "believed_limit_deg": float(limit),
                    "episodes": episodes,
                    "mean_steps": float(np.mean(lengths)),
                    "ci95_steps": ci95_half_width(lengths),
                    "std_steps": float(np.std(lengths, ddof=1)) if episodes > 1 else 0.0,
                    "success_rate": float(np.mean([r.success for r in results])),
                    "seed": seed,
                }
            )
    finally:
        env.close()
    true_index = next(
        (i for i, limit in enumerate(limits_deg) if float(limit) == true_limit_deg), None
    )
    if true_index is None:
        return rows
    for row, steps in zip(rows, lengths_by_limit, strict=True):
        difference = steps - lengths_by_limit[true_index]
        row["paired_diff_steps"] = float(np.mean(difference))
        row["paired_diff_ci95"] = ci95_half_width(difference.tolist())
    return rows


def plot_mismatch(
    rows: Sequence[Mapping[str, Any]], path: Path, true_limit_deg: float = 20.0
) -> None:
    plt = pyplot()
    limits = [row["believed_limit_deg"] for row in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.errorbar(
        limits,
        [row["mean_steps"] for row in rows],
        yerr=[row["ci95_steps"] for row in rows],
        fmt="o-",
        capsize=4,
    )
    ax.axvline(true_limit_deg, color="grey", linestyle=":", label="true limit")
    ax.set_xlabel("believed maximal steering U = -L (deg)")
    ax.set_ylabel("mean steps to localization")
    ax.set_title(
        f"myopic planner, platform limit {true_limit_deg:g} deg ({rows[0]['episodes']} runs)"
    )
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def trajectory(
    factory: ControllerFactory,
    target: Sequence[float],
    seed: int = 0,
    task_args: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One episode with the emitter at ``target``: platform path, final estimate, steps."""
    env = EMITTER.make_env(**dict(task_args or {}))
    try:
        controller: Controller = factory(env)
        view_of = emitter_env(env).planner_view
        obs, _ = env.reset(seed=seed, options={"target": (float(target[0]), float(target[1]))})
        controller.reset()
        rng = np.random.default_rng(seed)
        path = [view_of().platform[:2]]
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, _ = env.step(controller.act(obs, rng))
            path.append(view_of().platform[:2])
        final = view_of().localizer
    finally:
        env.close()
    return {
        "path": np.array(path),
        "estimate": (final.x, final.y),
        "steps": len(path) - 1,
        "localized": bool(terminated),
    }


def plot_trajectories(
    policies: Mapping[str, ControllerFactory],
    path: Path,
    targets: Sequence[Sequence[float]] = DEFAULT_TARGETS,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Figs. 8-9: every policy's platform path for each target, one panel per target."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(targets), figsize=(4.2 * len(targets), 6.0), squeeze=False)
    summary = []
    angle = np.linspace(0.0, 2.0 * math.pi, 100)
    for ax, target in zip(axes[0], targets, strict=True):
        # The prior's 2-sigma ellipse, diag(100^2, 300^2) about (0, 2000) (Fig. 2).
        ax.plot(200.0 * np.cos(angle), 2000.0 + 600.0 * np.sin(angle), color="grey", lw=0.8)
        for name, factory in policies.items():
            run = trajectory(factory, target, seed)
            ax.plot(run["path"][:, 0], run["path"][:, 1], lw=1.4, label=f"{name} ({run['steps']})")
            summary.append(
                {
                    "policy": name,
                    "target": list(target),
                    "steps": run["steps"],
                    "localized": run["localized"],
                }
            )
        ax.plot(*target, marker="*", color="red", markersize=12, linestyle="none", label="emitter")
        ax.plot(0.0, 0.0, marker="^", color="black", linestyle="none", label="start")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"emitter at ({target[0]:g}, {target[1]:g}) m")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return summary


def _floats(text: str) -> list[float]:
    return [float(part) for part in text.split(",") if part.strip()]


def mismatch(args: argparse.Namespace) -> int:
    rows = steering_mismatch_study(args.limits, args.episodes, args.seed)
    write_csv(rows, args.out / "steering_mismatch.csv")
    plot_mismatch(rows, args.out / "steering_mismatch.png")
    print(json.dumps({"figure": "steering_mismatch", "out": str(args.out), "rows": rows}))
    return 0


def trajectories(args: argparse.Namespace) -> int:
    try:
        policies = {
            name: resolve_policy(EMITTER, name)
            for name in (n.strip() for n in args.policies.split(","))
            if name
        }
    except PolicyNotFound as exc:
        print(f"zenrl figures emitter: {exc}", file=sys.stderr)
        return 2
    summary = plot_trajectories(policies, args.out / "trajectories.png", seed=args.seed)
    print(json.dumps({"figure": "trajectories", "out": str(args.out), "runs": summary}))
    return 0


FIGURES: dict[str, Callable[[argparse.Namespace], int]] = {
    "mismatch": mismatch,
    "trajectories": trajectories,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="zenrl figures emitter",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="figure", required=True)
    p = sub.add_parser("mismatch", help="Fig. 10: myopic planner with a wrong steering limit")
    p.add_argument("--limits", type=_floats, default=list(PAPER_LIMITS_DEG), help="U list, deg")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("var/figures"))
    p = sub.add_parser("trajectories", help="Figs. 8-9: platform paths for two fixed emitters")
    p.add_argument("--policies", default="myopic,rollout")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("var/figures"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    return FIGURES[args.figure](args)


if __name__ == "__main__":
    raise SystemExit(main())
