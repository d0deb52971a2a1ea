"""What a task is: an env factory, hand-crafted controllers and how an episode is judged."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np


class Controller(Protocol):
    """A policy that acts from observations: a hand-crafted controller or a learned policy."""

    def reset(self) -> None: ...

    def act(self, obs: Any, rng: np.random.Generator) -> Any: ...


ControllerFactory = Callable[[gym.Env], Controller]


def register_once(env_id: str, entry_point: str, max_episode_steps: int | None) -> None:
    """Register a zenrl env id with its time limit, once: importing a task package again (or
    two test modules importing it) must not re-register. ``None``: no TimeLimit wrapper, for an
    env that ends every episode itself (one whose limit would truncate what it terminates)."""
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)


class RandomController:
    """Uniformly random actions of a discrete action space: the floor any policy should clear."""

    def __init__(self, env: gym.Env) -> None:
        self._n = int(env.action_space.n)  # type: ignore[attr-defined]

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        return int(rng.integers(self._n))


@dataclass(frozen=True)
class Outcome:
    label: str  # e.g. "goal", "timeout", "fell"
    success: bool


@dataclass(frozen=True)
class DiscreteState:
    """How a tabular learner sees a task: ``index`` maps a batch of observations [n, ...] to
    state numbers int64 [n] in ``[0, n_states)``."""

    n_states: int
    index: Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class LinearFeatures:
    """How a linear-Q learner (LSPI) sees a task: ``phi`` maps a batch of observations [n, ...]
    to features float64 [n, n_actions, n_blocks * block_size], so that Q(s, a) = phi[s, a] . w.

    The features come in ``n_blocks`` blocks of ``block_size``; a richer feature set of the same
    task that only appends entries to each block (the opponent features, say) can start from a
    smaller one's statistics (:func:`shared.algorithms.lstd.embed_lstd`)."""

    n_actions: int
    n_blocks: int
    block_size: int
    phi: Callable[[np.ndarray], np.ndarray]

    @property
    def n_features(self) -> int:
        return self.n_blocks * self.block_size


@dataclass(frozen=True)
class TaskSpec:
    """A task zenrl can train and evaluate on."""

    name: str
    make_env: Callable[..., gym.Env]  # keyword arguments come from the experiment's task_args
    controllers: Mapping[str, ControllerFactory] = field(default_factory=dict)
    # Judges a finished episode from its last step; the default says success = not terminated.
    judge: Callable[[bool, bool, Mapping[str, Any], float], Outcome] | None = None
    description: str = ""
    # For tabular learners (replay Q): the task's own discretisation of its observations.
    discrete_state: DiscreteState | None = None
    # The hand-crafted controller whose runs are recorded as lessons for learners with a teacher.
    teacher: str | None = None
    # Which actions one observation admits (bool [n_actions]); None: every action, always.
    action_mask: Callable[[np.ndarray], np.ndarray] | None = None
    # For linear-Q learners (LSPI): the task's feature sets by name (e.g. "eq6").
    linear_features: Mapping[str, LinearFeatures] = field(default_factory=dict)
    # For contextual policy search (REPS): (M, seed, task_args) -> M (context, theta) pairs,
    # float [M, d_s] and [M, d_theta], recorded from the task's hand-crafted player; a hook
    # that records DAgger rounds also takes ``rounds=`` and ``imitate_policy=`` (a function
    # (contexts, thetas) -> (context -> theta)), and returns M (rounds + 1) pairs.
    demonstrations: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None
    # For two-player tasks: (contenders by name, matches, seed, task_args, rules=None) -> one
    # row per contender (policy, hit_rate, matches_won, score, ...): what ``zenrl match``
    # prints; ``rules`` (a mapping) overrides the task's match rules where it can.
    two_player_matches: Callable[..., list[dict]] | None = None

    def outcome(
        self, terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
    ) -> Outcome:
        if self.judge is not None:
            return self.judge(terminated, truncated, info, episode_return)
        return Outcome("truncated" if truncated else "terminated", success=not terminated)
