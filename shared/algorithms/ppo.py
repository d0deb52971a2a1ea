"""Proximal Policy Optimisation with the clipped surrogate (Schulman et al. 2017, arXiv:1707.06347).

Read top to bottom: the config; the pure maths (GAE, observation statistics, the PPO loss); the
networks; then :class:`PPO`, the learner-facing shell that buffers transition batches, runs an
update over them and publishes its actor in the :mod:`shared.policies.mlp` format.

Experience arrives as transition batches from several actors, interleaved. Each actor's rows are
put back into stream order before GAE, and termination and truncation are kept apart: a
terminated step does not bootstrap, a truncated one (time limit, end of a batch) bootstraps from
``V(next_obs)``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import gymnasium
import numpy as np
import torch
from pydantic import ConfigDict, Field, model_validator
from pydantic.dataclasses import dataclass
from torch import nn

from shared.algorithms.base import LearnerSpec, Params
from shared.algorithms.nets import ActorCritic
from shared.algorithms.ppo_math import (
    OBS_NORM_EPS,
    Minibatch,
    ObsStats,
    compute_gae,
    explained_variance,
    normalize_obs,
    ppo_loss,
    stream_order,
    update_obs_stats,
)
from shared.algorithms.ppo_numpy import NumpyPPOStep
from shared.bus.messages import TransitionBatch

STATE_FORMAT = "zenrl.ppo/1"


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class PPOConfig:
    """PPO settings; one ``[algorithm]`` TOML table. Defaults learn CartPole-v1 with 2 actors."""

    n_steps: Annotated[int, Field(gt=0)] = 1024
    """Transitions per update, summed over all actors."""
    batch_size: Annotated[int, Field(gt=0)] = 256
    """Minibatch size; each epoch splits the buffer into ``buffered // batch_size`` minibatches."""
    n_epochs: Annotated[int, Field(gt=0)] = 10
    """Passes over the buffer per update."""
    learning_rate: Annotated[float, Field(gt=0)] = 1e-3
    """Adam step size (at the start, when annealed)."""
    anneal_lr: bool = False
    """Decay the step size linearly to 0 over ``total_steps`` trained transitions."""
    total_steps: Annotated[int, Field(gt=0)] | None = None
    """Transitions the run is expected to train on; required by ``anneal_lr``."""
    gamma: Annotated[float, Field(gt=0, le=1)] = 0.98
    """Discount factor."""
    gae_lambda: Annotated[float, Field(ge=0, le=1)] = 0.8
    """GAE lambda: 0 is one-step TD, 1 is Monte Carlo."""
    clip_range: Annotated[float, Field(gt=0)] = 0.2
    """Surrogate clipping: the ratio is clipped to ``[1 - clip_range, 1 + clip_range]``."""
    clip_range_vf: Annotated[float, Field(gt=0)] | None = None
    """Clip the new value to ``old value +- clip_range_vf`` in the value loss; None: no clipping."""
    norm_adv: bool = True
    """Normalise advantages to zero mean, unit variance within each minibatch."""
    ent_coef: Annotated[float, Field(ge=0)] = 0.0
    """Weight of the entropy bonus."""
    vf_coef: Annotated[float, Field(ge=0)] = 0.5
    """Weight of the value loss."""
    max_grad_norm: Annotated[float, Field(gt=0)] = 0.5
    """Clip the global gradient norm to this."""
    hidden_sizes: tuple[Annotated[int, Field(gt=0)], ...] = (64, 64)
    """Hidden layer widths, shared by the (separate) actor and critic MLPs."""
    activation: Literal["tanh", "relu"] = "tanh"
    """Hidden-layer nonlinearity."""
    normalize_obs: bool = False
    """Standardise observations with running statistics of the ingested data."""
    obs_clip: Annotated[float, Field(gt=0)] = 10.0
    """Clip standardised observations to ``+-obs_clip``."""
    target_kl: Annotated[float, Field(gt=0)] | None = None
    """Stop the update early once a minibatch's approximate KL exceeds this; None: never."""
    seed: Annotated[int, Field(ge=0)] = 0
    """Seeds the network initialisation and the minibatch shuffling."""
    backend: Literal["torch", "numpy"] = "torch"
    """Who takes the gradient steps: torch autograd, or the same loss, gradient and Adam in
    numpy on the torch model's memory (:mod:`shared.algorithms.ppo_numpy`; Discrete actions
    only), several times faster for small networks. Weights and checkpoints are the same."""

    @model_validator(mode="after")
    def _check(self) -> PPOConfig:
        if self.batch_size > self.n_steps:
            raise ValueError(
                f"batch_size ({self.batch_size}) must not exceed n_steps ({self.n_steps})"
            )
        if self.anneal_lr and self.total_steps is None:
            raise ValueError("anneal_lr needs total_steps")
        return self


# -- the learner-facing shell ------------------------------------------------------------------

_NETWORK_FIELDS = ("hidden_sizes", "activation", "normalize_obs")


class PPO:
    """Buffers on-policy transitions, updates with PPO, serves its actor as MLP weights."""

    name = "ppo"

    def __init__(
        self,
        config: PPOConfig,
        obs_space: gymnasium.Space,
        action_space: gymnasium.Space,
    ) -> None:
        if not isinstance(obs_space, gymnasium.spaces.Box):
            raise ValueError(f"PPO needs a Box observation space, got {obs_space}")
        self.config = config
        self.obs_shape = tuple(obs_space.shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        if isinstance(action_space, gymnasium.spaces.Discrete):
            if int(action_space.start) != 0:
                raise ValueError(f"Discrete action spaces must start at 0, got {action_space}")
            self.discrete, self.action_size = True, int(action_space.n)
        elif isinstance(action_space, gymnasium.spaces.Box) and len(action_space.shape) == 1:
            self.discrete, self.action_size = False, int(action_space.shape[0])
        else:
            raise ValueError(f"PPO supports Discrete and 1-D Box actions, got {action_space}")
        self.action_space = action_space

        self._generator = torch.Generator().manual_seed(config.seed)
        self._np_rng = np.random.default_rng(config.seed)
        self.model = ActorCritic(
            self.obs_dim,
            self.action_size,
            self.discrete,
            config.hidden_sizes,
            config.activation,
            self._generator,
        )
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=config.learning_rate, eps=1e-5
        )
        self._numpy_step = (
            NumpyPPOStep(self.model, self.optimizer, config.activation)
            if config.backend == "numpy"
            else None
        )
        self.obs_stats = ObsStats.initial(self.obs_dim)
        self.updates = 0
        self.steps_trained = 0
        self._buffer: list[dict[str, np.ndarray]] = []
        self._stream_ids: dict[str, int] = {}

    # -- ingesting --------------------------------------------------------------------------

    @property
    def spec(self) -> LearnerSpec:
        # On-policy, paced in rows: each update takes n_steps rows played by one version.
        return LearnerSpec(
            name=self.name,
            on_policy=True,
            pacing="rows",
            per_version=self.config.n_steps,
            extras=("logp",),
        )

    def observe(self, batch: TransitionBatch) -> int:
        """Buffer one checked batch (:class:`~shared.algorithms.feed.BatchCheck`); its rows."""
        n = len(batch)
        if n == 0:
            return 0
        rows = {
            "obs": batch.obs.reshape(n, self.obs_dim).astype(np.float32, copy=False),
            "next_obs": batch.next_obs.reshape(n, self.obs_dim).astype(np.float32, copy=False),
            "action": batch.action.astype(np.int64 if self.discrete else np.float32),
            "reward": batch.reward.astype(np.float32),
            "terminated": batch.terminated.astype(np.bool_),
            "truncated": batch.truncated.astype(np.bool_),
            "episode_id": batch.episode_id.astype(np.int64),
            "step_index": batch.step_index.astype(np.int64),
            "old_logp": np.asarray(batch.extras["logp"]).astype(np.float32),
        }
        stream = self._stream_ids.setdefault(str(batch.run_id), len(self._stream_ids))
        rows["stream"] = np.full(n, stream, dtype=np.int64)
        self._buffer.append(rows)
        return n

    def buffered(self) -> int:
        return sum(len(rows["reward"]) for rows in self._buffer)

    def ready(self) -> bool:
        return self.buffered() >= self.config.n_steps

    # -- updating ---------------------------------------------------------------------------

    def _net_input(self, obs: np.ndarray) -> torch.Tensor:
        if self.config.normalize_obs:
            obs = normalize_obs(self.obs_stats, obs, self.config.obs_clip)
        return torch.as_tensor(obs, dtype=torch.float32)

    def _targets(
        self,
        data: dict[str, np.ndarray],
        obs: torch.Tensor,
        values: np.ndarray,
        next_values: np.ndarray,
        chain_cut: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """``(advantages, value targets, metrics)`` for the ordered rows: GAE, on-policy (the
        asynchronous learner, :class:`~shared.algorithms.appo.APPO`, uses V-trace, and may set
        ``data["old_logp"]``, the surrogate ratio's denominator)."""
        advantages, value_targets = compute_gae(
            data["reward"],
            values,
            next_values,
            data["terminated"],
            chain_cut,
            self.config.gamma,
            self.config.gae_lambda,
        )
        return advantages, value_targets, {}

    def _minibatches(self, rows: int) -> int:
        """Minibatches per epoch: rows of ``batch_size`` each."""
        return max(1, rows // self.config.batch_size)

    def update(self) -> dict[str, float]:
        """One PPO update over everything buffered; clears the buffer."""
        if not self._buffer:
            raise RuntimeError("update() with an empty buffer")
        config = self.config
        data = {k: np.concatenate([rows[k] for rows in self._buffer]) for k in self._buffer[0]}
        order, chain_cut = stream_order(data["stream"], data["episode_id"], data["step_index"])
        data = {k: v[order] for k, v in data.items()}
        chain_cut |= data["truncated"]
        n = len(order)

        # The statistics the behaviour policy acted with; they take in this data afterwards.
        obs, next_obs = self._net_input(data["obs"]), self._net_input(data["next_obs"])
        with torch.no_grad():
            values = self.model.value(obs).numpy()
            next_values = self.model.value(next_obs).numpy()
        advantages, value_targets, target_metrics = self._targets(
            data, obs, values, next_values, chain_cut
        )

        learning_rate = config.learning_rate
        if config.anneal_lr:
            assert config.total_steps is not None
            learning_rate *= max(0.0, 1.0 - self.steps_trained / config.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate

        action = torch.as_tensor(data["action"])
        old_logp = torch.as_tensor(data["old_logp"])
        old_value = torch.as_tensor(values, dtype=torch.float32)
        advantage = torch.as_tensor(advantages, dtype=torch.float32)
        value_target = torch.as_tensor(value_targets, dtype=torch.float32)
        n_minibatches = self._minibatches(n)
        sums: dict[str, float] = {}
        steps = 0
        stop = False
        tensors = (obs, action, old_logp, old_value, advantage, value_target)
        arrays = tuple(t.numpy() for t in tensors)  # the numpy backend's columns (no copy)
        for _ in range(config.n_epochs):
            for idx in np.array_split(self._np_rng.permutation(n), n_minibatches):
                stats, stepped = self._gradient_step(idx, tensors, arrays)
                if not stepped:
                    stop = True
                    break
                for key, value in stats.items():
                    sums[key] = sums.get(key, 0.0) + value
                steps += 1
            if stop:
                break

        if config.normalize_obs:
            self.obs_stats = update_obs_stats(self.obs_stats, data["obs"])
        self._buffer.clear()
        self._stream_ids.clear()
        self.updates += 1
        self.steps_trained += n
        metrics = {key: total / max(steps, 1) for key, total in sums.items()}
        if steps == 0:  # stopped before the first step: report the losses as they stand
            metrics.update({key: float(value) for key, value in stats.items()})
        metrics.update(target_metrics)
        metrics["losses/explained_variance"] = explained_variance(values, value_targets)
        metrics["charts/learning_rate"] = learning_rate
        metrics["charts/update_rows"] = float(n)
        metrics["charts/gradient_steps"] = float(steps)
        return metrics

    def _gradient_step(
        self,
        idx: np.ndarray,
        tensors: tuple[torch.Tensor, ...],
        arrays: tuple[np.ndarray, ...],
    ) -> tuple[dict[str, float], bool]:
        """One minibatch's diagnostics, and whether it stepped (not if ``target_kl`` stops it
        first), with torch autograd or the numpy backend."""
        config = self.config
        if self._numpy_step is not None:
            stats = self._numpy_step.forward_backward(*(a[idx] for a in arrays), config=config)
        else:
            mb_idx = torch.as_tensor(idx)
            loss, torch_stats = ppo_loss(
                self.model, Minibatch(*(t[mb_idx] for t in tensors)), config
            )
            stats = {key: float(value) for key, value in torch_stats.items()}
        if config.target_kl is not None and stats["losses/approx_kl"] > config.target_kl:
            return stats, False
        if self._numpy_step is not None:
            self._numpy_step.apply(config.max_grad_norm)
        else:
            self.optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.model.parameters(), config.max_grad_norm)
            self.optimizer.step()
        return stats, True

    # -- serving ----------------------------------------------------------------------------

    def variables(self) -> tuple[Params, dict[str, Any]]:
        """The actor (and critic) as ``(params, meta)`` for :class:`MlpPolicy`."""
        params: dict[str, np.ndarray] = {}
        for prefix, net in (("pi", self.model.actor), ("vf", self.model.critic)):
            linears = [m for m in net if isinstance(m, nn.Linear)]
            for i, linear in enumerate(linears):
                params[f"{prefix}/w{i}"] = linear.weight.detach().numpy().T.astype(np.float32)
                params[f"{prefix}/b{i}"] = linear.bias.detach().numpy().astype(np.float32)
        if self.model.log_std is not None:
            params["pi/log_std"] = self.model.log_std.detach().numpy().astype(np.float32)
        if self.config.normalize_obs:
            params["obs_norm/mean"] = self.obs_stats.mean.astype(np.float32)
            params["obs_norm/var"] = self.obs_stats.var.astype(np.float32)
        if self.discrete:
            action: dict[str, Any] = {"kind": "discrete", "n": self.action_size}
        else:
            space = self.action_space
            assert isinstance(space, gymnasium.spaces.Box)
            action = {
                "kind": "box",
                "dim": self.action_size,
                "low": [float(x) for x in space.low],
                "high": [float(x) for x in space.high],
            }
        meta = {
            "family": "mlp",
            "algorithm": self.name,
            "obs_dim": self.obs_dim,
            "action": action,
            "hidden_sizes": list(self.config.hidden_sizes),
            "activation": self.config.activation,
            "obs_norm": self.config.normalize_obs,
            "obs_clip": float(self.config.obs_clip),
            "obs_norm_eps": OBS_NORM_EPS,
            "updates": self.updates,
        }
        return params, meta

    def evaluate(
        self, obs: np.ndarray, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Torch forward pass: ``(logits or mean, log_prob of action, value)`` for a batch."""
        x = self._net_input(np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim))
        with torch.no_grad():
            logp, _, value = self.model.evaluate(x, torch.as_tensor(action))
            out = self.model.actor(x)
        return out.numpy(), logp.numpy(), value.numpy()

    def delta(self) -> Params | None:
        return None  # the MLP goes out whole

    # -- checkpointing ----------------------------------------------------------------------

    def save(self) -> dict[str, Any]:
        """A snapshot of the learner (not the buffer): tensors and plain values only, so it
        round-trips through ``torch.save`` / ``torch.load(weights_only=True)``."""
        optimizer = copy.deepcopy(self.optimizer.state_dict())
        for entry in optimizer["state"].values():
            # A step counter of its own per parameter, as torch's Adam keeps them: the numpy
            # backend shares one, which torch's Adam, restoring this, would count up per tensor.
            entry["step"] = entry["step"].clone()
        return {
            "format": STATE_FORMAT,
            "config": _config_dict(self.config),
            "model": copy.deepcopy(self.model.state_dict()),
            "optimizer": optimizer,
            "obs_stats": {
                "mean": torch.tensor(self.obs_stats.mean),
                "var": torch.tensor(self.obs_stats.var),
                "count": float(self.obs_stats.count),
            },
            "updates": self.updates,
            "steps_trained": self.steps_trained,
            "torch_rng": self._generator.get_state(),
            "numpy_rng": copy.deepcopy(self._np_rng.bit_generator.state),
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Load a :meth:`save` snapshot; the buffer is emptied."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a PPO state: format {state.get('format')!r}")
        saved, ours = state["config"], _config_dict(self.config)
        for name in _NETWORK_FIELDS:
            if saved.get(name) != ours[name]:
                raise ValueError(f"state has {name}={saved.get(name)!r}, this PPO {ours[name]!r}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self._numpy_step is not None:  # the restored moments into its flat buffers
            self._numpy_step.adopt_optimizer_state()
        stats = state["obs_stats"]
        self.obs_stats = ObsStats(
            stats["mean"].numpy().copy(), stats["var"].numpy().copy(), float(stats["count"])
        )
        self.updates = int(state["updates"])
        self.steps_trained = int(state["steps_trained"])
        self._generator.set_state(state["torch_rng"])
        self._np_rng.bit_generator.state = copy.deepcopy(state["numpy_rng"])
        self._buffer.clear()
        self._stream_ids.clear()


def _config_dict(config: PPOConfig) -> dict[str, Any]:
    out = dataclasses.asdict(config)
    out["hidden_sizes"] = list(config.hidden_sizes)
    return out
