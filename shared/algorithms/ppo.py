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
import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal

import gymnasium
import numpy as np
import torch
from pydantic import ConfigDict, Field, model_validator
from pydantic.dataclasses import dataclass
from torch import nn

from shared.bus.codec import DecodeError

STATE_FORMAT = "zenrl.ppo/1"
OBS_NORM_EPS = 1e-8  # added to the variance before the square root, as in the published meta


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

    @model_validator(mode="after")
    def _check(self) -> PPOConfig:
        if self.batch_size > self.n_steps:
            raise ValueError(
                f"batch_size ({self.batch_size}) must not exceed n_steps ({self.n_steps})"
            )
        if self.anneal_lr and self.total_steps is None:
            raise ValueError("anneal_lr needs total_steps")
        return self


# -- GAE ---------------------------------------------------------------------------------------


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    chain_cut: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates (Schulman et al. 2016, arXiv:1506.02438, eq. 16).

    Rows are in stream order. ``delta_t = r_t + gamma V(s'_t) (1 - terminated_t) - V(s_t)`` and
    ``A_t = delta_t + gamma lam A_{t+1}``, where the ``A_{t+1}`` term is dropped when
    ``chain_cut_t`` (row ``t+1`` does not continue row ``t``) or ``terminated_t``. A truncated
    step is cut but still bootstraps from ``V(s'_t)``. Returns ``(advantages, returns)`` as
    float64, with ``returns = advantages + values`` (the TD(lambda) value targets).
    """
    n = len(rewards)
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    not_done = 1.0 - np.asarray(terminated, dtype=np.float64)
    continues = ~(np.asarray(chain_cut, dtype=bool) | np.asarray(terminated, dtype=bool))
    delta = r + gamma * np.asarray(next_values, dtype=np.float64) * not_done - v
    advantages = np.zeros(n, dtype=np.float64)
    next_advantage = 0.0
    for t in range(n - 1, -1, -1):
        next_advantage = delta[t] + (gamma * lam * next_advantage if continues[t] else 0.0)
        advantages[t] = next_advantage
    return advantages, advantages + v


def stream_order(
    stream_key: np.ndarray, episode_id: np.ndarray, step_index: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Order interleaved rows into streams and mark where each stream's chain breaks.

    Rows are grouped by ``(stream_key, episode_id)`` in order of first arrival, keeping arrival
    order within a group (grouping by episode too keeps an actor that steps several envs under
    one run id correct). Returns ``(order, chain_cut)``: ``rows[order]`` is in stream order and
    ``chain_cut[i]`` is True unless ordered row ``i + 1`` is the next step of ordered row ``i``
    (same stream and episode, ``step_index + 1``).
    """
    keys = np.stack([np.asarray(stream_key, np.int64), np.asarray(episode_id, np.int64)], axis=1)
    _, first_seen, group = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    group_rank = np.argsort(np.argsort(first_seen))  # group -> its rank by first arrival
    order = np.argsort(group_rank[group.reshape(-1)], kind="stable")
    ordered_keys, ordered_steps = keys[order], np.asarray(step_index, np.int64)[order]
    chain_cut = np.ones(len(order), dtype=bool)
    chain_cut[:-1] = ~(
        np.all(ordered_keys[1:] == ordered_keys[:-1], axis=1)
        & (ordered_steps[1:] == ordered_steps[:-1] + 1)
    )
    return order, chain_cut


# -- observation statistics ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ObsStats:
    """Running mean and variance of observations (population variance, ``count`` samples)."""

    mean: np.ndarray  # float64 [obs_dim]
    var: np.ndarray  # float64 [obs_dim]
    count: float

    @classmethod
    def initial(cls, obs_dim: int) -> ObsStats:
        return cls(np.zeros(obs_dim), np.ones(obs_dim), 0.0)


def update_obs_stats(stats: ObsStats, obs: np.ndarray) -> ObsStats:
    """Merge a batch into the statistics (Chan et al.'s parallel variance update)."""
    n = obs.shape[0]
    if n == 0:
        return stats
    batch_mean = obs.mean(axis=0, dtype=np.float64)
    batch_var = obs.var(axis=0, dtype=np.float64)
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.var * stats.count + batch_var * n + delta**2 * (stats.count * n / total)
    return ObsStats(mean, m2 / total, total)


def normalize_obs(stats: ObsStats, obs: np.ndarray, clip: float) -> np.ndarray:
    """Standardise and clip, exactly as :class:`shared.policies.mlp.MlpPolicy` does."""
    z = (obs - stats.mean) / np.sqrt(stats.var + OBS_NORM_EPS)
    return np.clip(z, -clip, clip).astype(np.float32)


# -- networks ----------------------------------------------------------------------------------


def orthogonal_mlp(
    sizes: Sequence[int], activation: str, out_gain: float, generator: torch.Generator
) -> nn.Sequential:
    """Linear layers with orthogonal init (gain sqrt(2) hidden, ``out_gain`` last), zero bias."""
    act = nn.Tanh if activation == "tanh" else nn.ReLU
    layers: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        linear = nn.Linear(fan_in, fan_out)
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, out_gain if last else math.sqrt(2), generator=generator)
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(act())
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs; a state-independent log std for box actions."""

    def __init__(
        self,
        obs_dim: int,
        action_size: int,
        discrete: bool,
        hidden_sizes: Sequence[int],
        activation: str,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.discrete = discrete
        # Small last-layer gain keeps the initial policy near uniform (CleanRL, Andrychowicz 2021).
        self.actor = orthogonal_mlp(
            [obs_dim, *hidden_sizes, action_size], activation, 0.01, generator
        )
        self.critic = orthogonal_mlp([obs_dim, *hidden_sizes, 1], activation, 1.0, generator)
        self.log_std = None if discrete else nn.Parameter(torch.zeros(action_size))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Distribution:
        out = self.actor(obs)
        if self.discrete:
            return torch.distributions.Categorical(logits=out)
        assert self.log_std is not None
        return torch.distributions.Normal(out, self.log_std.exp().expand_as(out))

    def evaluate(
        self, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(log_prob, entropy, value)`` of ``action`` at ``obs``."""
        dist = self.distribution(obs)
        logp, entropy = dist.log_prob(action), dist.entropy()
        if not self.discrete:
            logp, entropy = logp.sum(-1), entropy.sum(-1)
        return logp, entropy, self.value(obs)


# -- the loss ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Minibatch:
    """The tensors one gradient step sees."""

    obs: torch.Tensor
    action: torch.Tensor
    old_logp: torch.Tensor  # behaviour policy's log-prob of action
    old_value: torch.Tensor  # critic's value before this update
    advantage: torch.Tensor
    value_target: torch.Tensor


def ppo_loss(
    model: ActorCritic, mb: Minibatch, config: PPOConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The PPO objective (arXiv:1707.06347 eq. 9, negated to a loss) and its diagnostics."""
    logp, entropy, value = model.evaluate(mb.obs, mb.action)
    log_ratio = logp - mb.old_logp
    ratio = log_ratio.exp()

    advantage = mb.advantage
    if config.norm_adv and advantage.numel() > 1:
        advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
    clip = config.clip_range
    policy_loss = torch.max(-advantage * ratio, -advantage * ratio.clamp(1 - clip, 1 + clip)).mean()

    value_loss = (value - mb.value_target) ** 2
    if config.clip_range_vf is not None:
        c = config.clip_range_vf
        value_clipped = mb.old_value + (value - mb.old_value).clamp(-c, c)
        value_loss = torch.max(value_loss, (value_clipped - mb.value_target) ** 2)
    value_loss = 0.5 * value_loss.mean()

    entropy_mean = entropy.mean()
    loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
    with torch.no_grad():
        # Low-variance estimator of KL(old || new), http://joschu.net/blog/kl-approx.html
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clip_fraction = ((ratio - 1).abs() > clip).float().mean()
    stats = {
        "losses/policy": policy_loss.detach(),
        "losses/value": value_loss.detach(),
        "losses/entropy": entropy_mean.detach(),
        "losses/approx_kl": approx_kl,
        "losses/clip_fraction": clip_fraction,
    }
    return loss, stats


def explained_variance(prediction: np.ndarray, target: np.ndarray) -> float:
    """``1 - Var(target - prediction) / Var(target)``; NaN when the target is constant."""
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - prediction)) / var


# -- the learner-facing shell ------------------------------------------------------------------

_NETWORK_FIELDS = ("hidden_sizes", "activation", "normalize_obs")


class PPO:
    """Buffers on-policy transitions, updates with PPO, serves its actor as MLP weights."""

    name = "ppo"
    data_kind = "transitions"
    on_policy = True

    def __init__(
        self,
        config: PPOConfig,
        obs_space: gymnasium.spaces.Box,
        action_space: gymnasium.spaces.Space,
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
        self.obs_stats = ObsStats.initial(self.obs_dim)
        self.updates = 0
        self.steps_trained = 0
        self._buffer: list[dict[str, np.ndarray]] = []
        self._stream_ids: dict[str, int] = {}

    # -- ingesting --------------------------------------------------------------------------

    def observe(self, batch: Any) -> int:
        """Buffer one transition batch; returns the rows accepted. ``ValueError`` if malformed."""
        n = int(np.asarray(batch.reward).shape[0])
        if n == 0:
            return 0
        rows = {
            "obs": self._obs_rows(batch.obs, n, "obs"),
            "next_obs": self._obs_rows(batch.next_obs, n, "next_obs"),
            "action": self._action_rows(batch.action, n),
            "reward": self._vector(batch.reward, n, "reward", np.float32),
            "terminated": self._vector(batch.terminated, n, "terminated", np.bool_),
            "truncated": self._vector(batch.truncated, n, "truncated", np.bool_),
            "episode_id": self._vector(batch.episode_id, n, "episode_id", np.int64),
            "step_index": self._vector(batch.step_index, n, "step_index", np.int64),
        }
        if "logp" not in batch.extras:
            # A column PPO needs is missing: a schema fault, not data it refuses (shape).
            raise DecodeError(
                "schema", "PPO needs extras['logp'], the behaviour policy's log-probabilities"
            )
        rows["old_logp"] = self._vector(batch.extras["logp"], n, "extras['logp']", np.float32)
        for name in ("obs", "next_obs", "reward", "old_logp"):
            if not np.all(np.isfinite(rows[name])):
                raise ValueError(f"batch {name} has non-finite values")
        stream = self._stream_ids.setdefault(str(batch.run_id), len(self._stream_ids))
        rows["stream"] = np.full(n, stream, dtype=np.int64)
        self._buffer.append(rows)
        return n

    def _obs_rows(self, obs: Any, n: int, name: str) -> np.ndarray:
        arr = np.asarray(obs, dtype=np.float32)
        if arr.shape not in ((n, *self.obs_shape), (n, self.obs_dim)):
            raise ValueError(f"batch {name} has shape {arr.shape}, expected ({n}, {self.obs_dim})")
        return arr.reshape(n, self.obs_dim)

    def _action_rows(self, action: Any, n: int) -> np.ndarray:
        arr = np.asarray(action)
        if self.discrete:
            if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer):
                raise ValueError(f"batch action has {arr.dtype}{arr.shape}, expected int64 ({n},)")
            if np.any((arr < 0) | (arr >= self.action_size)):
                raise ValueError(f"batch action out of range [0, {self.action_size})")
            return arr.astype(np.int64)
        if arr.shape != (n, self.action_size):
            raise ValueError(
                f"batch action has shape {arr.shape}, expected ({n}, {self.action_size})"
            )
        arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)):
            raise ValueError("batch action has non-finite values")
        return arr

    @staticmethod
    def _vector(values: Any, n: int, name: str, dtype: type) -> np.ndarray:
        arr = np.asarray(values)
        if arr.shape != (n,):
            raise ValueError(f"batch {name} has shape {arr.shape}, expected ({n},)")
        return arr.astype(dtype)

    def buffered(self) -> int:
        return sum(len(rows["reward"]) for rows in self._buffer)

    def ready(self) -> bool:
        return self.buffered() >= self.config.n_steps

    # -- updating ---------------------------------------------------------------------------

    def _net_input(self, obs: np.ndarray) -> torch.Tensor:
        if self.config.normalize_obs:
            obs = normalize_obs(self.obs_stats, obs, self.config.obs_clip)
        return torch.as_tensor(obs, dtype=torch.float32)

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
        advantages, value_targets = compute_gae(
            data["reward"],
            values,
            next_values,
            data["terminated"],
            chain_cut,
            config.gamma,
            config.gae_lambda,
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
        n_minibatches = max(1, n // config.batch_size)
        sums: dict[str, float] = {}
        steps = 0
        stop = False
        for _ in range(config.n_epochs):
            for idx in np.array_split(self._np_rng.permutation(n), n_minibatches):
                mb_idx = torch.as_tensor(idx)
                mb = Minibatch(
                    obs[mb_idx],
                    action[mb_idx],
                    old_logp[mb_idx],
                    old_value[mb_idx],
                    advantage[mb_idx],
                    value_target[mb_idx],
                )
                loss, stats = ppo_loss(self.model, mb, config)
                if config.target_kl is not None and stats["losses/approx_kl"] > config.target_kl:
                    stop = True
                    break
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.model.parameters(), config.max_grad_norm)
                self.optimizer.step()
                for key, value in stats.items():
                    sums[key] = sums.get(key, 0.0) + float(value)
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
        metrics["losses/explained_variance"] = explained_variance(values, value_targets)
        metrics["charts/learning_rate"] = learning_rate
        metrics["charts/update_rows"] = float(n)
        metrics["charts/gradient_steps"] = float(steps)
        return metrics

    # -- serving ----------------------------------------------------------------------------

    def get_variables(self) -> tuple[dict[str, np.ndarray], dict]:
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

    # -- checkpointing ----------------------------------------------------------------------

    def save(self) -> dict:
        """A snapshot of the learner (not the buffer): tensors and plain values only, so it
        round-trips through ``torch.save`` / ``torch.load(weights_only=True)``."""
        return {
            "format": STATE_FORMAT,
            "config": _config_dict(self.config),
            "model": copy.deepcopy(self.model.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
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

    def restore(self, state: dict) -> None:
        """Load a :meth:`save` snapshot; the buffer is emptied."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a PPO state: format {state.get('format')!r}")
        saved, ours = state["config"], _config_dict(self.config)
        for name in _NETWORK_FIELDS:
            if saved.get(name) != ours[name]:
                raise ValueError(f"state has {name}={saved.get(name)!r}, this PPO {ours[name]!r}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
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
