"""Per-row costs of every shipped experiment's learner and actor, in one process.

For the scale model (docs/performance.md, :mod:`bench.scale_model`): how many actors one
learner can feed is ``a / b``, where

- ``a`` is an actor's seconds per env step: the env, the policy's choice, the transition
  writer, and loading each new version's weights;
- ``b`` is the learner's seconds per row: ``observe``, ``ready``, ``update`` and
  ``variables`` (the weights it serves); the batch check, which the host runs, is in ``a``.

Each experiment in :data:`EXPERIMENTS` trains in :class:`~shared.algorithms.loop.TrainingLoop`
(the learner service's loop without the bus, one core, the services' BLAS threads) for about
``seconds``, from its own seed and training episode seeds. The bus's share is left out:
:mod:`bench.ingest` and the product-path jobs measure it. Budgets are wall seconds, so a slow
env plays few episodes: an episodic learner (LSPI's batches, REPS's turns) may make few updates
in a short run, and the result says how many.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from services.common.settings import load_settings
from services.common.threads import limit_blas_threads
from shared.algorithms.loop import TrainingLoop
from shared.bus.messages import TransitionBatch
from shared.seeds import training_env_seed

ROOT = Path(__file__).resolve().parents[1]

# name -> (experiment file, the PPO learner's backend where not the file's): every learner
# family zenrl ships, on the task it ships it for (CartPole's APPO file steps in numpy already).
EXPERIMENTS: dict[str, tuple[str, str | None]] = {
    "cartpole ppo": ("experiments/cartpole/ppo.toml", None),
    "cartpole ppo, numpy": ("experiments/cartpole/ppo.toml", "numpy"),
    "cartpole appo, torch": ("experiments/cartpole/appo.toml", "torch"),
    "cartpole appo (numpy)": ("experiments/cartpole/appo.toml", None),
    "emitter ppo": ("experiments/emitter/ppo.toml", None),
    "emitter ppo, numpy": ("experiments/emitter/ppo.toml", "numpy"),
    "emitter appo": ("experiments/emitter/appo.toml", None),
    "emitter appo, numpy": ("experiments/emitter/appo.toml", "numpy"),
    "sonar replay Q (teacher)": ("experiments/sonar_nav/q_teacher.toml", None),
    "sonar neural Q": ("experiments/sonar_nav/neural.toml", None),
    "active sensing LSPI": ("experiments/active_sensing/lspi.toml", None),
    "mountain car LSPI": ("experiments/mountain_car/lspi.toml", None),
    "khepera ADP": ("experiments/khepera/adp.toml", None),
    "tetherball REPS": ("experiments/tetherball/reps.toml", None),
}

UNCAPPED = "cartpole appo (numpy)"  # also measured with the BLAS pools uncapped


class TimedLearner:
    """A learner whose every call is timed: the learner's share of the loop's time."""

    def __init__(self, learner: Any) -> None:
        self._learner = learner
        self.seconds = 0.0
        self.rows = 0
        self.updates = 0

    @property
    def spec(self) -> Any:
        return self._learner.spec

    def _timed(self, name: str, *args: Any) -> Any:
        started = time.perf_counter()
        try:
            return getattr(self._learner, name)(*args)
        finally:
            self.seconds += time.perf_counter() - started

    def observe(self, batch: TransitionBatch) -> int:
        self.rows += len(batch)
        return int(self._timed("observe", batch))

    def ready(self) -> bool:
        return bool(self._timed("ready"))

    def update(self) -> dict[str, float]:
        self.updates += 1
        return dict(self._timed("update"))

    def variables(self) -> Any:
        return self._timed("variables")

    def delta(self) -> Any:
        return self._timed("delta")

    def save(self) -> dict[str, Any]:
        return dict(self._learner.save())

    def restore(self, state: Any) -> None:
        self._learner.restore(state)


def measure(path: str, seconds: float, backend: str | None = None) -> dict[str, Any]:
    """Train one experiment for about ``seconds`` (with ``backend`` for its PPO learner, if
    given); its ``a``, ``b`` and what it played."""
    from shared.experiment import load_experiment
    from shared.tasks import get_task
    from studies.common.learners import build_learner

    experiment = load_experiment(ROOT / path)
    config = dict(experiment.algorithm.config)
    if backend is not None:
        config["backend"] = backend
    task = get_task(experiment.task)
    env = task.make_env(**experiment.task_args)
    try:
        learner = TimedLearner(
            build_learner(
                task,
                experiment.task_args,
                experiment.algorithm.name,
                config,
                experiment.seed,
                env.observation_space,
                env.action_space,
            )
        )
        rng = np.random.default_rng(experiment.seed)
        loop = TrainingLoop(env, learner, rng, experiment.actors.batch_size, run_id="costs")
        started = time.perf_counter()
        steps = episodes = 0
        while time.perf_counter() - started < seconds:
            seed_seq = np.random.SeedSequence([experiment.seed, 0xC057, episodes])
            played = loop.episode(training_env_seed(seed_seq))
            steps += played.length
            episodes += 1
        total = time.perf_counter() - started
    finally:
        env.close()
    learner_s = learner.seconds
    a = (total - learner_s) / max(steps, 1)
    b = learner_s / max(learner.rows, 1)
    return {
        "experiment": path,
        "algorithm": experiment.algorithm.name,
        "backend": backend,
        "seconds": total,
        "env_steps": steps,
        "episodes": episodes,
        "updates": learner.updates,
        "learner_share": learner_s / total,
        "actor_s_per_step": a,
        "learner_s_per_row": b,
        "actors_one_learner_feeds": a / b if b > 0 else float("inf"),
    }


def run(quick: bool = False) -> dict[str, Any]:
    seconds = 2.0 if quick else 10.0
    blas_threads = load_settings().blas_threads  # ZENRL_BLAS_THREADS, as a service reads it
    with limit_blas_threads(blas_threads):
        experiments = {
            name: measure(path, seconds, backend) for name, (path, backend) in EXPERIMENTS.items()
        }
    # The cap's a/b: the numpy PPO step with the BLAS pools as the libraries start them.
    path, backend = EXPERIMENTS[UNCAPPED]
    uncapped = measure(path, seconds, backend)
    return {
        "description": (
            "each shipped experiment in shared.algorithms.loop.TrainingLoop (one process, no "
            f"bus) for about {seconds:.0f} s: a = actor seconds per env step (env, policy, "
            "writer, weights loading, batch check), b = learner seconds per row (observe, "
            "ready, update, variables)"
        ),
        "seconds_each": seconds,
        "blas_threads": blas_threads,
        "experiments": experiments,
        "blas_uncapped": {UNCAPPED: uncapped},
    }
