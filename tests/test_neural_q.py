"""Neural replay Q: the TD target and Huber step, a chain MDP against exact Q*, the published
numpy policy against the torch net, lessons, exploration decay and save/restore."""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Iterator

import gymnasium
import numpy as np
import pydantic
import pytest
import torch
from torch import nn

from shared.algorithms.dqn_math import Minibatch, td_loss, td_target
from shared.algorithms.neural_q import NeuralQ, NeuralQConfig, build_neural_q
from shared.algorithms.registry import TaskContext, validate_algorithm
from shared.algorithms.replay_buffer import sample_indices
from shared.bus.codec import DecodeError
from shared.bus.messages import TransitionBatch
from shared.lessons import Episode
from shared.policies.loading import policy_from_weights
from shared.policies.mlp_q import MlpQPolicy
from shared.tasks import get_task
from tests.fakes import Fed, TransitionRows


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    """Tiny nets: a second intra-op thread only adds waiting, badly so on a loaded machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- a chain MDP: positions 0..4, actions 0 (left, floored at 0) and 1 (right); stepping onto 4
# ends the episode with +1, every other step costs 0.1. One-hot observations.
N_POS, GOAL, STEP_COST, GAMMA = 5, 4, -0.1, 0.9
OBS_SPACE = gymnasium.spaces.Box(0.0, 1.0, (N_POS,), np.float32)
ACTIONS = gymnasium.spaces.Discrete(2)


def fed(learner: NeuralQ) -> Fed:
    """The learner service's way into ``learner``: the batch check, and whole episodes only
    (shared.algorithms.feed.EpisodeAssembler)."""
    return Fed(learner, OBS_SPACE, ACTIONS)


def one_hot(s: int) -> np.ndarray:
    return np.eye(N_POS, dtype=np.float32)[s]


def chain_step(s: int, a: int) -> tuple[int, float, bool]:
    nxt = min(s + 1, GOAL) if a == 1 else max(s - 1, 0)
    return nxt, (1.0 if nxt == GOAL else STEP_COST), nxt == GOAL


def exact_q() -> np.ndarray:
    v = np.zeros(N_POS)
    for _ in range(200):
        q = np.array(
            [
                [
                    r + (0.0 if done else GAMMA * v[n])
                    for n, r, done in (chain_step(s, a) for a in (0, 1))
                ]
                for s in range(GOAL)
            ]
        )
        v[:GOAL] = q.max(axis=1)
    return q


def chain_episode(rng: np.random.Generator, episode_id: int, max_steps: int = 8) -> TransitionRows:
    """A uniformly random walk from a random start, truncated after ``max_steps``."""
    s = int(rng.integers(GOAL))
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "reward", "next_obs", "term")}
    for _ in range(max_steps):
        a = int(rng.integers(2))
        nxt, r, done = chain_step(s, a)
        for k, v in zip(rows, (one_hot(s), a, r, one_hot(nxt), done), strict=True):
            rows[k].append(v)
        s = nxt
        if done:
            break
    n = len(rows["reward"])
    truncated = np.zeros(n, bool)
    truncated[-1] = not rows["term"][-1]
    episode, steps = np.full(n, episode_id, np.int64), np.arange(n, dtype=np.int64)
    return TransitionRows(
        np.stack(rows["obs"]),
        np.array(rows["action"], np.int64),
        np.array(rows["reward"], np.float32),
        np.stack(rows["next_obs"]),
        np.array(rows["term"], bool),
        truncated,
        episode,
        steps,
    )


def chain_config(**overrides: object) -> NeuralQConfig:
    values: dict = dict(
        obs_start=0,
        hidden_sizes=(32,),
        reward_scale=1.0,
        learning_rate=3e-3,
        batch_size=32,
        learning_starts=32,
        gradient_steps=20,
        target_update_every=50,
        buffer_capacity=5000,
        seed=1,
    )
    values.update(overrides)
    return NeuralQConfig(**values)


def chain_learner(**overrides: object) -> NeuralQ:
    return NeuralQ(chain_config(**overrides), N_POS, 2, "chain")


def train(learner: NeuralQ, rng: np.random.Generator, episodes: int, first_id: int = 0) -> list:
    metrics, feed = [], fed(learner)
    for i in range(episodes):
        feed(chain_episode(rng, first_id + i))
        assert learner.ready()
        metrics.append(learner.update())
    return metrics


# -- config ----------------------------------------------------------------------------------


def test_config_rejects_unknown_keys_and_bad_values() -> None:
    with pytest.raises(pydantic.ValidationError):
        NeuralQConfig(learning_rat=1e-3)  # type: ignore[call-arg]
    for bad in (
        {"gamma": 1.0},
        {"hidden_sizes": (0,)},
        {"batch_size": 0},
        {"obs_start": 5, "obs_stop": 5},
        {"lesson_fraction": 1.5},
        {"reward_scale": 0.0},
        {"learning_starts": 0},
    ):
        with pytest.raises(pydantic.ValidationError):
            NeuralQConfig(**bad)
    with pytest.raises(ValueError, match="algorithm.config.bogus"):
        validate_algorithm("neural_q", {"bogus": 1})
    assert validate_algorithm("neural_q", {}, seed=4).seed == 4


def test_build_checks_spaces_and_obs_slice() -> None:
    context = TaskContext(get_task("cartpole"), {}, 0)
    box = gymnasium.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
    actions = gymnasium.spaces.Discrete(2)
    with pytest.raises(ValueError, match="obs slice"):
        build_neural_q(NeuralQConfig(), box, actions, context)  # default slice starts at 9
    learner = build_neural_q(NeuralQConfig(obs_start=1, obs_stop=3), box, actions, context)
    assert learner.input_dim == 2 and learner.variables()[1]["task"] == "cartpole"
    with pytest.raises(ValueError, match="Discrete"):
        build_neural_q(NeuralQConfig(obs_start=0), box, box, context)


# -- ingesting -------------------------------------------------------------------------------


def test_the_spec_takes_transitions_as_they_come_unpaced() -> None:
    spec = chain_learner().spec
    assert spec.data_kind == "transitions" and not spec.on_policy and spec.pacing is None
    assert not spec.deltas and spec.extras == ()


def test_batches_that_do_not_fit_the_spaces_are_refused_and_nothing_is_kept() -> None:
    learner = chain_learner()
    feed = fed(learner)
    good = chain_episode(np.random.default_rng(0), 0)
    n = len(good.reward)
    bad_batches = [
        dataclasses.replace(good, action=good.action[:, None]),
        dataclasses.replace(good, action=good.action.astype(np.float32)),
        dataclasses.replace(good, action=np.full(n, 2)),
        dataclasses.replace(good, obs=good.obs[:, :3], next_obs=good.next_obs[:, :3]),
        dataclasses.replace(good, obs=good.obs[:, :3]),
    ]
    for batch in bad_batches:
        with pytest.raises(ValueError):
            feed(batch)
    assert len(learner.buffer) == 0 and not learner.ready()
    assert feed(good) == n and len(learner.buffer) == n and learner.ready()


def test_malformed_messages_are_refused_by_the_decoder() -> None:
    good = chain_episode(np.random.default_rng(0), 0)
    n = len(good.reward)
    TransitionBatch.from_map(good.as_batch().to_map())
    nan_reward = np.where(np.arange(n) == 0, np.nan, good.reward)
    cases = [
        (dataclasses.replace(good, reward=nan_reward), "nonfinite"),
        (dataclasses.replace(good, next_obs=np.full_like(good.next_obs, np.inf)), "nonfinite"),
        (dataclasses.replace(good, terminated=good.terminated[:-1]), "shape"),
        (dataclasses.replace(good, terminated=good.terminated.astype(np.int64)), "schema"),
    ]
    for rows, reason in cases:
        with pytest.raises(DecodeError) as refused:
            TransitionBatch.from_map(rows.as_batch().to_map())
        assert refused.value.reason == reason


def test_rows_are_stored_as_they_come_and_an_episode_cut_over_batches_counts_once() -> None:
    learner = chain_learner()
    feed = fed(learner)
    episode = chain_episode(np.random.default_rng(2), 0)
    n = len(episode.reward)
    assert n > 2
    arrays = [f.name for f in dataclasses.fields(episode) if f.name not in ("run_id", "extras")]
    head = dataclasses.replace(episode, **{k: getattr(episode, k)[:2] for k in arrays})
    tail = dataclasses.replace(episode, **{k: getattr(episode, k)[2:] for k in arrays})
    assert feed(head) == 2 and len(learner.buffer) == 2 and not learner.ready()
    assert feed(tail) == n - 2 and len(learner.buffer) == n and learner.ready()
    np.testing.assert_array_equal(learner.buffer.data.obs[:n], episode.obs)
    metrics = learner.update()
    assert metrics["charts/train_length"] == n
    assert metrics["charts/train_return"] == pytest.approx(float(episode.reward.sum()))


def test_truncated_rows_are_stored_as_bootstrapping() -> None:
    learner = chain_learner()
    batch = TransitionRows(
        np.stack([one_hot(0), one_hot(3)]),
        np.array([0, 1]),
        np.array([STEP_COST, 1.0], np.float32),
        np.stack([one_hot(0), one_hot(4)]),
        np.array([False, True]),
        np.array([True, False]),
        np.array([0, 1]),
        np.array([7, 2]),
        run_id="r",
    )
    assert fed(learner)(batch) == 2  # the last rows of two episodes: each ends one
    np.testing.assert_array_equal(learner.buffer.data.terminated[:2], [False, True])
    assert learner.pending_episodes == 2


# -- the maths -------------------------------------------------------------------------------


def test_td_target_bootstraps_unless_terminated() -> None:
    reward = torch.tensor([1.0, 1.0])
    next_q_target = torch.tensor([[2.0, 3.0], [2.0, 3.0]])
    terminated = torch.tensor([False, True])  # row 0 may be a truncated step: it bootstraps
    torch.testing.assert_close(
        td_target(reward, next_q_target, terminated, 0.5), torch.tensor([2.5, 1.0])
    )
    next_q_online = torch.tensor([[5.0, 0.0], [5.0, 0.0]])  # double DQN: online picks action 0
    torch.testing.assert_close(
        td_target(reward, next_q_target, terminated, 0.5, next_q_online), torch.tensor([2.0, 1.0])
    )


def test_td_loss_is_the_huber_loss() -> None:
    net = nn.Linear(1, 2)
    with torch.no_grad():
        net.weight.zero_()
        net.bias.copy_(torch.tensor([0.0, 3.0]))
    mb = Minibatch(
        torch.zeros(2, 1),
        torch.tensor([0, 1]),
        torch.tensor([0.5, 0.0]),
        torch.zeros(2, 1),
        torch.tensor([True, True]),
    )
    loss, td_error, q = td_loss(net, net, mb, 0.9, huber_delta=1.0, double_q=False)
    # errors 0.5 and -3: 0.5 * 0.5^2 and 1 * (3 - 0.5), averaged
    assert float(loss.detach()) == pytest.approx((0.125 + 2.5) / 2)
    torch.testing.assert_close(td_error, torch.tensor([0.5, -3.0]))
    torch.testing.assert_close(q, torch.tensor([0.0, 3.0]))


def test_sample_indices_mixes_lessons_as_asked() -> None:
    rng = np.random.default_rng(0)
    own, lesson = sample_indices(rng, 100, 10, 8, 0.25)
    assert len(own) == 6 and len(lesson) == 2 and lesson.max() < 10
    own, lesson = sample_indices(rng, 0, 10, 8, 0.25)  # no own data yet: all lessons
    assert len(own) == 0 and len(lesson) == 8
    own, lesson = sample_indices(rng, 90, 10, 4000, None)  # uniform over both
    assert 300 < len(lesson) < 500 and own.max() < 90


# -- learning --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained_chain() -> NeuralQ:
    learner = chain_learner()
    train(learner, np.random.default_rng(0), 80)
    return learner


def test_chain_learns_exact_q_and_goes_right(trained_chain: NeuralQ) -> None:
    obs = np.stack([one_hot(s) for s in range(GOAL)])
    q = trained_chain.q_values(obs)
    np.testing.assert_allclose(q, exact_q(), atol=0.02)
    assert [trained_chain.greedy_action(o) for o in obs] == [1] * GOAL


def test_published_policy_matches_the_torch_net(trained_chain: NeuralQ) -> None:
    params, meta = trained_chain.variables()
    policy = policy_from_weights(params, meta)
    assert isinstance(policy, MlpQPolicy)
    obs = np.random.default_rng(1).normal(size=(16, N_POS)).astype(np.float32)
    np.testing.assert_allclose(
        policy.q_values(obs), trained_chain.q_values(obs), rtol=1e-5, atol=1e-5
    )
    for o in obs:
        assert policy.select_action(o, np.random.default_rng(0), deterministic=True) == (
            trained_chain.greedy_action(o),
            0.0,
        )


def test_published_policy_scales_and_checks() -> None:
    learner = NeuralQ(
        NeuralQConfig(
            obs_start=2, obs_stop=5, obs_scale=0.5, reward_scale=0.01, hidden_sizes=(8, 4)
        ),
        7,
        3,
        "t",
    )
    params, meta = learner.variables()
    policy = MlpQPolicy.from_weights(params, meta)
    obs = np.random.default_rng(2).normal(size=(5, 7)).astype(np.float32)
    np.testing.assert_allclose(policy.q_values(obs), learner.q_values(obs), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(
        policy.q_values(obs[0]), learner.q_values(obs[0])[0], rtol=1e-5, atol=1e-3
    )
    with pytest.raises(ValueError, match="has shape"):
        MlpQPolicy.from_weights({**params, "q/w1": params["q/w1"][:, :2]}, meta)
    with pytest.raises(ValueError, match="unexpected"):
        MlpQPolicy.from_weights({**params, "q/w9": params["q/w0"]}, meta)
    with pytest.raises(ValueError, match=r"slice \[2:9\]"):
        MlpQPolicy.from_weights(params, {**meta, "obs_stop": 9})
    with pytest.raises(ValueError, match="epsilon"):
        MlpQPolicy.from_weights(params, {**meta, "epsilon": 2.0})
    with pytest.raises(ValueError, match="obs has shape"):
        policy.q_values(np.zeros(6))


def test_epsilon_decays_per_finished_episode() -> None:
    learner = chain_learner(episodes_per_update=2, gradient_steps=1)
    feed = fed(learner)
    rng = np.random.default_rng(3)
    assert learner.variables()[1]["epsilon"] == pytest.approx(0.3)
    feed(chain_episode(rng, 0))
    assert not learner.ready()
    for i in (1, 2):
        feed(chain_episode(rng, i))
    assert learner.ready()
    metrics = learner.update()
    assert not learner.ready() and learner.episodes_trained == 3
    assert learner.variables()[1]["epsilon"] == pytest.approx(0.3 * 0.98**3)
    assert metrics["charts/epsilon"] == pytest.approx(0.3 * 0.98**3)
    assert all(k.startswith(("losses/", "charts/")) for k in metrics)


def test_lessons_are_pretrained_and_never_evicted() -> None:
    rng = np.random.default_rng(4)
    teach = [chain_episode(rng, i) for i in range(3)]
    lessons = [
        Episode(b.obs, b.action, b.reward.astype(np.float64), b.next_obs, b.terminated, b.truncated)
        for b in teach
    ]
    config = chain_config(buffer_capacity=10, lesson_pretrain_steps=30, lesson_fraction=0.5)
    learner = NeuralQ(config, N_POS, 2, "chain", lessons)
    untaught = NeuralQ(chain_config(buffer_capacity=10), N_POS, 2, "chain")
    assert learner.total_gradient_steps == 30 and untaught.total_gradient_steps == 0
    n_lessons = sum(len(b.reward) for b in teach)
    train(learner, rng, 10, first_id=10)
    assert len(learner.lessons) == n_lessons and len(learner.buffer) == 10
    np.testing.assert_array_equal(learner.lessons.action, np.concatenate([b.action for b in teach]))


# -- checkpointing ---------------------------------------------------------------------------


def test_save_restore_continues_identically() -> None:
    original = chain_learner(buffer_capacity=50)  # small: the ring has wrapped by the save
    train(original, np.random.default_rng(5), 12)
    buffer = io.BytesIO()
    torch.save(original.save(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    resumed = chain_learner(buffer_capacity=50)
    resumed.restore(state)
    metrics = [
        train(learner, np.random.default_rng(6), 5, first_id=100) for learner in (original, resumed)
    ]
    assert metrics[0] == metrics[1]
    for (k, a), (_, b) in zip(
        original.variables()[0].items(), resumed.variables()[0].items(), strict=True
    ):
        np.testing.assert_array_equal(a, b, err_msg=k)
    assert original.variables()[1] == resumed.variables()[1]


def test_restore_rejects_other_states() -> None:
    state = chain_learner().save()
    with pytest.raises(ValueError, match="format"):
        chain_learner().restore({**state, "format": "zenrl.ppo/1"})
    with pytest.raises(ValueError, match="hidden_sizes"):
        chain_learner(hidden_sizes=(16,)).restore(state)
