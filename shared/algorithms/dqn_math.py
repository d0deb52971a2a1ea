"""DQN's TD target and Huber loss (Mnih et al. 2015; double DQN, van Hasselt et al. 2016): the
maths of :mod:`shared.algorithms.neural_q`."""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn


def td_target(
    reward: torch.Tensor,
    next_q_target: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """``r + gamma Q_target(s', a*)``, just ``r`` where terminated (a truncated step bootstraps).

    ``a* = argmax Q_target(s', .)`` (DQN), or ``argmax Q_online(s', .)`` when ``next_q_online``
    is given (double DQN, van Hasselt et al. 2016, eq. 4).
    """
    if next_q_online is None:
        next_value = next_q_target.max(dim=-1).values
    else:
        best = next_q_online.argmax(dim=-1, keepdim=True)
        next_value = next_q_target.gather(-1, best).squeeze(-1)
    return reward + torch.where(terminated, torch.zeros_like(next_value), gamma * next_value)


@dataclasses.dataclass(frozen=True)
class Minibatch:
    """The tensors one gradient step sees: net inputs and *scaled* rewards."""

    obs: torch.Tensor  # float32 [b, d]
    action: torch.Tensor  # int64 [b]
    reward: torch.Tensor  # float32 [b]
    next_obs: torch.Tensor  # float32 [b, d]
    terminated: torch.Tensor  # bool [b]


def td_loss(
    q_net: nn.Module,
    target_net: nn.Module,
    mb: Minibatch,
    gamma: float,
    huber_delta: float,
    double_q: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean Huber loss of ``Q(s, a)`` against :func:`td_target`; also the TD errors and Q(s, a)."""
    q = q_net(mb.obs).gather(1, mb.action[:, None]).squeeze(1)
    with torch.no_grad():
        next_online = q_net(mb.next_obs) if double_q else None
        target = td_target(mb.reward, target_net(mb.next_obs), mb.terminated, gamma, next_online)
    loss = F.huber_loss(q, target, delta=huber_delta)
    return loss, (target - q).detach(), q.detach()
