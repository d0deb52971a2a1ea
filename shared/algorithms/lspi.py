"""Least-squares policy iteration (Lagoudakis & Parr 2003) over a task's linear features.

Read top to bottom: the config; the maths - LSTD-Q (:func:`lstdq`, :func:`lstd_statistics`),
the greedy policy of a weight vector (:func:`greedy_actions`), the evaluation/improvement loop
(:func:`lspi`) and :func:`embed_lstd`, which carries statistics over to a richer feature set;
then :class:`LSPILearner`, the learner-facing shell, and :func:`build_lspi`, its factory.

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
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import gymnasium
import numpy as np
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass

from shared.policies.loading import decode_policy_file
from shared.tasks.base import LinearFeatures, TaskSpec

STATE_FORMAT = "zenrl.lspi/1"
CHUNK = 4096  # rows per feature evaluation: bounds memory at CHUNK * n_actions * K floats

Phi = Callable[[np.ndarray], np.ndarray]  # obs [n, ...] -> float64 [n, n_actions, K]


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


# -- the maths ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Samples:
    """Raw transitions, columnar; features are computed from them when needed."""

    obs: np.ndarray  # float32 [n, *obs_shape]
    action: np.ndarray  # int64 [n]
    reward: np.ndarray  # float64 [n]
    next_obs: np.ndarray  # float32 [n, *obs_shape]
    terminated: np.ndarray  # bool [n]
    truncated: np.ndarray  # bool [n]

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    @classmethod
    def empty(cls, obs_shape: Sequence[int]) -> Samples:
        obs = np.zeros((0, *obs_shape), np.float32)
        return cls(obs, np.zeros(0, np.int64), np.zeros(0), obs.copy(), np.zeros(0, bool),
                   np.zeros(0, bool))  # fmt: skip

    @classmethod
    def concat(cls, parts: Sequence[Samples], obs_shape: Sequence[int]) -> Samples:
        if not parts:
            return cls.empty(obs_shape)
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts])
                     for f in dataclasses.fields(cls)))  # fmt: skip

    def rows(self, start: int, stop: int) -> Samples:
        return Samples(*(getattr(self, f.name)[start:stop] for f in dataclasses.fields(self)))

    def newest(self, n: int) -> Samples:
        return self if len(self) <= n else self.rows(len(self) - n, len(self))

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name).copy() for f in dataclasses.fields(self)}


def lstd_sums(
    phi_sa: np.ndarray, phi_next: np.ndarray, reward: np.ndarray, ended: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """This block of rows' share of A and b (eq. 3-4); ``ended`` (terminated) rows have phi' = 0."""
    phi_next = np.where(np.asarray(ended, bool)[:, None], 0.0, phi_next)
    return phi_sa.T @ (phi_sa - gamma * phi_next), phi_sa.T @ np.asarray(reward, np.float64)


def solve_lstd(A: np.ndarray, b: np.ndarray, ridge: float) -> np.ndarray:
    """w with (A + ridge I) w = b; least squares where that matrix is singular."""
    M = A + ridge * np.eye(len(b))
    try:
        w = np.linalg.solve(M, b)
        if np.all(np.isfinite(w)):
            return w
    except np.linalg.LinAlgError:
        pass
    return np.linalg.lstsq(M, b, rcond=None)[0]


def _start(K: int, A0: np.ndarray | None, b0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    A = np.zeros((K, K)) if A0 is None else np.array(A0, np.float64)
    b = np.zeros(K) if b0 is None else np.array(b0, np.float64)
    return A, b


def lstdq(
    phi_sa: np.ndarray, phi_next: np.ndarray, reward: np.ndarray, ended: np.ndarray,
    gamma: float, ridge: float, A0: np.ndarray | None = None, b0: np.ndarray | None = None,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """LSTD-Q from features already evaluated: phi_sa [n, K], phi_next = phi(s', pi(s')) [n, K].
    A = A0 + sum phi (phi - gamma phi')^T, b = b0 + sum phi r; returns (w, A, b)."""
    A, b = _start(phi_sa.shape[1], A0, b0)
    for start in range(0, len(reward), chunk):
        rows = slice(start, start + chunk)
        dA, db = lstd_sums(phi_sa[rows], phi_next[rows], reward[rows], ended[rows], gamma)
        A += dA
        b += db
    return solve_lstd(A, b, ridge), A, b


def greedy_actions(phi_all: np.ndarray, w: np.ndarray) -> np.ndarray:
    """argmax_a phi(s, a) . w for phi_all [n, A, K]; ties go to the lowest action."""
    return np.argmax(phi_all @ w, axis=1)


def _features(samples: Samples, phi: Phi, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """phi(s, a) and phi(s', pi_w(s')) of a chunk of samples."""
    rows = np.arange(len(samples))
    phi_next_all = phi(samples.next_obs)
    phi_next = phi_next_all[rows, greedy_actions(phi_next_all, w)]
    return phi(samples.obs)[rows, samples.action], phi_next


def lstd_statistics(
    samples: Samples, phi: Phi, w: np.ndarray, gamma: float, A0: np.ndarray | None = None,
    b0: np.ndarray | None = None, chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """A and b of the greedy policy of ``w`` over ``samples``, features evaluated chunk by chunk."""
    A, b = _start(len(w), A0, b0)
    for start in range(0, len(samples), chunk):
        part = samples.rows(start, start + chunk)
        dA, db = lstd_sums(*_features(part, phi, w), part.reward, part.terminated, gamma)
        A += dA
        b += db
    return A, b


def td_errors(
    samples: Samples, phi: Phi, w: np.ndarray, gamma: float, chunk: int = CHUNK
) -> np.ndarray:
    """r + gamma Q(s', pi_w(s')) - Q(s, a) per sample (no successor where terminated)."""
    errors = []
    for start in range(0, len(samples), chunk):
        part = samples.rows(start, start + chunk)
        phi_sa, phi_next = _features(part, phi, w)
        successor = np.where(part.terminated, 0.0, phi_next @ w)
        errors.append(part.reward + gamma * successor - phi_sa @ w)
    return np.concatenate(errors) if errors else np.zeros(0)


@dataclasses.dataclass(frozen=True)
class LSPIResult:
    w: np.ndarray  # the last solution
    A: np.ndarray  # the statistics it solves (without the ridge)
    b: np.ndarray
    iterations: int
    weight_change: float  # ||w - w of the round before||
    converged: bool


def lspi(
    samples: Samples, phi: Phi, w: np.ndarray, gamma: float, ridge: float, tolerance: float,
    max_iterations: int, A0: np.ndarray | None = None, b0: np.ndarray | None = None,
    chunk: int = CHUNK,
) -> LSPIResult:  # fmt: skip
    """LSPI (L&P 2003): evaluate the greedy policy of ``w`` by LSTD-Q, make it the policy,
    repeat until ||w_new - w_old|| < tolerance or ``max_iterations`` rounds. A0, b0 (a warm
    start's statistics) are added to every round's A and b."""
    A, b = _start(len(w), A0, b0)
    change, iterations = float("inf"), 0
    while iterations < max_iterations and not change < tolerance:
        A, b = lstd_statistics(samples, phi, w, gamma, A0, b0, chunk)
        w_new = solve_lstd(A, b, ridge)
        change, w, iterations = float(np.linalg.norm(w_new - w)), w_new, iterations + 1
    return LSPIResult(w, A, b, iterations, change, change < tolerance)


def embed_lstd(
    A: np.ndarray, b: np.ndarray, n_blocks: int, old_block: int, new_block: int
) -> tuple[np.ndarray, np.ndarray]:
    """A, b of ``n_blocks`` blocks of ``old_block`` features placed into blocks of ``new_block``:
    entry (block i, j) keeps its place in block i, the appended entries are zero. With the ridge,
    the embedded system solves to the old w on the old entries and 0 on the new ones, so Q is
    unchanged wherever the new features are zero."""
    if new_block < old_block:
        raise ValueError(f"cannot embed blocks of {old_block} into smaller ones of {new_block}")
    old_k = n_blocks * old_block
    if A.shape != (old_k, old_k) or b.shape != (old_k,):
        raise ValueError(f"A {A.shape}, b {b.shape} are not {n_blocks} blocks of {old_block}")
    index = (np.arange(n_blocks)[:, None] * new_block + np.arange(old_block)).ravel()
    A_new = np.zeros((n_blocks * new_block,) * 2)
    b_new = np.zeros(n_blocks * new_block)
    A_new[np.ix_(index, index)] = A
    b_new[index] = b
    return A_new, b_new


def warm_start_lstd(
    params: Mapping[str, np.ndarray], meta: Mapping[str, Any], task: TaskSpec, features: str
) -> tuple[np.ndarray, np.ndarray]:
    """A, b from an LSPI policy's params for ``task``'s feature set ``features``: as they are
    if the policy used that set, embedded if it used a smaller set with the same blocks."""
    if meta.get("task") != task.name:
        raise ValueError(f"warm start: policy is for task {meta.get('task')!r}, not {task.name!r}")
    if "lstd/A" not in params or "lstd/b" not in params:
        raise ValueError("warm start: policy has no lstd/A and lstd/b (not an LSPI policy)")
    A, b = np.asarray(params["lstd/A"], np.float64), np.asarray(params["lstd/b"], np.float64)
    target = task.linear_features[features]
    source_name = str(meta.get("features"))
    source = task.linear_features.get(source_name)
    if source is None:
        raise ValueError(f"warm start: task {task.name!r} has no feature set {source_name!r}")
    if source_name != features and (
        source.n_blocks != target.n_blocks or source.block_size >= target.block_size
    ):
        raise ValueError(f"warm start: feature set {source_name!r} does not embed in {features!r}"
                         " (needs the same blocks, each smaller)")  # fmt: skip
    k = source.n_features
    if A.shape != (k, k) or b.shape != (k,):
        raise ValueError(f"warm start: lstd/A {A.shape}, lstd/b {b.shape} do not fit {k} features")
    if source_name == features:
        return A, b
    return embed_lstd(A, b, target.n_blocks, source.block_size, target.block_size)


# -- the learner-facing shell ------------------------------------------------------------------


class LSPILearner:
    """Gathers transitions, evaluates and improves the linear Q per batch of episodes."""

    name = "lspi"
    data_kind = "transitions"
    on_policy = False

    def __init__(
        self, config: LSPIConfig, features: LinearFeatures, obs_shape: Sequence[int],
        task_name: str, prior: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:  # fmt: skip
        self.config, self.features, self.task_name = config, features, task_name
        self.obs_shape = tuple(int(d) for d in obs_shape)
        K = features.n_features
        self.A0, self.b0 = _start(K, *(prior or (None, None)))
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
    def observe(self, batch: Any) -> int:
        """Queue one transition batch; ``ValueError`` (nothing kept) if it is malformed."""
        reward = np.asarray(batch.reward, np.float64)
        n = reward.shape[0] if reward.ndim == 1 else -1
        action = np.asarray(batch.action)
        if n < 0 or action.shape != (n,) or action.dtype.kind not in "iu":
            raise ValueError(f"batch needs int actions [n] and rewards [n], got "
                             f"{action.dtype}{action.shape} and {reward.shape}")  # fmt: skip
        if np.any((action < 0) | (action >= self.features.n_actions)):
            raise ValueError(f"batch action out of range [0, {self.features.n_actions})")
        if not np.all(np.isfinite(reward)):
            raise ValueError("batch reward has non-finite values")
        obs = np.asarray(batch.obs, np.float32)
        next_obs = np.asarray(batch.next_obs, np.float32)
        for name, arr in (("obs", obs), ("next_obs", next_obs)):
            if arr.shape != (n, *self.obs_shape):
                raise ValueError(f"batch {name} has shape {arr.shape}, expected "
                                 f"{(n, *self.obs_shape)}")  # fmt: skip
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"batch {name} has non-finite values")
        terminated = np.asarray(batch.terminated, bool)
        truncated = np.asarray(batch.truncated, bool)
        if terminated.shape != (n,) or truncated.shape != (n,):
            raise ValueError("batch terminated/truncated must be bool [n]")
        if n == 0:
            return 0
        self._pending.append(Samples(obs, action.astype(np.int64), reward, next_obs,
                                     terminated, truncated))  # fmt: skip
        self.pending_episodes += int(np.count_nonzero(terminated | truncated))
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
            result = lspi(self.samples, phi, w_old, config.gamma, config.ridge, config.tolerance,
                          config.max_iterations, self.A0, self.b0)  # fmt: skip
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
    def get_variables(self) -> tuple[dict[str, np.ndarray], dict]:
        params = {
            "w": self.w.astype(np.float32),
            "lstd/A": self.A.astype(np.float32),
            "lstd/b": self.b.astype(np.float32),
        }
        meta = {
            "family": "linear_q", "algorithm": self.name, "task": self.task_name,
            "features": self.config.features, "n_actions": self.features.n_actions,
            "n_features": self.features.n_features, "epsilon": self.config.epsilon,
            "updates": self.updates, "episodes": self.episodes, "converged": self.converged,
            # Actors play their share of each batch with this version, then wait for the next
            # (services/sim_actor/actor.py): one policy evaluation per batch, as in the paper.
            "episodes_per_version": self.config.batch_episodes,
        }  # fmt: skip
        return params, meta

    def greedy_action(self, obs: np.ndarray) -> int:
        return int(greedy_actions(self.features.phi(np.asarray(obs)[None]), self.w)[0])

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict:
        return {
            "format": STATE_FORMAT, "config": dataclasses.asdict(self.config),
            "w": self.w.copy(), "A": self.A.copy(), "b": self.b.copy(),
            "A0": self.A0.copy(), "b0": self.b0.copy(), "samples": self.samples.arrays(),
            "pending": Samples.concat(self._pending, self.obs_shape).arrays(),
            "pending_episodes": self.pending_episodes, "episodes": self.episodes,
            "updates": self.updates, "absorbed": self.absorbed, "ignored": self.ignored,
            "converged": self.converged, "solved": self.solved,
        }  # fmt: skip

    def restore(self, state: dict) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not an LSPI state: format {state.get('format')!r}")
        K = self.features.n_features
        if np.shape(state["w"]) != (K,) or np.shape(state["samples"]["obs"])[1:] != self.obs_shape:
            raise ValueError(f"LSPI state does not fit {K} features and observations "
                             f"{self.obs_shape}")  # fmt: skip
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
        raise ValueError(f"lspi: task {task.name!r} has no linear feature set "
                         f"{config.features!r}; it has {sorted(task.linear_features)}")  # fmt: skip
    if not isinstance(action_space, gymnasium.spaces.Discrete) or (
        int(action_space.n) != features.n_actions
    ):
        raise ValueError(f"lspi: feature set {config.features!r} needs Discrete("
                         f"{features.n_actions}) actions, got {action_space}")  # fmt: skip
    prior = None
    if config.warm_start is not None:
        try:
            weights = decode_policy_file(Path(config.warm_start).read_bytes())
        except OSError as exc:
            raise ValueError(f"lspi: cannot read warm start {config.warm_start!r}: {exc}") from None
        prior = warm_start_lstd(weights.params, weights.meta, task, config.features)
    return LSPILearner(config, features, obs_space.shape or (), task.name, prior)
