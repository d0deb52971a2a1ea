"""``zenrl export --tensorboard JOB DIR``: a job's curve and learner metrics as TensorBoard event
files, for users who open TensorBoard by habit.

The files are written by tensorboardX (the ``tensorboard`` extra), not by hand. Each job is a
run of its own, ``DIR/<job id>/``, so several jobs exported into one DIR overlay in TensorBoard.
Every scalar's step is the env steps at which it was taken (the dashboard's x axis), and its
wall time is the job's creation plus the API's ``wall_time_s``:

- ``episode/return``, ``episode/length``, ``episode/success``: every training episode;
- ``evaluation/<policy>/mean_return`` and ``.../success_rate``: each periodic evaluation;
- ``final/<policy>/mean_return`` and ``.../success_rate``: the final match;
- ``learner/<metric>``: the learner's metrics after each update (``losses/value`` becomes
  ``learner/losses/value``); a NaN the learner reported (null in the API) is left out;
- the experiment, as text.
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import Any


def _writer(directory: Path) -> Any:
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise SystemExit(
            "zenrl: export --tensorboard needs tensorboardX: pip install 'zenrl[tensorboard]'"
        ) from None
    return SummaryWriter(logdir=str(directory), flush_secs=3600)


def write_job(
    job: dict[str, Any],
    curve: dict[str, Any],
    learner_metrics: list[dict[str, Any]],
    directory: Path,
) -> dict[str, int]:
    """Write one job's run under ``directory/<job id>``; how many scalars of each group."""
    created = datetime.fromisoformat(job["created_at"]).timestamp()
    written = {"episode": 0, "evaluation": 0, "final": 0, "learner": 0}
    writer = _writer(directory / job["id"])
    try:
        for episode in curve["episodes"]:
            step, wall = episode["env_steps"], created + episode["wall_time_s"]
            writer.add_scalar("episode/return", episode["episode_return"], step, wall)
            writer.add_scalar("episode/length", episode["length"], step, wall)
            writer.add_scalar("episode/success", float(episode["success"]), step, wall)
            written["episode"] += 3
        for point in curve["evaluations"]:
            group = "final" if point["phase"] == "final" else "evaluation"
            step, wall = point["env_steps"], created + point["wall_time_s"]
            for field in ("mean_return", "success_rate"):
                writer.add_scalar(f"{group}/{point['policy']}/{field}", point[field], step, wall)
                written[group] += 1
        for update in learner_metrics:
            step, wall = update["env_steps"], created + update["wall_time_s"]
            for name, value in sorted(update["metrics"].items()):
                if value is not None:
                    writer.add_scalar(f"learner/{name}", value, step, wall)
                    written["learner"] += 1
        experiment = json.dumps(job["experiment"], indent=2, sort_keys=True)
        writer.add_text("experiment", f"```\n{experiment}\n```", 0, created)
    finally:
        writer.close()
    return written
