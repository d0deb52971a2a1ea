"""A linear Q-function over a task's features, and the epsilon-greedy policy that acts from it.

Published by the ``lspi`` learner: ``params = {"w": float32 [K], "lstd/A": float32 [K, K],
"lstd/b": float32 [K]}`` (A and b are the LSTD-Q statistics w solves, carried so that a later
job can start from them) and ``meta = {"family": "linear_q", "task", "features", "n_actions",
"n_features", "epsilon", ...}``. Q(s, a) = phi(s, a) . w with phi the task's feature set
``meta["features"]`` (``TaskSpec.linear_features``); numpy only, so any actor can load it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np


class LinearQPolicy:
    """Greedy in Q = phi . w when deterministic; otherwise a uniformly random action with
    probability ``epsilon``, else greedy (ties go to the lowest action, as in the learner)."""

    def __init__(
        self,
        w: np.ndarray,
        phi: Callable[[np.ndarray], np.ndarray],
        n_actions: int,
        epsilon: float,
    ) -> None:
        self.w, self.phi = np.asarray(w, np.float64), phi
        self.n_actions, self.epsilon = int(n_actions), float(epsilon)

    @classmethod
    def from_weights(
        cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any]
    ) -> LinearQPolicy:
        from shared.tasks import get_task  # the task says how an observation becomes features

        task = get_task(str(meta.get("task")))
        name = str(meta.get("features"))
        features = task.linear_features.get(name)
        if features is None:
            raise ValueError(
                f"task {task.name!r} has no linear feature set {name!r}; it has "
                f"{sorted(task.linear_features)}"
            )
        if "w" not in params:
            raise ValueError("linear_q params need 'w'")
        w = np.asarray(params["w"], np.float64)
        if w.shape != (features.n_features,):
            raise ValueError(
                f"linear_q w has shape {w.shape}, feature set {name!r} of task "
                f"{task.name!r} has {features.n_features} features"
            )
        if not np.all(np.isfinite(w)):
            raise ValueError("linear_q w holds NaN or inf")
        return cls(w, features.phi, features.n_actions, float(meta.get("epsilon", 0.0)))

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q(obs, .) as float64 [n_actions]."""
        return np.asarray(self.phi(np.asarray(obs)[None])[0] @ self.w, np.float64)

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[int, float]:
        if not deterministic and rng.random() < self.epsilon:
            return int(rng.integers(self.n_actions)), 0.0
        return int(np.argmax(self.q_values(obs))), 0.0
