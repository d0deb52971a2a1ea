"""PPO's pure maths: GAE over interleaved streams, observation statistics and the clipped
surrogate loss (Schulman et al. 2017, arXiv:1707.06347). :mod:`shared.algorithms.ppo` is the
learner that uses them."""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import torch

from shared.algorithms.nets import ActorCritic

OBS_NORM_EPS = 1e-8  # added to the variance before the square root, as in the published meta


class LossSettings(Protocol):
    """The settings :func:`ppo_loss` reads (a :class:`~shared.algorithms.ppo.PPOConfig`)."""

    @property
    def norm_adv(self) -> bool: ...
    @property
    def clip_range(self) -> float: ...
    @property
    def clip_range_vf(self) -> float | None: ...
    @property
    def ent_coef(self) -> float: ...
    @property
    def vf_coef(self) -> float: ...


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
    model: ActorCritic, mb: Minibatch, config: LossSettings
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
