"""A linear-Gaussian upper-level policy pi(theta | s) = N(a + A s, Sigma), as contextual REPS
learns it (the tetherball paper's Section IV-C): one draw of theta per episode, from its context.

Published by the ``reps`` learner: ``params = {"a": float64 [d_theta], "A": float64 [d_theta,
d_s], "Sigma": float64 [d_theta, d_theta]}`` (float64: Sigma from a few demonstrations is near
singular, and float32 rounding can make it indefinite) and ``meta = {"family": "linear_gaussian",
"context_dim", "theta_dim", ...}``, optionally with ``"action_low"``/``"action_high"`` (lists of
d_theta numbers) when the action space is bounded: :meth:`LinearGaussianPolicy.clip_action`
then clips what is sent to the env, while the unclipped draw (the one whose log-probability is
returned) is what the learner is sent. The context is the observation, flattened. Numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

_LOG_2PI = math.log(2.0 * math.pi)


class LinearGaussianPolicy:
    """theta ~ N(a + A s, Sigma); the mean a + A s when deterministic."""

    def __init__(
        self,
        a: np.ndarray,
        A: np.ndarray,
        Sigma: np.ndarray,
        low: np.ndarray | None = None,
        high: np.ndarray | None = None,
    ) -> None:
        self.a = np.asarray(a, np.float64)
        self.A = np.asarray(A, np.float64)
        self.Sigma = np.asarray(Sigma, np.float64)
        self.low, self.high = low, high
        check_linear_gaussian(self.a, self.A, self.Sigma)
        self._chol = np.linalg.cholesky(self.Sigma)  # once: every draw is a + A s + L z
        self._log_det = 2.0 * float(np.sum(np.log(np.diag(self._chol))))

    @property
    def theta_dim(self) -> int:
        return int(self.a.shape[0])

    @property
    def context_dim(self) -> int:
        return int(self.A.shape[1])

    @classmethod
    def from_weights(
        cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any]
    ) -> LinearGaussianPolicy:
        """Build the policy from published ``(params, meta)``; ``ValueError`` if they are off."""
        missing = [key for key in ("a", "A", "Sigma") if key not in params]
        if missing:
            raise ValueError(f"linear_gaussian params need 'a', 'A' and 'Sigma'; missing {missing}")
        a, A, Sigma = (np.asarray(params[key], np.float64) for key in ("a", "A", "Sigma"))
        check_linear_gaussian(a, A, Sigma)
        for key, size in (("theta_dim", a.shape[0]), ("context_dim", A.shape[1])):
            if key in meta and meta[key] != size:
                raise ValueError(
                    f"linear_gaussian meta[{key!r}] is {meta[key]!r}, the params say {size}"
                )
        low = _bound(meta.get("action_low"), a.shape[0], "action_low")
        high = _bound(meta.get("action_high"), a.shape[0], "action_high")
        if (low is None) != (high is None) or (low is not None and np.any(low > high)):
            raise ValueError(
                "linear_gaussian meta: action_low/action_high must come together, low <= high"
            )
        return cls(a, A, Sigma, low, high)

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """a + A s, float64 [d_theta]."""
        s = np.asarray(obs, np.float64).reshape(-1)
        if s.shape != (self.context_dim,):
            raise ValueError(f"context has {s.size} entries, the policy takes {self.context_dim}")
        return self.a + self.A @ s

    def log_prob(self, obs: np.ndarray, theta: np.ndarray) -> float:
        """log N(theta; a + A s, Sigma)."""
        z = np.linalg.solve(self._chol, np.asarray(theta, np.float64) - self.mean(obs))
        return float(-0.5 * (z @ z + self._log_det + self.theta_dim * _LOG_2PI))

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, float]:
        """(theta float32 [d_theta], its log-probability); the mean when deterministic."""
        mean = self.mean(obs)
        theta = mean if deterministic else mean + self._chol @ rng.standard_normal(self.theta_dim)
        theta32 = theta.astype(np.float32)
        # logp of the float32 theta actually sent, so that the learner could recompute it.
        return theta32, self.log_prob(obs, theta32)

    def clip_action(self, action: np.ndarray) -> np.ndarray:
        """The draw clipped to the action space's bounds (what the env is sent), if bounded."""
        if self.low is None or self.high is None:
            return np.asarray(action, np.float32)
        return np.clip(np.asarray(action), self.low, self.high).astype(np.float32)


def check_linear_gaussian(a: np.ndarray, A: np.ndarray, Sigma: np.ndarray) -> None:
    """``ValueError`` unless a [d], A [d, d_s], Sigma [d, d] are finite and Sigma is symmetric
    positive definite."""
    if a.ndim != 1 or a.shape[0] == 0:
        raise ValueError(f"linear_gaussian a must be a non-empty vector, got shape {a.shape}")
    d = a.shape[0]
    if A.ndim != 2 or A.shape[0] != d:
        raise ValueError(f"linear_gaussian A has shape {A.shape}, expected ({d}, context_dim)")
    if Sigma.shape != (d, d):
        raise ValueError(f"linear_gaussian Sigma has shape {Sigma.shape}, expected ({d}, {d})")
    for name, arr in (("a", a), ("A", A), ("Sigma", Sigma)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"linear_gaussian {name} holds NaN or inf")
    if not np.allclose(Sigma, Sigma.T, rtol=1e-5, atol=1e-8 * float(np.max(np.abs(Sigma)))):
        raise ValueError("linear_gaussian Sigma is not symmetric")
    try:
        np.linalg.cholesky(Sigma)
    except np.linalg.LinAlgError:
        raise ValueError("linear_gaussian Sigma is not positive definite") from None


def _bound(value: Any, size: int, name: str) -> np.ndarray | None:
    if value is None:
        return None
    if not isinstance(value, list | tuple) or len(value) != size:
        raise ValueError(f"linear_gaussian meta[{name!r}] must be a list of {size} numbers")
    bound = np.asarray(value, np.float64)
    if not np.all(np.isfinite(bound)):
        raise ValueError(f"linear_gaussian meta[{name!r}] must be finite")
    return bound
