"""PPO: GAE against hand and brute-force values, config validation, checkpoints, learning."""

from __future__ import annotations

import contextlib
import dataclasses
import io

import gymnasium
import numpy as np
import pydantic
import pytest
import torch

from shared.algorithms.base import published_meta
from shared.algorithms.ppo import (
    PPO,
    ObsStats,
    PPOConfig,
    compute_gae,
    stream_order,
    update_obs_stats,
)
from shared.bus.codec import DecodeError
from shared.bus.messages import (
    TransitionBatch,
    decode_message,
    encode_message,
    encode_message_map,
)
from shared.policies.mlp import MlpPolicy
from tests.fakes import Fed

CARTPOLE_OBS = gymnasium.spaces.Box(low=-np.inf, high=np.inf, shape=(4,), dtype=np.float32)
CARTPOLE_ACTIONS = gymnasium.spaces.Discrete(2)
BOX_ACTIONS = gymnasium.spaces.Box(-2.0, 2.0, shape=(2,), dtype=np.float32)


def fed(ppo: PPO) -> Fed:
    """The learner service's way into ``ppo``: the batch check bound to its spaces."""
    return Fed(ppo, CARTPOLE_OBS, ppo.action_space)


# -- GAE -------------------------------------------------------------------------------------


def test_gae_hand_computed() -> None:
    # delta = [1 + .9*1 - .5, 2 + .9*1.5 - 1, 3 - 1.5] = [1.4, 2.35, 1.5]; gamma*lam = .45
    adv, ret = compute_gae(
        rewards=np.array([1.0, 2.0, 3.0]),
        values=np.array([0.5, 1.0, 1.5]),
        next_values=np.array([1.0, 1.5, 2.0]),
        terminated=np.array([False, False, True]),
        chain_cut=np.array([False, False, True]),
        gamma=0.9,
        lam=0.5,
    )
    np.testing.assert_allclose(adv, [1.4 + 0.45 * (2.35 + 0.45 * 1.5), 2.35 + 0.45 * 1.5, 1.5])
    np.testing.assert_allclose(ret, adv + [0.5, 1.0, 1.5])


def test_truncation_bootstraps_termination_does_not() -> None:
    common = dict(rewards=np.ones(1), values=np.full(1, 0.5), next_values=np.full(1, 2.0))
    truncated, _ = compute_gae(
        **common, terminated=np.zeros(1, bool), chain_cut=np.ones(1, bool), gamma=0.9, lam=0.95
    )
    terminated, _ = compute_gae(
        **common, terminated=np.ones(1, bool), chain_cut=np.ones(1, bool), gamma=0.9, lam=0.95
    )
    assert truncated[0] == pytest.approx(1 + 0.9 * 2.0 - 0.5)
    assert terminated[0] == pytest.approx(1 - 0.5)


def test_termination_cuts_the_chain_even_without_chain_cut() -> None:
    adv, _ = compute_gae(
        np.ones(2),
        np.zeros(2),
        np.ones(2),
        np.array([True, False]),
        np.array([False, True]),
        gamma=0.9,
        lam=1.0,
    )
    np.testing.assert_allclose(adv, [1.0, 1.9])


def naive_gae(r, v, nv, term, cut, gamma, lam) -> np.ndarray:
    """O(n^2): A_t = sum_l (gamma lam)^l delta_{t+l}, up to and including the chain's end."""
    delta = r + gamma * nv * (1 - term) - v
    adv = np.zeros(len(r))
    for t in range(len(r)):
        for k in range(t, len(r)):
            adv[t] += (gamma * lam) ** (k - t) * delta[k]
            if cut[k] or term[k]:
                break
    return adv


@pytest.mark.parametrize("seed", range(5))
def test_gae_matches_naive_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 200
    r, v, nv = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
    term = rng.random(n) < 0.05
    cut = rng.random(n) < 0.05
    cut[-1] = True
    adv, ret = compute_gae(r, v, nv, term, cut, gamma=0.97, lam=0.9)
    np.testing.assert_allclose(adv, naive_gae(r, v, nv, term, cut, 0.97, 0.9), rtol=1e-10)
    np.testing.assert_allclose(ret, adv + v)


def test_stream_order_regroups_interleaved_actors() -> None:
    # Rows from actors 0 and 1 interleaved; actor 0 starts episode 1 at row 4; row 6 skips a step.
    stream = np.array([0, 1, 0, 1, 0, 1, 1])
    episode = np.array([0, 0, 0, 0, 1, 0, 0])
    step = np.array([0, 0, 1, 1, 0, 2, 4])
    order, cut = stream_order(stream, episode, step)
    np.testing.assert_array_equal(order, [0, 2, 1, 3, 5, 6, 4])
    np.testing.assert_array_equal(cut, [False, True, False, False, True, True, True])


def test_obs_stats_merge_equals_whole_batch() -> None:
    data = np.random.default_rng(0).normal(3.0, 2.0, size=(1000, 4))
    stats = ObsStats.initial(4)
    for chunk in np.array_split(data, 7):
        stats = update_obs_stats(stats, chunk)
    np.testing.assert_allclose(stats.mean, data.mean(axis=0))
    np.testing.assert_allclose(stats.var, data.var(axis=0))
    assert stats.count == 1000


# -- config ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"bogus": 1},
        {"gamma": 0.0},
        {"gamma": 1.5},
        {"gae_lambda": -0.1},
        {"batch_size": 4096, "n_steps": 1024},
        {"n_epochs": 0},
        {"learning_rate": 0.0},
        {"activation": "gelu"},
        {"anneal_lr": True},
        {"hidden_sizes": [64, 0]},
        {"target_kl": -1.0},
    ],
)
def test_config_rejects(kwargs: dict) -> None:
    with pytest.raises(pydantic.ValidationError):
        PPOConfig(**kwargs)


def test_config_from_toml_like_dict() -> None:
    config = PPOConfig(
        **{"hidden_sizes": [32, 32], "target_kl": 0.02, "anneal_lr": True, "total_steps": 100_000}
    )
    assert config.hidden_sizes == (32, 32)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.gamma = 0.5  # type: ignore[misc]


# -- the learner -----------------------------------------------------------------------------


def random_batches(
    seed: int, n_batches: int, rows: int, box: bool = False
) -> list[TransitionBatch]:
    """Interleaved batches from two actors, each stepping through episodes of random length."""
    rng = np.random.default_rng(seed)
    episode, step = [0, 0], [0, 0]
    batches = []
    for b in range(n_batches):
        actor = b % 2
        obs = rng.normal(size=(rows + 1, 4)).astype(np.float32)
        terminated = rng.random(rows) < 0.03
        truncated = ~terminated & (rng.random(rows) < 0.02)
        episode_id, step_index = np.zeros(rows, np.int64), np.zeros(rows, np.int64)
        for i in range(rows):
            episode_id[i], step_index[i] = episode[actor], step[actor]
            step[actor] += 1
            if terminated[i] or truncated[i]:
                episode[actor] += 1
                step[actor] = 0
        if box:
            action = rng.normal(size=(rows, 2)).astype(np.float32)
        else:
            action = rng.integers(0, 2, size=rows)
        batches.append(
            TransitionBatch(
                job_id="job",
                actor_id=f"actor-{actor}",
                run_id=f"actor-{actor}",
                seq=b // 2,
                obs=obs[:-1],
                action=action,
                reward=rng.normal(size=rows).astype(np.float32),
                next_obs=obs[1:],
                terminated=terminated,
                truncated=truncated,
                episode_id=episode_id,
                step_index=step_index,
                policy_version=np.zeros(rows, np.int64),
                extras={"logp": np.full(rows, np.log(0.5), np.float32)},
            )
        )
    return batches


def through_checkpoint(ppo: PPO) -> dict:
    """``ppo.save()`` as a checkpoint file gives it back: ``torch.save``, then
    ``torch.load(weights_only=True)``."""
    blob = io.BytesIO()
    torch.save(ppo.save(), blob)
    blob.seek(0)
    return torch.load(blob, weights_only=True)


def params_of(ppo: PPO) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in ppo.model.state_dict().items()}


def test_update_buffers_and_reports() -> None:
    config = PPOConfig(n_steps=256, batch_size=64, n_epochs=2)
    ppo = PPO(config, CARTPOLE_OBS, CARTPOLE_ACTIONS)
    feed = fed(ppo)
    batches = random_batches(0, 5, 60)
    for batch in batches[:4]:
        assert feed(batch) == 60
        assert not ppo.ready()
    feed(batches[4])
    assert ppo.ready() and ppo.buffered() == 300
    before = params_of(ppo)
    metrics = ppo.update()
    assert ppo.buffered() == 0 and not ppo.ready()
    for key in [
        "losses/policy",
        "losses/value",
        "losses/entropy",
        "losses/approx_kl",
        "losses/clip_fraction",
        "charts/learning_rate",
        "losses/explained_variance",
    ]:
        assert np.isfinite(metrics[key]), key
    assert metrics["charts/gradient_steps"] == 2 * (300 // 64)
    assert any(not torch.equal(before[k], v) for k, v in ppo.model.state_dict().items())
    assert ppo.variables()[1]["updates"] == 1


def test_the_spec_asks_for_logp_and_paces_n_steps_rows_per_version() -> None:
    ppo = PPO(PPOConfig(n_steps=512, batch_size=64), CARTPOLE_OBS, CARTPOLE_ACTIONS)
    spec = ppo.spec
    assert (spec.name, spec.on_policy, spec.data_kind, spec.extras) == (
        "ppo",
        True,
        "transitions",
        ("logp",),
    )
    assert spec.pacing_meta() == {"rows_per_version": 512}
    _, meta = ppo.variables()
    assert "rows_per_version" not in meta  # the service adds the spec's pacing
    assert published_meta(ppo) == {**meta, "rows_per_version": 512}


def test_batches_that_do_not_fit_the_job_are_refused_before_ppo() -> None:
    """The batch check (shared.algorithms.feed.BatchCheck): observation shape, action dtype,
    shape and range, and the logp extra PPO declares."""
    ppo = PPO(PPOConfig(), CARTPOLE_OBS, CARTPOLE_ACTIONS)
    feed = fed(ppo)
    good = random_batches(0, 1, 10)[0]
    with pytest.raises(DecodeError) as missing:
        feed(dataclasses.replace(good, extras={}))
    assert missing.value.reason == "schema" and "logp" in str(missing.value)
    bad = [
        dataclasses.replace(good, obs=good.obs[:, :3], next_obs=good.next_obs[:, :3]),
        dataclasses.replace(good, action=good.action + 2),
        dataclasses.replace(good, action=good.action.astype(np.float32)),
        dataclasses.replace(good, extras={"logp": np.full(10, np.nan, np.float32)}),
        dataclasses.replace(good, extras={"logp": np.zeros(5, np.float32)}),
    ]
    for batch in bad:
        with pytest.raises(ValueError):
            feed(batch)
    assert ppo.buffered() == 0
    assert feed(good) == 10 and ppo.buffered() == 10


def test_malformed_messages_are_refused_by_the_decoder() -> None:
    """What a message says wrong on its own - unequal rows, NaN, obs unlike next_obs - never
    reaches the batch check or PPO."""
    good = random_batches(0, 1, 10)[0]
    decode_message(encode_message(good), expected=TransitionBatch)
    cases = {
        "shape": [
            dataclasses.replace(good, action=good.action[:5]),
            dataclasses.replace(good, obs=good.obs[:, :3]),
        ],
        "nonfinite": [
            dataclasses.replace(good, reward=np.full(10, np.nan, np.float32)),
            dataclasses.replace(good, obs=np.full_like(good.obs, np.inf)),
        ],
    }
    for reason, batches in cases.items():
        for batch in batches:
            payloads = [encode_message_map(batch)]
            with contextlib.suppress(ValueError):  # unequal rows: a frame cannot even say it
                payloads.append(encode_message(batch))
            for payload in payloads:
                with pytest.raises(DecodeError) as refused:
                    decode_message(payload, expected=TransitionBatch)
                assert refused.value.reason == reason
    with pytest.raises(ValueError, match="rows"):
        encode_message(cases["shape"][0])


def test_box_actions_update_and_publish() -> None:
    ppo = PPO(
        PPOConfig(n_steps=128, batch_size=64, n_epochs=1, normalize_obs=True),
        CARTPOLE_OBS,
        BOX_ACTIONS,
    )
    feed = fed(ppo)
    for batch in random_batches(0, 2, 64, box=True):
        feed(batch)
    ppo.update()
    params, meta = ppo.variables()
    assert meta["action"] == {"kind": "box", "dim": 2, "low": [-2.0, -2.0], "high": [2.0, 2.0]}
    assert params["obs_norm/var"].shape == (4,) and ppo.obs_stats.count == 128
    policy = MlpPolicy.from_weights(params, meta)
    action, _ = policy.select_action(np.zeros(4), np.random.default_rng(0))
    assert np.asarray(action).shape == (2,)


def test_target_kl_stops_early_and_lr_anneals() -> None:
    config = PPOConfig(
        n_steps=128,
        batch_size=32,
        n_epochs=10,
        target_kl=1e-6,
        anneal_lr=True,
        total_steps=256,
        learning_rate=1e-2,
    )
    ppo = PPO(config, CARTPOLE_OBS, CARTPOLE_ACTIONS)
    feed = fed(ppo)
    rates = []
    for batches in (random_batches(0, 2, 64), random_batches(1, 2, 64)):
        for batch in batches:
            feed(batch)
        metrics = ppo.update()
        rates.append(metrics["charts/learning_rate"])
        assert metrics["charts/gradient_steps"] < 40
    assert rates == [pytest.approx(1e-2), pytest.approx(5e-3)]


def test_same_seed_same_result() -> None:
    config = PPOConfig(n_steps=128, batch_size=32, n_epochs=3, seed=5)
    runs = []
    for _ in range(2):
        ppo = PPO(config, CARTPOLE_OBS, CARTPOLE_ACTIONS)
        feed = fed(ppo)
        for batch in random_batches(0, 2, 64):
            feed(batch)
        runs.append((ppo.update(), params_of(ppo)))
    assert runs[0][0] == runs[1][0]
    assert all(torch.equal(runs[0][1][k], runs[1][1][k]) for k in runs[0][1])


@pytest.mark.parametrize("normalize_obs", [False, True])
def test_save_restore_round_trip(normalize_obs: bool) -> None:
    config = PPOConfig(n_steps=128, batch_size=32, n_epochs=3, normalize_obs=normalize_obs)
    first = PPO(config, CARTPOLE_OBS, CARTPOLE_ACTIONS)
    for batch in random_batches(0, 2, 64):
        fed(first)(batch)
    first.update()

    second = PPO(dataclasses.replace(config, seed=99), CARTPOLE_OBS, CARTPOLE_ACTIONS)
    second.restore(through_checkpoint(first))
    snapshot = first.save()

    for seed in (1, 2):
        metrics = []
        for ppo in (first, second):
            feed = fed(ppo)
            for batch in random_batches(seed, 2, 64):
                feed(batch)
            metrics.append(ppo.update())
        assert metrics[0] == metrics[1]
    a, b = params_of(first), params_of(second)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert first.updates == second.updates == 3
    np.testing.assert_array_equal(first.obs_stats.var, second.obs_stats.var)
    # save() is a snapshot: later updates do not change it.
    assert not all(torch.equal(snapshot["model"][k], a[k]) for k in a)


def test_restore_refuses_other_network() -> None:
    state = PPO(PPOConfig(), CARTPOLE_OBS, CARTPOLE_ACTIONS).save()
    other = PPO(PPOConfig(hidden_sizes=(32,)), CARTPOLE_OBS, CARTPOLE_ACTIONS)
    with pytest.raises(ValueError, match="hidden_sizes"):
        other.restore(state)


# -- learning CartPole -----------------------------------------------------------------------


def evaluate(policy: MlpPolicy, episodes: int) -> float:
    env = gymnasium.make("CartPole-v1")
    rng = np.random.default_rng(0)
    total = 0.0
    for k in range(episodes):
        obs, _ = env.reset(seed=10_000 + k)
        done = False
        while not done:
            action, _ = policy.select_action(obs, rng, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
    return total / episodes


def train_cartpole(config: PPOConfig, max_steps: int, target: float, n_actors: int = 2) -> int:
    """Two actors act from published weights and send batches; returns steps to ``target``."""
    envs = [gymnasium.make("CartPole-v1") for _ in range(n_actors)]
    rngs = [np.random.default_rng([config.seed, i]) for i in range(n_actors)]
    obs = [env.reset(seed=1000 * config.seed + i)[0] for i, env in enumerate(envs)]
    episode, step = [0] * n_actors, [0] * n_actors
    ppo = PPO(config, envs[0].observation_space, envs[0].action_space)
    feed = Fed(ppo, envs[0].observation_space, envs[0].action_space)
    policy = MlpPolicy.from_weights(*ppo.variables())
    rows: list[list[tuple]] = [[] for _ in range(n_actors)]
    steps = 0
    while steps < max_steps:
        for i, env in enumerate(envs):
            action, logp = policy.select_action(obs[i], rngs[i])
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rows[i].append(
                (obs[i], action, reward, next_obs, terminated, truncated, episode[i], step[i], logp)
            )
            steps += 1
            step[i] += 1
            obs[i] = next_obs
            if terminated or truncated:
                episode[i], step[i] = episode[i] + 1, 0
                obs[i], _ = env.reset()
            if len(rows[i]) == 128:  # an actor's batch size; batches interleave at the learner
                feed(to_batch(f"actor-{i}", rows[i]))
                rows[i] = []
        if ppo.buffered() + sum(map(len, rows)) >= config.n_steps:
            for i in range(n_actors):
                if rows[i]:
                    feed(to_batch(f"actor-{i}", rows[i]))
                    rows[i] = []
            ppo.update()
            policy = MlpPolicy.from_weights(*ppo.variables())
            if evaluate(policy, 10) >= target:
                return steps
    return -1


def to_batch(run_id: str, rows: list[tuple]) -> TransitionBatch:
    cols = list(zip(*rows, strict=True))
    return TransitionBatch(
        job_id="job",
        actor_id=run_id,
        run_id=run_id,
        seq=0,
        obs=np.array(cols[0], np.float32),
        action=np.array(cols[1], np.int64),
        reward=np.array(cols[2], np.float32),
        next_obs=np.array(cols[3], np.float32),
        terminated=np.array(cols[4], bool),
        truncated=np.array(cols[5], bool),
        episode_id=np.array(cols[6], np.int64),
        step_index=np.array(cols[7], np.int64),
        policy_version=np.zeros(len(rows), np.int64),
        extras={"logp": np.array(cols[8], np.float32)},
    )


def test_learns_cartpole() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        steps = train_cartpole(PPOConfig(seed=0), max_steps=150_000, target=450.0)
        assert 0 < steps <= 150_000, "no mean eval return >= 450 within 150k steps"
    finally:
        torch.set_num_threads(threads)
