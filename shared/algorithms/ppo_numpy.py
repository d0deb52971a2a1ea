"""PPO's gradient step in numpy, on the torch model's own memory: ``backend = "numpy"``.

A minibatch of a small actor-critic (CartPole's 64x64, the emitter's 60x60) costs torch about
a millisecond of per-op dispatch and autograd bookkeeping, for a few hundred kiloflops of
work. This step computes the same loss (:func:`shared.algorithms.ppo_math.ppo_loss`), its
gradient by hand, the global-norm clip and Adam (torch's formulas, amsgrad off) in numpy, on
numpy views of the :class:`~shared.algorithms.nets.ActorCritic`'s parameters and of the torch
Adam's own state tensors. So the model, its weights for the actors, a checkpoint and its
restore are the torch ones, whichever backend stepped. Discrete actions only (a categorical
policy); ``tests/test_ppo_numpy.py`` checks the gradient against torch autograd.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from shared.algorithms.nets import ActorCritic
from shared.algorithms.ppo_math import LossSettings


def _linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


class _MLP:
    """One of the model's MLPs as numpy views: forward keeps what backward needs."""

    def __init__(self, net: nn.Sequential, activation: str) -> None:
        # torch's Linear holds W as [out, in]: y = x @ W.T + b.
        self.weights = [lin.weight.detach().numpy() for lin in _linears(net)]
        self.biases = [lin.bias.detach().numpy() for lin in _linears(net)]
        self.tanh = activation == "tanh"

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        outputs = [x]  # each layer's input, then the last layer's output
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ w.T + b
            if i < last:
                x = np.tanh(x) if self.tanh else np.maximum(x, 0.0)
            outputs.append(x)
        return x, outputs

    def backward(self, outputs: list[np.ndarray], grad: np.ndarray) -> list[np.ndarray]:
        """Gradients ``[dW0, db0, dW1, ...]`` of the output gradient ``grad``."""
        grads: list[np.ndarray] = []
        for i in range(len(self.weights) - 1, -1, -1):
            if i < len(self.weights) - 1:  # back through layer i's activation (output i + 1)
                out = outputs[i + 1]
                grad = grad * (1.0 - out * out) if self.tanh else grad * (out > 0)
            grads.append(grad.sum(axis=0))
            grads.append(grad.T @ outputs[i])
            if i:
                grad = grad @ self.weights[i]
        grads.reverse()  # [dW0, db0, ...]: appended as (db, dW) from the last layer
        return grads

    def params(self) -> list[np.ndarray]:
        return [p for pair in zip(self.weights, self.biases, strict=True) for p in pair]


class NumpyPPOStep:
    """Forward, backward, clip and Adam for one minibatch, in place on ``model`` and
    ``optimizer`` (a ``torch.optim.Adam`` over ``model.parameters()``).

    The parameters are rebound to views of one flat buffer, and the Adam moments live in two
    more, shared with the per-parameter state torch saves: Adam then steps the whole model in
    a dozen numpy calls, not a dozen per tensor. After ``optimizer.load_state_dict`` (a
    restore), :meth:`adopt_optimizer_state` takes the restored moments in.
    """

    def __init__(self, model: ActorCritic, optimizer: torch.optim.Adam, activation: str) -> None:
        if not model.discrete:
            raise ValueError("the numpy PPO backend takes Discrete action spaces only")
        group = optimizer.param_groups[0]
        if len(optimizer.param_groups) != 1 or group["weight_decay"] or group["amsgrad"]:
            raise ValueError("the numpy PPO step is plain Adam: one group, no decay, no amsgrad")
        if group["maximize"]:
            raise ValueError("the numpy PPO step minimises")
        self.optimizer = optimizer
        self.tensors = list(model.parameters())
        if [id(t) for t in self.tensors] != [id(t) for t in group["params"]]:
            raise ValueError("the optimizer must hold exactly the model's parameters")
        self.bounds = np.cumsum([0, *(t.numel() for t in self.tensors)]).tolist()
        flat = torch.cat([t.detach().reshape(-1) for t in self.tensors])
        with torch.no_grad():
            for tensor, lo, hi in self._slices():
                tensor.data = flat[lo:hi].view_as(tensor)
        self.flat = flat.numpy()
        self.grad = np.zeros_like(self.flat)
        # Views of the flat buffer, made after the rebinding. The order of model.parameters():
        # the actor's layers, then the critic's.
        self.actor = _MLP(model.actor, activation)
        self.critic = _MLP(model.critic, activation)
        params = [*self.actor.params(), *self.critic.params()]
        if [p.shape for p in params] != [tuple(t.shape) for t in self.tensors]:
            raise ValueError("the model's parameters are not its two MLPs'")
        self.adopt_optimizer_state()

    def _slices(self) -> list[tuple[torch.Tensor, int, int]]:
        return list(zip(self.tensors, self.bounds[:-1], self.bounds[1:], strict=True))

    def adopt_optimizer_state(self) -> None:
        """Move the optimizer's Adam state (none yet, or a restored one) into flat buffers, and
        give torch views of them, with one step counter for all the parameters."""
        size = self.bounds[-1]
        exp_avg, exp_avg_sq, step = torch.zeros(size), torch.zeros(size), 0.0
        for tensor, lo, hi in self._slices():
            state = self.optimizer.state.get(tensor)
            if state:
                exp_avg[lo:hi] = state["exp_avg"].reshape(-1)
                exp_avg_sq[lo:hi] = state["exp_avg_sq"].reshape(-1)
                step = float(state["step"])
        self.step = torch.tensor(step)
        for tensor, lo, hi in self._slices():
            self.optimizer.state[tensor] = {
                "step": self.step,
                "exp_avg": exp_avg[lo:hi].view_as(tensor),
                "exp_avg_sq": exp_avg_sq[lo:hi].view_as(tensor),
            }
        self.exp_avg, self.exp_avg_sq = exp_avg.numpy(), exp_avg_sq.numpy()

    def forward_backward(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        old_logp: np.ndarray,
        old_value: np.ndarray,
        advantage: np.ndarray,
        value_target: np.ndarray,
        *,
        config: LossSettings,
    ) -> dict[str, float]:
        """The loss's diagnostics (ppo_loss's keys); the gradient is kept for :meth:`apply`."""
        n = obs.shape[0]
        logits, actor_outputs = self.actor.forward(obs)
        value_out, critic_outputs = self.critic.forward(obs)
        value = value_out[:, 0]
        # Categorical(logits=...): normalised logits, probabilities, log-prob and entropy.
        shifted = logits - logits.max(axis=1, keepdims=True)
        log_probs = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
        probs = np.exp(log_probs)
        rows = np.arange(n)
        logp = log_probs[rows, action]
        entropy = -(probs * log_probs).sum(axis=1)

        log_ratio = logp - old_logp
        ratio = np.exp(log_ratio)
        if config.norm_adv and n > 1:
            advantage = (advantage - advantage.mean()) / (advantage.std(ddof=1) + 1e-8)
        clip = config.clip_range
        unclipped = -advantage * ratio
        clipped = -advantage * np.clip(ratio, 1 - clip, 1 + clip)
        policy_loss = float(np.maximum(unclipped, clipped).mean())
        # max() passes the gradient to the unclipped branch where it is the larger (or tied,
        # which happens inside the clip range, where both branches are the same function).
        d_logp = np.where(unclipped >= clipped, -advantage * ratio, 0.0) / n

        value_error = value - value_target
        value_loss_rows = value_error * value_error
        d_value = 2.0 * value_error
        if config.clip_range_vf is not None:
            c = config.clip_range_vf
            moved = value - old_value
            value_clipped = old_value + np.clip(moved, -c, c)
            clipped_error = value_clipped - value_target
            clipped_rows = clipped_error * clipped_error
            inside = np.abs(moved) <= c
            d_value = np.where(
                value_loss_rows >= clipped_rows, d_value, 2.0 * clipped_error * inside
            )
            value_loss_rows = np.maximum(value_loss_rows, clipped_rows)
        value_loss = 0.5 * float(value_loss_rows.mean())
        d_value = d_value * (config.vf_coef * 0.5 / n)

        # d(logp)/d(logits) = onehot - p; d(entropy)/d(logits) = -p (log p + H).
        d_logits = -d_logp[:, None] * probs
        d_logits[rows, action] += d_logp
        d_logits += (config.ent_coef / n) * probs * (log_probs + entropy[:, None])
        grads = [
            *self.actor.backward(actor_outputs, d_logits.astype(np.float32)),
            *self.critic.backward(critic_outputs, d_value[:, None].astype(np.float32)),
        ]
        for grad, lo, hi in zip(grads, self.bounds[:-1], self.bounds[1:], strict=True):
            self.grad[lo:hi] = grad.reshape(-1)
        return {
            "losses/policy": policy_loss,
            "losses/value": value_loss,
            "losses/entropy": float(entropy.mean()),
            "losses/approx_kl": float(((ratio - 1) - log_ratio).mean()),
            "losses/clip_fraction": float((np.abs(ratio - 1) > clip).mean()),
        }

    def apply(self, max_grad_norm: float) -> None:
        """Clip the gradient :meth:`forward_backward` left to ``max_grad_norm`` (global norm) and
        take an Adam step (torch's formulas: ``torch.optim.Adam``, amsgrad off)."""
        grad = self.grad
        total = math.sqrt(float(np.dot(grad, grad)))
        if total + 1e-6 > max_grad_norm:
            grad = grad * np.float32(max_grad_norm / (total + 1e-6))
        group = self.optimizer.param_groups[0]
        beta1, beta2 = group["betas"]
        self.step += 1
        step = float(self.step)
        self.exp_avg += (grad - self.exp_avg) * np.float32(1 - beta1)
        self.exp_avg_sq *= np.float32(beta2)
        self.exp_avg_sq += np.float32(1 - beta2) * grad * grad
        denom = np.sqrt(self.exp_avg_sq)
        denom /= np.float32(math.sqrt(1 - beta2**step))
        denom += np.float32(group["eps"])
        self.flat -= np.float32(group["lr"] / (1 - beta1**step)) * self.exp_avg / denom
