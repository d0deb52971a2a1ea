"""A numpy MLP Q-function that acts from the weights :mod:`shared.algorithms.neural_q`
publishes, exploring exactly as the tabular Q policy does.

``meta`` (JSON-like)::

    {"family": "mlp_q", "obs_dim": 27, "obs_start": 9, "obs_stop": 27, "hidden_sizes": [64, 64],
     "activation": "relu", "n_actions": 3, "obs_scale": 1.0, "reward_scale": 0.01,
     "epsilon": 0.3, "temperature": 5.0}

``obs_stop`` may be None (the end of the observation). Other keys are allowed and ignored.

``params`` holds float32 arrays ``q/w0, q/b0, ..., q/wL, q/bL`` with ``w_i`` of shape
``(in, out)``, as in :mod:`shared.policies.mlp`. The net sees
``obs[obs_start:obs_stop] * obs_scale`` and outputs Q in *scaled* reward units (rewards times
``reward_scale``); :meth:`MlpQPolicy.q_values` divides by ``reward_scale``, so Q values and the
sigmoid rule's ``temperature`` are in the env's own reward units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from shared.policies.mlp import ACTIVATIONS, _forward, _layers, _positive_int
from shared.policies.q_table import explore


def _number(
    meta: Mapping[str, Any], key: str, low: float, high: float = math.inf, low_open: bool = False
) -> float:
    value = meta.get(key)
    if not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value):
        number = float(value)
        if (number > low if low_open else number >= low) and number <= high:
            return number
    bound = f"{'(' if low_open else '['}{low}, {high}]"
    raise ValueError(f"meta[{key!r}] must be a finite number in {bound}, got {value!r}")


def _index(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return value


class MlpQPolicy:
    """Q(obs, .) from a numpy MLP; greedy, or a random move / the sigmoid rule (``explore``)."""

    def __init__(
        self,
        obs_dim: int,
        obs_start: int,
        obs_stop: int,
        layers: list[tuple[np.ndarray, np.ndarray]],
        activation: str,
        obs_scale: float,
        reward_scale: float,
        epsilon: float,
        temperature: float,
    ) -> None:
        self.obs_dim, self.obs_start, self.obs_stop = obs_dim, obs_start, obs_stop
        self.n_actions = int(layers[-1][0].shape[1])
        self.activation = activation
        self.obs_scale, self.reward_scale = obs_scale, reward_scale
        self.epsilon, self.temperature = epsilon, temperature
        self._layers = layers

    @classmethod
    def from_weights(cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> MlpQPolicy:
        """Build the policy from published ``(params, meta)``; ``ValueError`` if they disagree."""
        if meta.get("family") != "mlp_q":
            raise ValueError(f"meta['family'] must be 'mlp_q', got {meta.get('family')!r}")
        obs_dim = _positive_int(meta.get("obs_dim"), "meta['obs_dim']")
        obs_start = _index(meta.get("obs_start"), "meta['obs_start']")
        raw_stop = meta.get("obs_stop")
        obs_stop = obs_dim if raw_stop is None else _index(raw_stop, "meta['obs_stop']")
        if not obs_start < obs_stop <= obs_dim:
            raise ValueError(
                f"meta: slice [{obs_start}:{obs_stop}] is empty or outside an "
                f"observation of {obs_dim}"
            )
        hidden = meta.get("hidden_sizes")
        if not isinstance(hidden, list | tuple):
            raise ValueError(f"meta['hidden_sizes'] must be a list of ints, got {hidden!r}")
        hidden_sizes = [_positive_int(h, "meta['hidden_sizes'][*]") for h in hidden]
        activation = meta.get("activation")
        if activation not in ACTIVATIONS:
            raise ValueError(f"meta['activation'] must be one of {ACTIVATIONS}, got {activation!r}")
        n_actions = _positive_int(meta.get("n_actions"), "meta['n_actions']")
        obs_scale = _number(meta, "obs_scale", 0.0, low_open=True)
        reward_scale = _number(meta, "reward_scale", 0.0, low_open=True)
        epsilon = _number(meta, "epsilon", 0.0, 1.0)
        temperature = _number(meta, "temperature", 0.0, low_open=True)

        sizes = [obs_stop - obs_start, *hidden_sizes, n_actions]
        layers = _layers(params, "q", sizes, required=True)
        expected = {f"q/{p}{i}" for i in range(len(layers)) for p in "wb"}
        unexpected = sorted(k for k in params if k.startswith("q/") and k not in expected)
        if unexpected:
            raise ValueError(f"params: unexpected Q-net arrays {unexpected}")
        if not all(np.all(np.isfinite(w)) and np.all(np.isfinite(b)) for w, b in layers):
            raise ValueError("params: the Q net holds NaN or inf")
        return cls(
            obs_dim,
            obs_start,
            obs_stop,
            layers,
            str(activation),
            obs_scale,
            reward_scale,
            epsilon,
            temperature,
        )

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q in reward units: float64 [n_actions] for one observation, [batch, n_actions] for
        a batch [batch, obs_dim]."""
        x = np.asarray(obs, dtype=np.float64)
        single = x.ndim <= 1
        if x.size == 0 or x.size % self.obs_dim or (not single and x.shape[-1] != self.obs_dim):
            raise ValueError(
                f"obs has shape {x.shape}, expected ({self.obs_dim},) or (batch, {self.obs_dim})"
            )
        x = x.reshape(-1, self.obs_dim)[:, self.obs_start : self.obs_stop] * self.obs_scale
        q = _forward(self._layers, x, self.activation) / self.reward_scale
        return q[0] if single else q

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[int, float]:
        q_row = self.q_values(np.asarray(obs).reshape(-1))
        if deterministic:
            return int(np.argmax(q_row)), 0.0
        return explore(q_row, self.epsilon, self.temperature, rng), 0.0
