"""The networks both neural learners use (PPO's actor-critic, the Q-network of neural_q):
MLPs with orthogonal initialisation, as CleanRL and SB3 build them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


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
