"""A numpy MLP policy that acts from the weights a learner publishes.

Actors and the evaluator use it so that they need neither torch nor the learner's code. The
learner publishes ``(params, meta)``; :meth:`MlpPolicy.from_weights` checks them and builds the
policy.

``meta`` (JSON-like) holds at least::

    {"family": "mlp", "obs_dim": 4, "action": {"kind": "discrete", "n": 2},
     "hidden_sizes": [64, 64], "activation": "tanh", "obs_norm": False, "obs_clip": 10.0}

with ``"action": {"kind": "box", "dim": d, "low": [...], "high": [...]}`` for continuous actions
and an optional ``"obs_norm_eps"`` (default 1e-8). Other keys are allowed and ignored.

``params`` holds float32 arrays. Layer ``i`` computes ``x @ w_i + b_i``, so ``w_i`` has shape
``(in, out)`` (the transpose of a ``torch.nn.Linear`` weight):

- ``pi/w0, pi/b0, ..., pi/wL, pi/bL``: the actor net, ``L = len(hidden_sizes)``; the last layer
  gives the logits (discrete) or the Gaussian mean (box);
- ``pi/log_std``: the state-independent Gaussian log standard deviation (box only);
- ``obs_norm/mean``, ``obs_norm/var``: observation statistics (only when ``obs_norm``); the net
  sees ``clip((obs - mean) / sqrt(var + eps), -obs_clip, obs_clip)``;
- ``vf/w0, vf/b0, ...``: an optional value net (same input, scalar output), used by :meth:`value`.

Keys under any other prefix are ignored, so a learner may publish more than a policy needs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

ACTIVATIONS = ("tanh", "relu")
DEFAULT_OBS_NORM_EPS = 1e-8
_LOG_2PI = math.log(2.0 * math.pi)


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """Log-softmax over the last axis, shifted by the max so that large logits do not overflow."""
    shifted = logits - np.max(logits, axis=-1, keepdims=True)
    return shifted - np.log(np.sum(np.exp(shifted), axis=-1, keepdims=True))


def gaussian_log_prob(action: np.ndarray, mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (action - mean) * np.exp(-log_std)
    return np.sum(-0.5 * z * z - log_std - 0.5 * _LOG_2PI, axis=-1)


def _activate(x: np.ndarray, activation: str) -> np.ndarray:
    return np.tanh(x) if activation == "tanh" else np.maximum(x, 0.0)


def _forward(
    layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray, activation: str
) -> np.ndarray:
    """An MLP: activation after every layer but the last."""
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = _activate(x, activation)
    return x


@dataclass(frozen=True)
class ActionSpec:
    """The action space a policy acts in, as described by ``meta["action"]``."""

    kind: str  # "discrete" or "box"
    size: int  # number of actions (discrete) or action dimensions (box)
    low: np.ndarray | None = None  # float64 [size], box only
    high: np.ndarray | None = None  # float64 [size], box only

    @classmethod
    def from_meta(cls, action: Any) -> ActionSpec:
        if not isinstance(action, Mapping):
            raise ValueError(f"meta['action'] must be a dict, got {type(action).__name__}")
        kind = action.get("kind")
        if kind == "discrete":
            n = _positive_int(action.get("n"), "meta['action']['n']")
            return cls(kind="discrete", size=n)
        if kind == "box":
            dim = _positive_int(action.get("dim"), "meta['action']['dim']")
            low = _float_vector(action.get("low"), dim, "meta['action']['low']")
            high = _float_vector(action.get("high"), dim, "meta['action']['high']")
            if np.any(low > high):
                raise ValueError("meta['action']: low exceeds high")
            return cls(kind="box", size=dim, low=low, high=high)
        raise ValueError(f"meta['action']['kind'] must be 'discrete' or 'box', got {kind!r}")


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def _float_vector(value: Any, size: int, name: str) -> np.ndarray:
    if not isinstance(value, list | tuple) or len(value) != size:
        raise ValueError(f"{name} must be a list of {size} numbers, got {value!r}")
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of {size} numbers, got {value!r}") from None


def _layers(
    params: Mapping[str, np.ndarray], prefix: str, sizes: list[int], required: bool
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Collect ``{prefix}/w{i}, {prefix}/b{i}`` for layer sizes ``sizes[0] -> ... -> sizes[-1]``.

    ``sizes[-1]`` may be -1 to infer the hidden sizes from the arrays (used for the value net).
    """
    names = {k for k in params if k.startswith(prefix + "/")}
    layers: list[tuple[np.ndarray, np.ndarray]] = []
    i = 0
    fan_in = sizes[0]
    while True:
        w_key, b_key = f"{prefix}/w{i}", f"{prefix}/b{i}"
        if w_key not in params:
            break
        if b_key not in params:
            raise ValueError(f"params: {w_key} present but {b_key} missing")
        w = np.asarray(params[w_key], dtype=np.float64)
        b = np.asarray(params[b_key], dtype=np.float64)
        if w.ndim != 2 or w.shape[0] != fan_in:
            raise ValueError(f"params: {w_key} has shape {w.shape}, expected ({fan_in}, *)")
        if b.shape != (w.shape[1],):
            raise ValueError(f"params: {b_key} has shape {b.shape}, expected ({w.shape[1]},)")
        layers.append((w, b))
        names -= {w_key, b_key}
        fan_in = w.shape[1]
        i += 1
    if not layers:
        if required:
            raise ValueError(f"params: {prefix}/w0 missing")
        return layers
    if sizes[-1] == -1:
        expected = [sizes[0], *[w.shape[1] for w, _ in layers[:-1]], 1]
    else:
        expected = sizes
    got = [sizes[0], *[w.shape[1] for w, _ in layers]]
    if got != expected:
        raise ValueError(f"params: {prefix} net has layer sizes {got}, expected {expected}")
    return layers


class MlpPolicy:
    """A stochastic MLP policy: softmax over logits (discrete) or a diagonal Gaussian (box).

    For box actions the sampled action is returned *unclipped*, and its log-probability is that
    of the unclipped sample, which is what the learner's importance ratio needs. Clip with
    :meth:`clip_action` (or let the env clip) before stepping the env, and send the unclipped
    action to the learner.
    """

    def __init__(
        self,
        obs_dim: int,
        action: ActionSpec,
        activation: str,
        pi_layers: list[tuple[np.ndarray, np.ndarray]],
        log_std: np.ndarray | None,
        obs_mean: np.ndarray | None,
        obs_var: np.ndarray | None,
        obs_clip: float,
        obs_norm_eps: float,
        vf_layers: list[tuple[np.ndarray, np.ndarray]],
    ) -> None:
        self.obs_dim = obs_dim
        self.action = action
        self.activation = activation
        self._pi = pi_layers
        self._log_std = log_std
        self._obs_mean = obs_mean
        self._obs_std = None if obs_var is None else np.sqrt(obs_var + obs_norm_eps)
        self._obs_clip = obs_clip
        self._vf = vf_layers

    @classmethod
    def from_weights(cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> MlpPolicy:
        """Build a policy from published ``(params, meta)``; ``ValueError`` if they disagree."""
        if meta.get("family") != "mlp":
            raise ValueError(f"meta['family'] must be 'mlp', got {meta.get('family')!r}")
        obs_dim = _positive_int(meta.get("obs_dim"), "meta['obs_dim']")
        action = ActionSpec.from_meta(meta.get("action"))
        hidden = meta.get("hidden_sizes")
        if not isinstance(hidden, list | tuple):
            raise ValueError(f"meta['hidden_sizes'] must be a list of ints, got {hidden!r}")
        hidden_sizes = [_positive_int(h, "meta['hidden_sizes'][*]") for h in hidden]
        activation = meta.get("activation")
        if activation not in ACTIVATIONS:
            raise ValueError(f"meta['activation'] must be one of {ACTIVATIONS}, got {activation!r}")
        obs_norm = meta.get("obs_norm")
        if not isinstance(obs_norm, bool):
            raise ValueError(f"meta['obs_norm'] must be a bool, got {obs_norm!r}")
        obs_clip = meta.get("obs_clip")
        if isinstance(obs_clip, bool) or not isinstance(obs_clip, int | float) or obs_clip <= 0:
            raise ValueError(f"meta['obs_clip'] must be a positive number, got {obs_clip!r}")
        eps = meta.get("obs_norm_eps", DEFAULT_OBS_NORM_EPS)
        if isinstance(eps, bool) or not isinstance(eps, int | float) or eps < 0:
            raise ValueError(f"meta['obs_norm_eps'] must be a number >= 0, got {eps!r}")

        pi_layers = _layers(params, "pi", [obs_dim, *hidden_sizes, action.size], required=True)
        expected_pi = {f"pi/{p}{i}" for i in range(len(pi_layers)) for p in "wb"}
        log_std = None
        if action.kind == "box":
            if "pi/log_std" not in params:
                raise ValueError("params: pi/log_std missing (required for box actions)")
            log_std = np.asarray(params["pi/log_std"], dtype=np.float64)
            if log_std.shape != (action.size,):
                raise ValueError(
                    f"params: pi/log_std has shape {log_std.shape}, expected ({action.size},)"
                )
            expected_pi.add("pi/log_std")
        unexpected = sorted(k for k in params if k.startswith("pi/") and k not in expected_pi)
        if unexpected:
            raise ValueError(f"params: unexpected actor arrays {unexpected}")

        obs_mean = obs_var = None
        norm_keys = sorted(k for k in params if k.startswith("obs_norm/"))
        if obs_norm:
            if norm_keys != ["obs_norm/mean", "obs_norm/var"]:
                raise ValueError(
                    "params: obs_norm needs exactly obs_norm/mean and obs_norm/var, "
                    f"got {norm_keys}"
                )
            obs_mean = np.asarray(params["obs_norm/mean"], dtype=np.float64)
            obs_var = np.asarray(params["obs_norm/var"], dtype=np.float64)
            for name, arr in (("mean", obs_mean), ("var", obs_var)):
                if arr.shape != (obs_dim,):
                    raise ValueError(
                        f"params: obs_norm/{name} has shape {arr.shape}, expected ({obs_dim},)"
                    )
            if np.any(obs_var < 0) or not np.all(np.isfinite(obs_var)):
                raise ValueError("params: obs_norm/var must be finite and >= 0")
        elif norm_keys:
            raise ValueError(f"params: {norm_keys} given but meta['obs_norm'] is false")

        vf_layers = _layers(params, "vf", [obs_dim, -1], required=False)
        return cls(
            obs_dim=obs_dim,
            action=action,
            activation=activation,
            pi_layers=pi_layers,
            log_std=log_std,
            obs_mean=obs_mean,
            obs_var=obs_var,
            obs_clip=float(obs_clip),
            obs_norm_eps=float(eps),
            vf_layers=vf_layers,
        )

    # -- forward passes ---------------------------------------------------------------------

    def _features(self, obs_batch: np.ndarray) -> np.ndarray:
        x = np.asarray(obs_batch, dtype=np.float64)
        if x.ndim < 2 or int(np.prod(x.shape[1:])) != self.obs_dim:
            raise ValueError(f"obs batch has shape {x.shape}, expected (batch, {self.obs_dim})")
        x = x.reshape(x.shape[0], self.obs_dim)
        if self._obs_mean is not None and self._obs_std is not None:
            x = np.clip((x - self._obs_mean) / self._obs_std, -self._obs_clip, self._obs_clip)
        return x

    def distribution_params(self, obs_batch: np.ndarray) -> np.ndarray:
        """The actor net's output for a batch: logits (discrete) or the Gaussian mean (box)."""
        return _forward(self._pi, self._features(obs_batch), self.activation)

    def log_prob(self, obs_batch: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Log-probabilities (float64 [batch]) of ``actions`` taken at ``obs_batch``."""
        out = self.distribution_params(obs_batch)
        if self.action.kind == "discrete":
            idx = np.asarray(actions, dtype=np.int64).reshape(-1)
            return log_softmax(out)[np.arange(out.shape[0]), idx]
        assert self._log_std is not None
        act = np.asarray(actions, dtype=np.float64).reshape(out.shape)
        return gaussian_log_prob(act, out, self._log_std)

    def value(self, obs: np.ndarray) -> float:
        """The value net's estimate for one observation; ``ValueError`` if none was published."""
        if not self._vf:
            raise ValueError("these weights carry no value net (vf/*)")
        return float(
            _forward(self._vf, self._features(np.asarray(obs)[None]), self.activation)[0, 0]
        )

    # -- acting -----------------------------------------------------------------------------

    def select_actions(
        self, obs_batch: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Act on a batch: ``(actions, logps)``.

        ``actions`` is int64 [batch] (discrete) or float32 [batch, dim] (box, unclipped);
        ``logps`` is float64 [batch]. ``deterministic`` takes the argmax / the mean.
        """
        out = self.distribution_params(obs_batch)
        batch = out.shape[0]
        if self.action.kind == "discrete":
            logp_all = log_softmax(out)
            if deterministic:
                idx = np.argmax(out, axis=-1)
            else:
                # Inverse-CDF sampling: one uniform per row, vectorised over the batch.
                cdf = np.cumsum(np.exp(logp_all), axis=-1)
                u = rng.random(batch) * cdf[:, -1]
                idx = np.minimum(np.sum(cdf <= u[:, None], axis=-1), self.action.size - 1)
            return idx.astype(np.int64), logp_all[np.arange(batch), idx]
        assert self._log_std is not None
        if deterministic:
            act = out
        else:
            act = out + np.exp(self._log_std) * rng.standard_normal(out.shape)
        act32 = act.astype(np.float32)
        # logp of the float32 action actually sent, so that the learner recomputes the same value.
        return act32, gaussian_log_prob(act32.astype(np.float64), out, self._log_std)

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[int | np.ndarray, float]:
        """Act on one observation: ``(action, logp)``; an int (discrete) or float32 [dim] (box)."""
        obs = np.asarray(obs)
        if obs.size != self.obs_dim:
            raise ValueError(f"obs has shape {obs.shape}, expected ({self.obs_dim},)")
        actions, logps = self.select_actions(obs.reshape(1, self.obs_dim), rng, deterministic)
        if self.action.kind == "discrete":
            return int(actions[0]), float(logps[0])
        return actions[0], float(logps[0])

    def clip_action(self, action: int | np.ndarray) -> int | np.ndarray:
        """Clip a box action to the space's bounds (what to send to the env); discrete as is."""
        if self.action.kind == "discrete":
            return action
        assert self.action.low is not None and self.action.high is not None
        clipped = np.clip(np.asarray(action), self.action.low, self.action.high)
        return clipped.astype(np.float32)
