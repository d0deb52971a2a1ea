"""Golden training runs (issue 24): one seeded in-process run per algorithm, through
:class:`shared.algorithms.loop.TrainingLoop`, from the shipped experiment with a small budget.

``python -m tests.golden.training NAME`` prints the run as one JSON line: every episode's return
and length, every update's metrics and the final variables, summarised (shape, sum, sum of
squares, first values). ``tests/test_golden.py`` replays each one in a fresh process.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tests.golden.cases import ROOT


@dataclass(frozen=True)
class TrainingRun:
    experiment: str  # under experiments/
    episodes: int
    config: dict[str, Any] = field(default_factory=dict)  # overrides of algorithm.config
    algorithm: str | None = None  # another algorithm of the same family, same config


RUNS: dict[str, TrainingRun] = {
    "ppo": TrainingRun("cartpole/ppo.toml", 40, {"n_steps": 256, "batch_size": 64, "n_epochs": 2}),
    # The shipped file steps in numpy: "appo" keeps torch's run, "appo_numpy" is the file's.
    "appo": TrainingRun(
        "cartpole/appo.toml",
        40,
        {"n_steps": 256, "batch_size": 64, "n_epochs": 2, "backend": "torch"},
    ),
    "appo_numpy": TrainingRun(
        "cartpole/appo.toml", 40, {"n_steps": 256, "batch_size": 64, "n_epochs": 2}
    ),
    "ppo_continuous": TrainingRun(
        "emitter/ppo.toml", 6, {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
    ),
    "replay_q": TrainingRun("sonar_nav/q_teacher.toml", 12, {"lessons": 2, "lesson_replays": 2}),
    "neural_q": TrainingRun("sonar_nav/neural.toml", 8, {"gradient_steps": 5}),
    "adp": TrainingRun("khepera/adp.toml", 3),
    "artdp": TrainingRun("khepera/adp.toml", 3, algorithm="artdp"),
    "rtql": TrainingRun("khepera/adp.toml", 3, algorithm="rtql"),
    "lspi": TrainingRun("active_sensing/lspi.toml", 6, {"batch_episodes": 3}),
    "reps": TrainingRun(
        "tetherball/reps.toml", 24, {"rollouts_per_iteration": 8, "demonstrations": 4}
    ),
}


def _summary(params: dict[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in sorted(params):
        arr = np.asarray(params[name])
        flat = arr.astype(np.float64).ravel() if arr.dtype.kind in "fiub" else None
        out[name] = {
            "shape": list(arr.shape),
            "dtype": str(arr.dtype),
            **(
                {
                    "sum": float(flat.sum()),
                    "sum_sq": float((flat**2).sum()),
                    "first": [float(x) for x in flat[:6]],
                }
                if flat is not None
                else {}
            ),
        }
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def run(name: str) -> dict[str, Any]:
    import torch

    from shared.algorithms.loop import TrainingLoop
    from shared.algorithms.registry import build_algorithm
    from shared.experiment import load_experiment
    from shared.tasks import get_task

    torch.set_num_threads(1)  # the same sums on any core count
    spec = RUNS[name]
    experiment = load_experiment(ROOT / "experiments" / spec.experiment)
    algorithm = experiment.algorithm.model_copy(
        update={
            "name": spec.algorithm or experiment.algorithm.name,
            "config": {**experiment.algorithm.config, **spec.config},
        }
    )
    experiment = experiment.model_copy(update={"algorithm": algorithm})
    env = get_task(experiment.task).make_env(**experiment.task_args)
    try:
        learner = build_algorithm(experiment, env.observation_space, env.action_space)
        states = np.random.SeedSequence([experiment.seed, 0x60]).generate_state(spec.episodes)
        seeds = iter(int(s) for s in states)
        loop = TrainingLoop(
            env, learner, np.random.default_rng(experiment.seed), experiment.actors.batch_size
        )
        episodes = loop.run(spec.episodes, seeds)
        params, meta = learner.variables()
        meta = {**meta, **learner.spec.pacing_meta()}  # as the learner service publishes it
    finally:
        env.close()
    return _plain(
        {
            "episodes": [
                [e.episode_return, e.length, e.terminated, e.truncated, e.policy_version]
                for e in episodes
            ],
            "updates": [
                {"version": u.version, "episodes": u.episodes_played, "metrics": u.metrics}
                for u in loop.updates
            ],
            "variables": _summary(params),
            "meta": {k: v for k, v in meta.items() if not isinstance(v, (dict, list))},
        }
    )


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1]), sort_keys=True))
