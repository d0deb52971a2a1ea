"""LSTD-Q and the LSPI loop over raw samples (Lagoudakis & Parr 2003): the maths of
:mod:`shared.algorithms.lspi`, whose docstring gives the equations and the two modes."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from shared.tasks.base import TaskSpec

CHUNK = 4096  # rows per feature evaluation: bounds memory at CHUNK * n_actions * K floats

Phi = Callable[[np.ndarray], np.ndarray]  # obs [n, ...] -> float64 [n, n_actions, K]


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
        return cls(
            obs,
            np.zeros(0, np.int64),
            np.zeros(0),
            obs.copy(),
            np.zeros(0, bool),
            np.zeros(0, bool),
        )

    @classmethod
    def concat(cls, parts: Sequence[Samples], obs_shape: Sequence[int]) -> Samples:
        if not parts:
            return cls.empty(obs_shape)
        return cls(
            *(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls))
        )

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


def start_statistics(
    K: int, A0: np.ndarray | None, b0: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    A = np.zeros((K, K)) if A0 is None else np.array(A0, np.float64)
    b = np.zeros(K) if b0 is None else np.array(b0, np.float64)
    return A, b


def lstdq(
    phi_sa: np.ndarray,
    phi_next: np.ndarray,
    reward: np.ndarray,
    ended: np.ndarray,
    gamma: float,
    ridge: float,
    A0: np.ndarray | None = None,
    b0: np.ndarray | None = None,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LSTD-Q from features already evaluated: phi_sa [n, K], phi_next = phi(s', pi(s')) [n, K].
    A = A0 + sum phi (phi - gamma phi')^T, b = b0 + sum phi r; returns (w, A, b)."""
    A, b = start_statistics(phi_sa.shape[1], A0, b0)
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
    samples: Samples,
    phi: Phi,
    w: np.ndarray,
    gamma: float,
    A0: np.ndarray | None = None,
    b0: np.ndarray | None = None,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """A and b of the greedy policy of ``w`` over ``samples``, features evaluated chunk by chunk."""
    A, b = start_statistics(len(w), A0, b0)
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
    samples: Samples,
    phi: Phi,
    w: np.ndarray,
    gamma: float,
    ridge: float,
    tolerance: float,
    max_iterations: int,
    A0: np.ndarray | None = None,
    b0: np.ndarray | None = None,
    chunk: int = CHUNK,
) -> LSPIResult:
    """LSPI (L&P 2003): evaluate the greedy policy of ``w`` by LSTD-Q, make it the policy,
    repeat until ||w_new - w_old|| < tolerance or ``max_iterations`` rounds. A0, b0 (a warm
    start's statistics) are added to every round's A and b."""
    A, b = start_statistics(len(w), A0, b0)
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
        raise ValueError(
            f"warm start: feature set {source_name!r} does not embed in {features!r}"
            " (needs the same blocks, each smaller)"
        )
    k = source.n_features
    if A.shape != (k, k) or b.shape != (k,):
        raise ValueError(f"warm start: lstd/A {A.shape}, lstd/b {b.shape} do not fit {k} features")
    if source_name == features:
        return A, b
    return embed_lstd(A, b, target.n_blocks, source.block_size, target.block_size)
