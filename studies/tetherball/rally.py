"""A rally's frames: side and top views of the first turns of one match, learned (player 0)
against analytical."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluator.contenders import resolve_policy
from shared.experiment import load_experiment
from shared.tasks import get_task
from studies.common.figure_files import pyplot
from studies.tetherball.defaults import TASK


def _play(args: argparse.Namespace) -> tuple[list[dict[str, Any]], Any, Any]:
    """The frames recorded at ``--fps`` over one match, the match's result and the world."""
    from shared.tasks.tetherball import match_side
    from shared.tasks.tetherball.env import TetherballEnv
    from shared.tasks.tetherball.match import play_match
    from shared.tasks.tetherball.rope import pivot_point
    from shared.tasks.tetherball.world import arm_points

    task = get_task(TASK)
    experiment = load_experiment(args.experiment)
    env = TetherballEnv(**dict(experiment.task_args))
    world, court = env.world, env.court
    frames: list[dict[str, Any]] = []
    every = int(round(1.0 / (args.fps * world.time_step)))

    def record(c: Any) -> None:
        if c.tick % every == 0 and len(frames) < args.frames * args.stride:
            ball, _ = c.sim.ball_state()
            arms = [arm_points(world, p, c.sim.joint_state(p)[0]) for p in (0, 1)]
            frames.append(
                {
                    "t": c.tick * world.time_step,
                    "ball": ball,
                    "pivot": pivot_point(world, c.sim.rope),
                    "arms": arms,
                }
            )

    try:
        rng = np.random.default_rng(args.seed)
        learned = resolve_policy(task, f"checkpoint:{args.policy.removeprefix('checkpoint:')}")
        analytical = resolve_policy(task, "analytical")
        sides = (
            match_side("learned", learned, env, rng),
            match_side("analytical", analytical, env, rng),
        )
        court.on_step = record
        result = play_match(court, sides, np.random.default_rng(args.seed))
    finally:
        env.close()
    return frames, result, world


def _draw(ax: Any, plt: Any, frame: dict[str, Any], world: Any, view: int) -> None:
    """One view of one frame: 0 the side (x-z), 1 the top (x-y)."""
    a, b = (0, 2) if view == 0 else (0, 1)
    if view == 0:
        ax.plot([0, 0], [0, world.pole_height], "k-", lw=3)
    else:
        ax.plot([0], [0], "ko", lw=3)
    pivot, ball = frame["pivot"], frame["ball"]
    ax.plot([pivot[a], ball[a]], [pivot[b], ball[b]], "-", color="0.5", lw=1)
    ax.add_patch(plt.Circle((ball[a], ball[b]), world.ball_radius, color="tab:orange"))
    for player, color in ((0, "tab:blue"), (1, "tab:red")):
        arm = frame["arms"][player]
        ax.plot(arm[:, a], arm[:, b], "-o", color=color, ms=2, lw=2)
    ax.set_xlim(-1.7, 1.7)
    ax.set_ylim((0.0, 1.9) if view == 0 else (-1.2, 1.2))
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"t = {frame['t']:.2f} s, {'side' if view == 0 else 'top'}", fontsize=7)


def rally(args: argparse.Namespace) -> dict[str, Any]:
    """Frames of the first turns of one match, learned (player 0) against analytical: a side
    view (x-z) and a top view (x-y) per frame."""
    frames, result, world = _play(args)
    shown = frames[:: args.stride][: args.frames]
    plt = pyplot()
    cols = 4
    rows_n = (len(shown) + cols - 1) // cols
    fig, axes = plt.subplots(rows_n * 2, cols, figsize=(3.0 * cols, 2.6 * rows_n * 2))
    for i, frame in enumerate(shown):
        for view in (0, 1):
            _draw(axes[2 * (i // cols) + view][i % cols], plt, frame, world, view)
    for j in range(len(shown), rows_n * cols):
        axes[2 * (j // cols)][j % cols].axis("off")
        axes[2 * (j // cols) + 1][j % cols].axis("off")
    fig.suptitle("learned (blue, x < 0) against analytical (red)", fontsize=9)
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"{args.tag}_rally.png", dpi=100)
    plt.close(fig)
    match = {
        "hits": result.hits,
        "turns": result.turns,
        "score": result.score,
        "winner": result.winner,
        "ended_by": result.ended_by,
    }
    summary = {"frames": len(shown), "fps": args.fps / args.stride, "match": match}
    (out / f"{args.tag}_rally.json").write_text(json.dumps(summary, indent=2))
    return summary
