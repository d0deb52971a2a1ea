"""The learners zenrl hosts, by name: config dataclass and factory.

Each algorithm module in ``shared/algorithms`` offers one frozen config dataclass and one class
with the :class:`~shared.algorithms.base.Learner` interface, which declares what it needs of its
host in a :class:`~shared.algorithms.base.LearnerSpec`. The learner service knows nothing else
about them; ``docs/extending.md`` says how to add one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from pydantic import ValidationError

from shared.algorithms.base import Learner
from shared.experiment import Experiment
from shared.tasks import TaskSpec, get_task


@dataclass(frozen=True)
class TaskContext:
    """What some learners need beyond the spaces: the task (its discrete state, its teacher),
    the experiment's task arguments and seed (to record the teacher's lessons)."""

    task: TaskSpec
    task_args: dict[str, Any]
    seed: int


@dataclass(frozen=True)
class AlgorithmEntry:
    config_type: type
    build: Callable[[Any, gym.Space, gym.Space, TaskContext], Learner]


def _ppo() -> AlgorithmEntry:
    from shared.algorithms.ppo import PPO, PPOConfig

    return AlgorithmEntry(PPOConfig, lambda config, obs, act, context: PPO(config, obs, act))


def _appo() -> AlgorithmEntry:
    from shared.algorithms.appo import APPO, APPOConfig

    return AlgorithmEntry(APPOConfig, lambda config, obs, act, context: APPO(config, obs, act))


def _replay_q() -> AlgorithmEntry:
    from shared.algorithms.replay_q import ReplayQConfig, build_replay_q

    return AlgorithmEntry(ReplayQConfig, build_replay_q)


def _neural_q() -> AlgorithmEntry:
    from shared.algorithms.neural_q import NeuralQConfig, build_neural_q

    return AlgorithmEntry(NeuralQConfig, build_neural_q)


def _lspi() -> AlgorithmEntry:
    from shared.algorithms.lspi import LSPIConfig, build_lspi

    return AlgorithmEntry(LSPIConfig, build_lspi)


def _reps() -> AlgorithmEntry:
    from shared.algorithms.reps import REPSConfig, build_reps

    return AlgorithmEntry(REPSConfig, build_reps)


def _module_rl(config_name: str) -> Callable[[], AlgorithmEntry]:
    def entry() -> AlgorithmEntry:
        from shared.algorithms import module_rl

        return AlgorithmEntry(getattr(module_rl, config_name), module_rl.build_module_learner)

    return entry


ALGORITHMS: dict[str, Callable[[], AlgorithmEntry]] = {
    "ppo": _ppo,
    # PPO without waiting: asynchronous actors, V-trace against their policy lag.
    "appo": _appo,
    "replay_q": _replay_q,
    "neural_q": _neural_q,
    # The model-based family (module-level switching, modular-rl-khepera): ADP, ARTDP, RTQL.
    "adp": _module_rl("ADPConfig"),
    "artdp": _module_rl("ARTDPConfig"),
    "rtql": _module_rl("RTQLConfig"),
    # Least-squares policy iteration over a task's linear features (Lagoudakis & Parr 2003).
    "lspi": _lspi,
    # Contextual REPS over a linear-Gaussian policy of episode parameters (tetherball paper).
    "reps": _reps,
}


def validate_algorithm(name: str, config: dict[str, Any], seed: int = 0) -> Any:
    """The algorithm's frozen config; ``ValueError`` naming ``algorithm.config.<field>``."""
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm.name: unknown algorithm {name!r}; known: {sorted(ALGORITHMS)}")
    entry = ALGORITHMS[name]()
    values = dict(config)
    if "seed" in _fields(entry.config_type):
        values.setdefault("seed", seed)  # the job's seed, unless the section sets one
    try:
        return entry.config_type(**values)
    except ValidationError as exc:
        problems = "; ".join(
            f"algorithm.config.{'.'.join(str(p) for p in err['loc'])}: {err['msg']}"
            for err in exc.errors()
        )
        raise ValueError(problems) from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"algorithm.config: {exc}") from None


def algorithm_config(experiment: Experiment) -> Any:
    return validate_algorithm(
        experiment.algorithm.name, dict(experiment.algorithm.config), experiment.seed
    )


def build_algorithm(
    experiment: Experiment, obs_space: gym.Space, action_space: gym.Space
) -> Learner:
    entry = ALGORITHMS[experiment.algorithm.name]()
    context = TaskContext(get_task(experiment.task), dict(experiment.task_args), experiment.seed)
    return entry.build(algorithm_config(experiment), obs_space, action_space, context)


def _fields(config_type: type) -> set[str]:
    return set(getattr(config_type, "__dataclass_fields__", {}))
