"""``python -m bench.q_table_deltas [--episodes N]``: bytes the replay-Q learner puts on the bus.

Trains the sonar navigation replay-Q learner (``experiments/sonar_nav/q_teacher.toml``'s
algorithm section) on exploring episodes in this process (the thesis protocol's training
episodes, through :class:`shared.algorithms.loop.TrainingLoop`) and, after every update, encodes
what the learner service would send: the pushed :class:`WeightsDelta` (rows changed since the
last version) and the :class:`Weights` snapshot the queryable serves (every written row). Both
are the exact wire bytes (msgpack, with checksum); the dense float32 table is what a naive
learner would publish instead.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
EXPERIMENT = EXPERIMENTS / "sonar_nav" / "q_teacher.toml"


def run(episodes: int = 300, seed: int = 0) -> dict[str, Any]:
    from shared.algorithms.loop import TrainingLoop
    from shared.bus.messages import Weights, WeightsDelta, encode_message
    from shared.tasks import get_task
    from studies.common.learners import build_learner
    from studies.common.phases import train_episode

    with EXPERIMENT.open("rb") as handle:
        experiment = tomllib.load(handle)
    task = get_task("sonar_nav")
    env = task.make_env()
    learner = build_learner(
        task,
        {},
        "replay_q",
        experiment["algorithm"]["config"],
        seed,
        env.observation_space,
        env.action_space,
    )
    learner.delta()  # version 0 is pushed whole
    delta_bytes, snapshot_bytes, delta_rows = [], [], []
    seeds = np.random.SeedSequence(seed).generate_state(episodes)
    loop = TrainingLoop(env, learner, np.random.default_rng(seed), None, run_id="protocol")
    try:
        for i in range(episodes):
            train_episode(task, loop, int(seeds[i]))
            params, meta = learner.variables()
            delta = learner.delta()
            delta_rows.append(len(delta["rows"]))
            delta_bytes.append(
                len(
                    encode_message(
                        WeightsDelta(
                            job_id="bench",
                            learner_id="bench",
                            seq=i + 1,
                            version=i + 1,
                            base_version=i,
                            params=delta,
                            meta=meta,
                        )
                    )
                )
            )
            snapshot_bytes.append(
                len(
                    encode_message(
                        Weights(
                            job_id="bench",
                            learner_id="bench",
                            seq=i + 1,
                            version=i + 1,
                            params=params,
                            meta=meta,
                        )
                    )
                )
            )
    finally:
        env.close()
    dense = learner.table.dense_nbytes()
    return {
        "experiment": EXPERIMENT.relative_to(EXPERIMENTS).as_posix(),
        "episodes": episodes,
        "updates": learner.updates,
        "delta_rows": {"mean": float(np.mean(delta_rows)), "max": int(np.max(delta_rows))},
        "delta_bytes": {
            "mean": float(np.mean(delta_bytes)),
            "p95": float(np.percentile(delta_bytes, 95)),
            "max": int(np.max(delta_bytes)),
        },
        "final_snapshot_bytes": snapshot_bytes[-1],
        "final_rows_written": len(learner.table.written),
        "dense_table_bytes": dense,
        "delta_over_dense": float(np.mean(delta_bytes)) / dense,
        "delta_over_snapshot": float(np.mean(delta_bytes)) / float(np.mean(snapshot_bytes)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(json.dumps(run(args.episodes, args.seed), indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
