"""Least-squares policy iteration (Lagoudakis & Parr 2003) over a task's linear features.

Read top to bottom: the config, then :class:`LSPILearner`, the learner-facing shell, and
:func:`build_lspi`, its factory. The maths - LSTD-Q, the greedy policy of a weight vector, the
evaluation/improvement loop and :func:`~shared.algorithms.lstd.embed_lstd`, which carries
statistics over to a richer feature set - are in :mod:`shared.algorithms.lstd`.

Q(s, a) = phi(s, a) . w, with phi the task's named feature set
(:class:`shared.tasks.base.LinearFeatures`). LSTD-Q for a policy pi solves A w = b with

    A = sum phi(s, a) (phi(s, a) - gamma phi(s', pi(s')))^T,   b = sum phi(s, a) r

(L&P 2003's LSTDQ; the active-sensing paper's eq. 3-4). Terminated steps have no successor
(phi' = 0); truncated ones (time limits) bootstrap. Two modes:

- ``"lspi"``: keep (up to ``max_samples``) raw transitions; after each batch of finished
  episodes re-run LSTD-Q over all of them with the current greedy policy, improving the policy
  until the weights stop moving - the paper's off-line LSPI, repeated as data arrives.
- ``"accumulate"``: A and b only grow: each batch adds its samples with pi(s') of the policy
  current when the batch arrives, and w is solved once per batch (Kwok's on-line variant, the
  active-sensing paper's). Cheaper, but old samples keep the successor actions of old policies.

Features are recomputed from the raw observations (in chunks, so memory stays bounded): a
sample's phi(s', pi(s')) changes whenever the policy does, and raw rows are far smaller.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import gymnasium
import numpy as np
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass

from shared.algorithms.base import LearnerSpec, Params
from shared.algorithms.lstd import (
    Samples,
    greedy_actions,
    lspi,
    lstd_statistics,
    solve_lstd,
    start_statistics,
    td_errors,
    warm_start_lstd,
)
from shared.bus.messages import TransitionBatch
from shared.policies.loading import decode_policy_file
from shared.tasks.base import LinearFeatures

STATE_FORMAT = "zenrl.lspi/1"


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class LSPIConfig:
    """LSPI settings; the ``[algorithm.config]`` TOML table."""

    features: str = "eq6"
    """The feature set, by name in the task's ``linear_features``."""
    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.9
    """Discount factor."""
    epsilon: Annotated[float, Field(ge=0, le=1)] = 0.05
    """Random-action probability of the actors' epsilon-greedy policy (travels in meta)."""
    batch_episodes: Annotated[int, Field(gt=0)] = 50
    """Finished episodes per policy evaluation (and so per published weights version)."""
    ridge: Annotated[float, Field(ge=0)] = 1e-3
    """Added to A's diagonal before solving: keeps features never seen from making A singular."""
    mode: Literal["lspi", "accumulate"] = "lspi"
    """"lspi": re-evaluate over all kept samples; "accumulate": A, b only grow (module doc)."""
    tolerance: Annotated[float, Field(gt=0)] = 0.01
    """||w_new - w_old|| below which policy iteration (and, across batches, learning) stops."""
    max_iterations: Annotated[int, Field(gt=0)] = 20
    """Bound on evaluation/improvement rounds per batch ("lspi" mode)."""
    max_samples: Annotated[int, Field(gt=0)] = 200_000
    """Transitions kept in "lspi" mode; the oldest go first."""
    stop_on_convergence: bool = True
    """Once two consecutive batch solutions differ by < tolerance, freeze w (data still counted)."""
    warm_start: str | None = None
    """A policy file (encoded Weights) of an LSPI learner whose lstd/A, lstd/b start A and b."""
    seed: int = 0
    """Unused by the maths (it is deterministic); kept so jobs can seed every learner alike."""


# -- the learner-facing shell ------------------------------------------------------------------


class LSPILearner:
    """Gathers transitions, evaluates and improves the linear Q per batch of episodes."""

    name = "lspi"

    def __init__(
        self,
        config: LSPIConfig,
        features: LinearFeatures,
        obs_shape: Sequence[int],
        task_name: str,
        prior: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.config, self.features, self.task_name = config, features, task_name
        self.obs_shape = tuple(int(d) for d in obs_shape)
        K = features.n_features
        self.A0, self.b0 = start_statistics(K, *(prior or (None, None)))
        self.A, self.b = self.A0.copy(), self.b0.copy()
        # Before any data: the warm start's solution, or 0 (every action ties: action 0 greedy).
        self.w = solve_lstd(self.A, self.b, config.ridge) if prior is not None else np.zeros(K)
        self.samples = Samples.empty(self.obs_shape)  # "lspi" mode only
        self._pending: list[Samples] = []
        self.pending_episodes = self.episodes = self.updates = 0
        self.absorbed = self.ignored = 0  # samples in A, b ("accumulate"); ignored once frozen
        self.converged = False
        self.solved = False  # whether w solves a batch yet: convergence compares two solutions

    # -- ingesting --------------------------------------------------------------------------
    @property
    def spec(self) -> LearnerSpec:
        # Off-policy, but paced: actors play their share of each batch of episodes with one
        # version, then wait for the next - one policy evaluation per batch, as in the paper.
        return LearnerSpec(
            name=self.name,
            on_policy=False,
            pacing="episodes",
            per_version=self.config.batch_episodes,
        )

    def observe(self, batch: TransitionBatch) -> int:
        """Queue one checked batch (:class:`~shared.algorithms.feed.BatchCheck`); its rows."""
        n = len(batch)
        if n == 0:
            return 0
        self._pending.append(
            Samples(
                batch.obs.astype(np.float32, copy=False),
                batch.action.astype(np.int64),
                batch.reward.astype(np.float64),
                batch.next_obs.astype(np.float32, copy=False),
                batch.terminated.astype(bool),
                batch.truncated.astype(bool),
            )
        )
        self.pending_episodes += int(np.count_nonzero(batch.terminated | batch.truncated))
        return n

    def ready(self) -> bool:
        return self.pending_episodes >= self.config.batch_episodes

    # -- updating ---------------------------------------------------------------------------
    def update(self) -> dict[str, float]:
        config, phi = self.config, self.features.phi
        batch = Samples.concat(self._pending, self.obs_shape)
        self._pending = []
        self.episodes += self.pending_episodes
        self.pending_episodes = 0
        self.updates += 1
        if self.converged and config.stop_on_convergence:
            self.ignored += len(batch)
            return self._stats(batch, change=0.0, iterations=0)
        w_old = self.w
        if config.mode == "lspi":
            self.samples = Samples.concat([self.samples, batch], self.obs_shape).newest(
                config.max_samples
            )
            result = lspi(
                self.samples,
                phi,
                w_old,
                config.gamma,
                config.ridge,
                config.tolerance,
                config.max_iterations,
                self.A0,
                self.b0,
            )
            self.w, self.A, self.b, iterations = result.w, result.A, result.b, result.iterations
        else:  # "accumulate": pi(s') is the policy current as this batch arrives
            self.A, self.b = lstd_statistics(batch, phi, w_old, config.gamma, self.A, self.b)
            self.w, iterations = solve_lstd(self.A, self.b, config.ridge), 1
            self.absorbed += len(batch)
        change = float(np.linalg.norm(self.w - w_old))
        self.converged = self.solved and change < config.tolerance
        self.solved = True
        return self._stats(batch, change, iterations)

    def _stats(self, batch: Samples, change: float, iterations: int) -> dict[str, float]:
        td = td_errors(batch, self.features.phi, self.w, self.config.gamma)
        samples = len(self.samples) if self.config.mode == "lspi" else self.absorbed
        return {
            "charts/weight_change": change,
            "charts/converged": float(self.converged),
            "charts/samples": float(samples),
            "charts/ignored_samples": float(self.ignored),
            "charts/episodes": float(self.episodes),
            "charts/lspi_iterations": float(iterations),
            "losses/td_abs": float(np.mean(np.abs(td))) if len(td) else 0.0,
        }

    # -- serving ----------------------------------------------------------------------------
    def variables(self) -> tuple[Params, dict[str, Any]]:
        params = {
            "w": self.w.astype(np.float32),
            "lstd/A": self.A.astype(np.float32),
            "lstd/b": self.b.astype(np.float32),
        }
        meta = {
            "family": "linear_q",
            "algorithm": self.name,
            "task": self.task_name,
            "features": self.config.features,
            "n_actions": self.features.n_actions,
            "n_features": self.features.n_features,
            "epsilon": self.config.epsilon,
            "updates": self.updates,
            "episodes": self.episodes,
            "converged": self.converged,
        }
        return params, meta

    def greedy_action(self, obs: np.ndarray) -> int:
        return int(greedy_actions(self.features.phi(np.asarray(obs)[None]), self.w)[0])

    def delta(self) -> Params | None:
        return None  # w, A and b go out whole

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "config": dataclasses.asdict(self.config),
            "w": self.w.copy(),
            "A": self.A.copy(),
            "b": self.b.copy(),
            "A0": self.A0.copy(),
            "b0": self.b0.copy(),
            "samples": self.samples.arrays(),
            "pending": Samples.concat(self._pending, self.obs_shape).arrays(),
            "pending_episodes": self.pending_episodes,
            "episodes": self.episodes,
            "updates": self.updates,
            "absorbed": self.absorbed,
            "ignored": self.ignored,
            "converged": self.converged,
            "solved": self.solved,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not an LSPI state: format {state.get('format')!r}")
        K = self.features.n_features
        if np.shape(state["w"]) != (K,) or np.shape(state["samples"]["obs"])[1:] != self.obs_shape:
            raise ValueError(
                f"LSPI state does not fit {K} features and observations {self.obs_shape}"
            )
        for key in ("w", "A", "b", "A0", "b0"):
            setattr(self, key, np.array(state[key], np.float64))
        self.samples = Samples(**{k: np.array(v) for k, v in state["samples"].items()})
        pending = Samples(**{k: np.array(v) for k, v in state["pending"].items()})
        self._pending = [pending] if len(pending) else []
        for key in ("pending_episodes", "episodes", "updates", "absorbed", "ignored"):
            setattr(self, key, int(state[key]))
        self.converged, self.solved = bool(state["converged"]), bool(state["solved"])


def build_lspi(
    config: LSPIConfig, obs_space: gymnasium.Space, action_space: gymnasium.Space, context: Any
) -> LSPILearner:
    """The registry's factory: the task's feature set, and a warm start's statistics if asked
    (the one file this module reads, at build time)."""
    task = context.task
    features = task.linear_features.get(config.features)
    if features is None:
        raise ValueError(
            f"lspi: task {task.name!r} has no linear feature set "
            f"{config.features!r}; it has {sorted(task.linear_features)}"
        )
    if not isinstance(action_space, gymnasium.spaces.Discrete) or (
        int(action_space.n) != features.n_actions
    ):
        raise ValueError(
            f"lspi: feature set {config.features!r} needs Discrete("
            f"{features.n_actions}) actions, got {action_space}"
        )
    prior = None
    if config.warm_start is not None:
        try:
            weights = decode_policy_file(Path(config.warm_start).read_bytes())
        except OSError as exc:
            raise ValueError(f"lspi: cannot read warm start {config.warm_start!r}: {exc}") from None
        prior = warm_start_lstd(weights.params, weights.meta, task, config.features)
    return LSPILearner(config, features, obs_space.shape or (), task.name, prior)
