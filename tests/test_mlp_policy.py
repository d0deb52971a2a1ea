"""The numpy MLP policy: agreement with the learner's torch nets, sampling, and weight checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from shared.algorithms.ppo import PPO, ObsStats, PPOConfig
from shared.policies.mlp import MlpPolicy, log_softmax

DISCRETE = gymnasium.spaces.Discrete(3)
BOX = gymnasium.spaces.Box(
    low=np.array([-1.0, -2.0], np.float32), high=np.array([1.0, 2.0], np.float32), dtype=np.float32
)
OBS_SPACE = gymnasium.spaces.Box(low=-np.inf, high=np.inf, shape=(5,), dtype=np.float32)


def perturbed_ppo(action_space: gymnasium.spaces.Space, normalize_obs: bool) -> PPO:
    """A PPO whose nets are far from their (near-uniform) initialisation, so outputs differ."""
    config = PPOConfig(normalize_obs=normalize_obs, hidden_sizes=(16, 8), seed=3)
    ppo = PPO(config, OBS_SPACE, action_space)
    generator = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for param in ppo.model.parameters():
            param.add_(0.5 * torch.randn(param.shape, generator=generator))
    if normalize_obs:
        rng = np.random.default_rng(0)
        ppo.obs_stats = ObsStats(rng.normal(size=5), rng.uniform(0.1, 4.0, size=5), 100.0)
    return ppo


@pytest.mark.parametrize("action_space", [DISCRETE, BOX], ids=["discrete", "box"])
@pytest.mark.parametrize("normalize_obs", [False, True], ids=["raw", "obs_norm"])
def test_forward_matches_torch(action_space: gymnasium.spaces.Space, normalize_obs: bool) -> None:
    ppo = perturbed_ppo(action_space, normalize_obs)
    policy = MlpPolicy.from_weights(*ppo.variables())
    rng = np.random.default_rng(1)
    obs = rng.normal(scale=3.0, size=(64, 5)).astype(np.float32)
    if isinstance(action_space, gymnasium.spaces.Discrete):
        actions = rng.integers(0, 3, size=64)
    else:
        actions = rng.normal(size=(64, 2)).astype(np.float32)
    torch_out, torch_logp, torch_value = ppo.evaluate(obs, actions)
    np.testing.assert_allclose(policy.distribution_params(obs), torch_out, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(policy.log_prob(obs, actions), torch_logp, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(policy.value(obs[0]), torch_value[0], rtol=1e-5, atol=1e-5)
    # The logp an actor reports is what the learner recomputes for the same action.
    sampled, logps = policy.select_actions(obs, rng)
    _, torch_logp, _ = ppo.evaluate(obs, sampled)
    np.testing.assert_allclose(logps, torch_logp, rtol=1e-5, atol=1e-5)


def test_discrete_sampling_follows_softmax() -> None:
    policy = MlpPolicy.from_weights(*perturbed_ppo(DISCRETE, False).variables())
    obs = np.linspace(-1, 1, 5, dtype=np.float32)
    probs = np.exp(policy.log_prob(np.repeat(obs[None], 3, axis=0), np.arange(3)))
    assert probs.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    actions, logps = policy.select_actions(np.repeat(obs[None], 20_000, axis=0), rng)
    freq = np.bincount(actions, minlength=3) / len(actions)
    np.testing.assert_allclose(freq, probs, atol=0.015)
    np.testing.assert_allclose(logps, np.log(probs[actions]))

    action, logp = policy.select_action(obs, rng, deterministic=True)
    assert isinstance(action, int) and action == int(np.argmax(probs))
    assert logp == pytest.approx(float(np.log(probs[action])))


def test_box_sampling_is_unclipped_gaussian() -> None:
    ppo = perturbed_ppo(BOX, False)
    params, meta = ppo.variables()
    policy = MlpPolicy.from_weights(params, meta)
    obs = np.zeros(5, dtype=np.float32)
    mean = policy.distribution_params(obs[None])[0]
    std = np.exp(params["pi/log_std"].astype(np.float64))
    rng = np.random.default_rng(0)
    actions, _ = policy.select_actions(np.zeros((20_000, 5), np.float32), rng)
    assert actions.dtype == np.float32 and actions.shape == (20_000, 2)
    np.testing.assert_allclose(actions.mean(axis=0), mean, atol=4 * std.max() / np.sqrt(20_000))
    np.testing.assert_allclose(actions.std(axis=0), std, rtol=0.03)

    action, logp = policy.select_action(obs, rng, deterministic=True)
    assert isinstance(action, np.ndarray)
    np.testing.assert_allclose(action, mean, rtol=1e-6)
    expected = np.sum(-np.log(std) - 0.5 * np.log(2 * np.pi))
    assert logp == pytest.approx(expected, rel=1e-5)

    far = np.array([5.0, -5.0], dtype=np.float32)
    np.testing.assert_array_equal(policy.clip_action(far), [1.0, -2.0])


def test_batched_deterministic_matches_single() -> None:
    policy = MlpPolicy.from_weights(*perturbed_ppo(DISCRETE, True).variables())
    obs = np.random.default_rng(2).normal(size=(10, 5)).astype(np.float32)
    rng = np.random.default_rng(0)
    actions, logps = policy.select_actions(obs, rng, deterministic=True)
    for row, action, logp in zip(obs, actions, logps, strict=True):
        single_action, single_logp = policy.select_action(row, rng, deterministic=True)
        assert single_action == action and single_logp == pytest.approx(logp, rel=1e-12)


def test_log_softmax_is_stable() -> None:
    out = log_softmax(np.array([[1e4, 0.0, -1e4], [1.0, 1.0, 1.0]]))
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[0], [0.0, -1e4, -2e4])
    np.testing.assert_allclose(out[1], np.log(np.full(3, 1 / 3)))


def tiny_weights(box: bool = False) -> tuple[dict[str, np.ndarray], dict]:
    params = {
        "pi/w0": np.ones((3, 4), np.float32),
        "pi/b0": np.zeros(4, np.float32),
        "pi/w1": np.ones((4, 2), np.float32),
        "pi/b1": np.zeros(2, np.float32),
    }
    action: dict = {"kind": "discrete", "n": 2}
    if box:
        params["pi/log_std"] = np.zeros(2, np.float32)
        action = {"kind": "box", "dim": 2, "low": [-1.0, -1.0], "high": [1.0, 1.0]}
    meta = {
        "family": "mlp",
        "obs_dim": 3,
        "action": action,
        "hidden_sizes": [4],
        "activation": "relu",
        "obs_norm": False,
        "obs_clip": 10.0,
    }
    return params, meta


def test_tiny_weights_build_and_ignore_other_prefixes() -> None:
    params, meta = tiny_weights()
    params["q/w0"] = np.zeros((9, 9), np.float32)  # another learner's arrays are no concern
    policy = MlpPolicy.from_weights(params, meta)
    action, logp = policy.select_action(np.ones(3), np.random.default_rng(0))
    assert action in (0, 1) and logp == pytest.approx(np.log(0.5))
    with pytest.raises(ValueError, match="no value net"):
        policy.value(np.ones(3))
    with pytest.raises(ValueError, match="obs has shape"):
        policy.select_action(np.ones(4), np.random.default_rng(0))
    MlpPolicy.from_weights(*tiny_weights(box=True))


def _drop(params: dict, key: str) -> dict:
    return {k: v for k, v in params.items() if k != key}


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda p, m: (_drop(p, "pi/w1"), m), "layer sizes"),
        (lambda p, m: (_drop(p, "pi/b0"), m), "pi/b0 missing"),
        (lambda p, m: ({**p, "pi/w0": np.ones((2, 4))}, m), r"pi/w0 has shape \(2, 4\)"),
        (lambda p, m: ({**p, "pi/b1": np.ones(3)}, m), "pi/b1 has shape"),
        (lambda p, m: ({**p, "pi/w2": np.ones((2, 2)), "pi/b2": np.ones(2)}, m), "layer sizes"),
        (lambda p, m: ({**p, "pi/extra": np.ones(2)}, m), "unexpected actor arrays"),
        (lambda p, m: (p, {**m, "family": "rbf"}), "family"),
        (lambda p, m: (p, {**m, "activation": "gelu"}), "activation"),
        (lambda p, m: (p, {**m, "hidden_sizes": [5]}), "layer sizes"),
        (lambda p, m: (p, {**m, "obs_dim": 0}), "obs_dim"),
        (lambda p, m: (p, {**m, "action": {"kind": "discrete", "n": 3}}), "layer sizes"),
        (lambda p, m: (p, {**m, "action": {"kind": "multi"}}), "kind"),
        (lambda p, m: (p, {**m, "obs_norm": True}), "obs_norm needs"),
        (lambda p, m: ({**p, "obs_norm/mean": np.zeros(3)}, m), "meta\\['obs_norm'\\] is false"),
        (lambda p, m: (p, {**m, "obs_clip": -1}), "obs_clip"),
    ],
)
def test_bad_weights_raise(mutate, message: str) -> None:
    params, meta = mutate(*tiny_weights())
    with pytest.raises(ValueError, match=message):
        MlpPolicy.from_weights(params, meta)


def test_bad_box_weights_raise() -> None:
    params, meta = tiny_weights(box=True)
    with pytest.raises(ValueError, match="pi/log_std missing"):
        MlpPolicy.from_weights(_drop(params, "pi/log_std"), meta)
    with pytest.raises(ValueError, match="pi/log_std has shape"):
        MlpPolicy.from_weights({**params, "pi/log_std": np.zeros(3)}, meta)
    bad_low = {**meta, "action": {**meta["action"], "low": [0.0]}}
    with pytest.raises(ValueError, match="low"):
        MlpPolicy.from_weights(params, bad_low)
    norm_meta = {**meta, "obs_norm": True}
    norm = {**params, "obs_norm/mean": np.zeros(3), "obs_norm/var": np.ones(2)}
    with pytest.raises(ValueError, match="obs_norm/var has shape"):
        MlpPolicy.from_weights(norm, norm_meta)
