"""From published weights to something that acts: one entry point for actors and the evaluator.

Each learner family names itself in ``meta["family"]``; this module picks the policy class for
it. A policy file on disk is an encoded :class:`shared.bus.messages.Weights` message, the same
bytes the learner publishes, so any bus client can read checkpoints too.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from shared.bus.messages import Weights, decode_message
from shared.policies.controller import ControllerPolicy
from shared.policies.linear_gaussian import LinearGaussianPolicy
from shared.policies.linear_q import LinearQPolicy
from shared.policies.mlp import MlpPolicy
from shared.policies.mlp_q import MlpQPolicy
from shared.policies.q_table import QTablePolicy, apply_delta


class Policy(Protocol):
    """What a learned policy offers: sample (exploring) or pick (deterministic) one action."""

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[Any, float]: ...


PolicyBuilder = Callable[[Mapping[str, np.ndarray], Mapping[str, Any]], Policy]

POLICY_FAMILIES: dict[str, PolicyBuilder] = {
    "controller": ControllerPolicy.from_weights,
    "mlp": MlpPolicy.from_weights,
    "mlp_q": MlpQPolicy.from_weights,
    "q_table": QTablePolicy.from_weights,
    "linear_q": LinearQPolicy.from_weights,
    "linear_gaussian": LinearGaussianPolicy.from_weights,
}

DeltaApplier = Callable[
    [Mapping[str, np.ndarray], Mapping[str, np.ndarray], Mapping[str, Any]], dict[str, np.ndarray]
]

# Families whose learners publish WeightsDelta messages, and how a delta becomes a snapshot.
DELTA_FAMILIES: dict[str, DeltaApplier] = {
    "q_table": apply_delta,
}


def policy_from_weights(params: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Policy:
    family = meta.get("family")
    builder = POLICY_FAMILIES.get(family) if isinstance(family, str) else None
    if builder is None:
        raise ValueError(f"unknown policy family {family!r}; known: {sorted(POLICY_FAMILIES)}")
    return builder(params, meta)


def acting_policy(weights: Weights, observation_space: gym.Space) -> Policy:
    """The policy of ``weights``, checked to act on ``observation_space``: it builds, and picks
    a finite action for an all-zero observation, exploring and greedy.

    Weights are checked by their sha256 on the way in, but a well-formed message can still
    name a family no one can build or hold arrays that do not fit the env. Actors and the
    evaluator ask this before they switch to a new version, and keep the one they hold if it
    raises ``ValueError`` (so one such message cannot take a job's actors away).
    """
    try:
        policy = policy_from_weights(weights.params, weights.meta)
        if weights.meta.get("family") == "controller":
            return policy  # a tuned controller acts through its env; it is built per env
        obs = np.zeros(observation_space.shape or (), np.float32)
        probe = np.random.default_rng(0)
        for deterministic in (False, True):
            action, _ = policy.select_action(obs, probe, deterministic=deterministic)
            values = np.asarray(action)
            if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
                raise ValueError(f"it picks the action {action!r}")
    except ValueError:
        raise
    except Exception as exc:  # any builder or forward-pass failure is the message's fault
        raise ValueError(f"{type(exc).__name__}: {exc}") from None
    return policy


TASK_ARGS_META = "task_args"  # in a policy file's meta: the env arguments it plays on


def decode_policy_file(payload: bytes) -> Weights:
    """Decode a policy file (an encoded Weights message); raises DecodeError if it is not one."""
    weights: Weights = decode_message(payload, expected=Weights)
    return weights


class LearnedController:
    """A learned policy behind the Controller interface (greedy by default: evaluation)."""

    def __init__(self, policy: Policy, deterministic: bool = True) -> None:
        self.policy = policy
        self.deterministic = deterministic

    def reset(self) -> None:
        reset = getattr(self.policy, "reset", None)  # a tuned controller keeps per-episode state
        if reset is not None:
            reset()

    def act(self, obs: Any, rng: np.random.Generator) -> Any:
        action, _ = self.policy.select_action(
            np.asarray(obs, np.float32), rng, deterministic=self.deterministic
        )
        clip = getattr(self.policy, "clip_action", None)
        return clip(action) if clip is not None else action


def learned_controller_factory(weights: Weights) -> Callable[[gym.Env], LearnedController]:
    if weights.meta.get("family") == "controller":
        ControllerPolicy.from_weights(weights.params, weights.meta)  # a bad file fails now
        # A tuned controller is rebuilt for each env it plays: some act through their env.
        return lambda env: LearnedController(
            ControllerPolicy.from_weights(weights.params, weights.meta, env)
        )
    policy = policy_from_weights(weights.params, weights.meta)
    return lambda env: LearnedController(policy)
