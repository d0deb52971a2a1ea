"""PPO's numpy backend (shared/algorithms/ppo_numpy.py) against torch: the same loss, the same
gradient, the same clipped Adam step, on random data; and the backend learning CartPole."""

from __future__ import annotations

import copy
import dataclasses

import gymnasium
import numpy as np
import pytest
import torch
from torch import nn

from shared.algorithms.ppo import PPO, PPOConfig
from shared.algorithms.ppo_math import Minibatch, ppo_loss
from tests.test_ppo import (
    CARTPOLE_ACTIONS,
    CARTPOLE_OBS,
    fed,
    random_batches,
    through_checkpoint,
    train_cartpole,
)

OBS = gymnasium.spaces.Box(low=-np.inf, high=np.inf, shape=(5,), dtype=np.float32)
ACTIONS = gymnasium.spaces.Discrete(8)  # the emitter's shape


def minibatch(seed: int, n: int = 64) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=(n, 5)).astype(np.float32),
        rng.integers(0, 8, n),
        rng.normal(-2.0, 0.3, n).astype(np.float32),  # old log-probs: ratios near and far
        rng.normal(size=n).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
    )


def torch_step(ppo: PPO, arrays: tuple[np.ndarray, ...], apply: bool) -> dict[str, float]:
    loss, stats = ppo_loss(ppo.model, Minibatch(*(torch.as_tensor(a) for a in arrays)), ppo.config)
    ppo.optimizer.zero_grad()
    loss.backward()
    if apply:
        nn.utils.clip_grad_norm_(ppo.model.parameters(), ppo.config.max_grad_norm)
        ppo.optimizer.step()
    return {k: float(v) for k, v in stats.items()}


CASES = {
    "emitter": dict(hidden_sizes=(60, 60), clip_range_vf=0.2, ent_coef=0.01),
    "relu, no value clip": dict(activation="relu", ent_coef=0.05),
    "raw advantages": dict(norm_adv=False, clip_range=0.1, vf_coef=1.0),
}


@pytest.mark.parametrize("settings", CASES.values(), ids=CASES.keys())
@pytest.mark.parametrize("seed", [0, 1])
def test_the_gradient_is_torch_autograd(settings: dict, seed: int) -> None:
    config = PPOConfig(seed=seed, **settings)
    reference = PPO(config, OBS, ACTIONS)
    ours = PPO(dataclasses.replace(config, backend="numpy"), OBS, ACTIONS)
    ours.model.load_state_dict(reference.model.state_dict())
    arrays = minibatch(seed)
    expected = torch_step(reference, arrays, apply=False)
    stats = ours._numpy_step.forward_backward(*arrays, config=ours.config)
    assert stats.keys() == expected.keys()
    for key, value in expected.items():
        assert stats[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
    step = ours._numpy_step
    expected_grad = torch.cat([t.grad.reshape(-1) for t in reference.model.parameters()])
    assert step.grad.shape == tuple(expected_grad.shape)
    np.testing.assert_allclose(step.grad, expected_grad.numpy(), rtol=1e-4, atol=1e-6)
    # The parameters are views of the step's flat buffer: the model is what it steps.
    assert all(np.shares_memory(t.detach().numpy(), step.flat) for t in ours.model.parameters())


def test_clipped_adam_steps_as_torch_does() -> None:
    config = PPOConfig(hidden_sizes=(60, 60), clip_range_vf=0.2, ent_coef=0.01, learning_rate=1e-3)
    reference = PPO(config, OBS, ACTIONS)
    ours = PPO(dataclasses.replace(config, backend="numpy"), OBS, ACTIONS)
    ours.model.load_state_dict(reference.model.state_dict())
    for step in range(5):
        arrays = minibatch(100 + step)
        torch_step(reference, arrays, apply=True)
        ours._numpy_step.forward_backward(*arrays, config=ours.config)
        ours._numpy_step.apply(config.max_grad_norm)
    for a, b in zip(reference.model.parameters(), ours.model.parameters(), strict=True):
        np.testing.assert_allclose(b.detach().numpy(), a.detach().numpy(), rtol=1e-4, atol=1e-6)
    # Adam's state is torch's own, so a checkpoint and its restore are the torch ones.
    ref_state = reference.optimizer.state_dict()["state"]
    our_state = ours.optimizer.state_dict()["state"]
    assert ref_state.keys() == our_state.keys()
    for key in ref_state:
        assert float(our_state[key]["step"]) == float(ref_state[key]["step"]) == 5
        np.testing.assert_allclose(
            our_state[key]["exp_avg_sq"].numpy(), ref_state[key]["exp_avg_sq"].numpy(), rtol=1e-3
        )


def test_an_update_checkpoints_and_restores_with_the_numpy_backend() -> None:
    config = PPOConfig(n_steps=128, batch_size=32, n_epochs=3, backend="numpy")
    first = PPO(config, CARTPOLE_OBS, gymnasium.spaces.Discrete(2))
    for batch in random_batches(0, 2, 64):
        fed(first)(batch)
    metrics = first.update()
    assert metrics["charts/gradient_steps"] == 3 * 4 and np.isfinite(metrics["losses/value"])
    second = PPO(config, CARTPOLE_OBS, gymnasium.spaces.Discrete(2))
    second.restore(through_checkpoint(first))
    results = []
    for ppo in (first, second):
        for batch in random_batches(1, 2, 64):
            fed(ppo)(batch)
        results.append((ppo.update(), copy.deepcopy(ppo.model.state_dict())))
    assert results[0][0] == results[1][0]
    assert all(torch.equal(results[0][1][k], results[1][1][k]) for k in results[0][1])


@pytest.mark.parametrize("backends", [("numpy", "torch"), ("torch", "numpy")])
def test_a_checkpoint_moves_between_backends(backends: tuple[str, str]) -> None:
    """Trained on one backend, restored and trained on the other: Adam counts one step per
    gradient step for every tensor, and the loss goes on from the restored weights."""
    config = PPOConfig(n_steps=128, batch_size=32, n_epochs=3)
    first = PPO(dataclasses.replace(config, backend=backends[0]), CARTPOLE_OBS, CARTPOLE_ACTIONS)
    for batch in random_batches(0, 2, 64):
        fed(first)(batch)
    first.update()
    second = PPO(dataclasses.replace(config, backend=backends[1]), CARTPOLE_OBS, CARTPOLE_ACTIONS)
    second.restore(through_checkpoint(first))
    for a, b in zip(first.model.parameters(), second.model.parameters(), strict=True):
        assert torch.equal(a, b)
    for batch in random_batches(1, 2, 64):
        fed(second)(batch)
    metrics = second.update()
    assert metrics["charts/gradient_steps"] == 12 and np.isfinite(metrics["losses/policy"])
    steps = [float(state["step"]) for state in second.optimizer.state.values()]
    assert steps == [24.0] * len(list(second.model.parameters()))


def test_box_actions_are_refused_by_the_numpy_backend() -> None:
    box = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    with pytest.raises(ValueError, match="Discrete"):
        PPO(PPOConfig(backend="numpy"), CARTPOLE_OBS, box)


def test_the_numpy_backend_learns_cartpole() -> None:
    steps = train_cartpole(PPOConfig(seed=0, backend="numpy"), max_steps=150_000, target=450.0)
    assert 0 < steps <= 150_000, "no mean eval return >= 450 within 150k steps"
