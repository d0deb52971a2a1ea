"""Replay Q-learning: the sparse table and its wire forms, the update maths, lessons, deltas."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pydantic
import pytest

from services.common.jobs import DropCounter
from services.common.weights import WeightsFollower
from shared.algorithms.replay_q import (
    ReplayQ,
    ReplayQConfig,
    StateEpisode,
    q_update,
    replay_backward,
)
from shared.bus import keys, qos
from shared.bus.codec import DecodeError
from shared.bus.memory import InMemoryBus
from shared.bus.messages import (
    TransitionBatch,
    Weights,
    WeightsDelta,
    decode_message,
    encode_message,
)
from shared.lessons import Episode
from shared.policies.q_table import (
    SparseQTable,
    apply_delta,
    initial_q,
    sigmoid_action_probs,
)
from tests.fakes import Fed, TransitionRows

# A chain of 6 states: 0 is the start, 5 the goal; action 1 moves right, action 0 left.
N, GOAL, GAMMA = 6, 5, 0.9
# Its spaces: the position as a one-entry observation (its bounds are not checked), two moves.
OBS_SPACE = gym.spaces.Box(0.0, GOAL, (1,), np.float32)
ACTIONS = gym.spaces.Discrete(2)


def chain_index(obs: np.ndarray) -> np.ndarray:
    return np.asarray(obs, np.float32).reshape(len(obs), -1)[:, 0].astype(np.int64)


def chain_episode(actions: list[int], episode_id: int = 0, start: int = 0) -> TransitionRows:
    obs, next_obs, rewards, terminated = [], [], [], []
    s = start
    for a in actions:
        s2 = min(GOAL, s + 1) if a == 1 else max(0, s - 1)
        obs.append([s])
        next_obs.append([s2])
        rewards.append(10.0 if s2 == GOAL else -1.0)
        terminated.append(s2 == GOAL)
        s = s2
        if s == GOAL:
            break
    n = len(obs)
    truncated = [False] * n
    if not terminated[-1]:
        truncated[-1] = True
    return TransitionRows(
        np.asarray(obs, np.float32),
        np.asarray(actions[:n], np.int64),
        np.asarray(rewards, np.float32),
        np.asarray(next_obs, np.float32),
        np.asarray(terminated),
        np.asarray(truncated),
        np.full(n, episode_id, np.int64),
        np.arange(n, dtype=np.int64),
    )


def make_learner(**config) -> ReplayQ:
    cfg = ReplayQConfig(**{"gamma": GAMMA, "seed": 3, **config})
    return ReplayQ(cfg, N, 2, chain_index, "chain")


def fed(learner: ReplayQ) -> Fed:
    """The learner service's way into ``learner``: the batch check, and whole episodes only
    (shared.algorithms.feed.EpisodeAssembler)."""
    return Fed(learner, OBS_SPACE, ACTIONS)


def piece(rows: TransitionRows, part: slice) -> TransitionRows:
    arrays = [f.name for f in dataclasses.fields(rows) if f.name not in ("run_id", "extras")]
    return dataclasses.replace(rows, **{k: getattr(rows, k)[part] for k in arrays})


def test_initial_values_are_a_pure_function_of_seed_and_row():
    rows = np.arange(1000)
    a, b = initial_q(7, rows, 3), initial_q(7, rows, 3)
    assert a.dtype == np.float32 and a.shape == (1000, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, initial_q(8, rows, 3))
    assert a.min() >= -1.0 and a.max() < 1.0
    assert abs(float(a.mean())) < 0.05 and 0.3 < float(a.std()) < 0.7  # uniform(-1, 1): sd 0.577
    np.testing.assert_array_equal(initial_q(7, rows[500:501], 3)[0], a[500])


def test_snapshot_and_delta_reproduce_the_table():
    table = SparseQTable(100, 3, init_seed=1)
    table.set(5, 1, 2.5)
    table.set(9, 0, -3.0)
    snap = table.snapshot()
    table.mark_published()
    table.set(9, 2, 4.0)
    table.set(50, 1, 1.0)
    delta = table.delta()
    assert delta["rows"].tolist() == [9, 50]
    meta = {"n_states": 100, "n_actions": 3}
    merged = apply_delta(snap, delta, meta)
    other = SparseQTable(100, 3, init_seed=1)
    other.load(merged)
    for state in range(100):
        np.testing.assert_allclose(other.row(state), table.row(state), rtol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        apply_delta(snap, {"rows": np.array([100]), "values": np.zeros((1, 3))}, meta)
    with pytest.raises(ValueError, match="NaN"):
        other.merge({"rows": np.array([1]), "values": np.full((1, 3), np.nan)})


def test_q_update_bootstraps_only_when_not_terminated():
    table = SparseQTable(N, 2, init_seed=0)
    table.set(2, 0, 4.0)
    table.set(2, 1, 6.0)
    table.set(1, 1, 0.0)
    q_update(table, 1, 1, -1.0, 2, False, learning_rate=1.0, gamma=GAMMA)
    assert table.row(1)[1] == pytest.approx(-1.0 + GAMMA * 6.0)
    q_update(table, 1, 1, -1.0, 2, True, learning_rate=1.0, gamma=GAMMA)
    assert table.row(1)[1] == pytest.approx(-1.0)


def test_backward_replay_carries_the_goal_back_in_one_pass():
    table = SparseQTable(N, 2, init_seed=0)
    for s in range(N):
        table.set(s, 0, 0.0)
        table.set(s, 1, 0.0)
    batch = chain_episode([1] * 5)
    learner = make_learner()
    episode = learner._to_states(
        batch.obs, batch.action, batch.reward, batch.next_obs, batch.terminated
    )
    replay_backward(table, episode, learning_rate=1.0, gamma=GAMMA)
    exact = [10.0 * GAMMA ** (4 - s) - sum(GAMMA**k for k in range(4 - s)) for s in range(5)]
    np.testing.assert_allclose([table.row(s)[1] for s in range(5)], exact, rtol=1e-9)


def test_learner_finds_the_optimal_chain_policy_from_exploration():
    learner = make_learner(epsilon_start=1.0, epsilon_decay=0.9, memory_episodes=10)
    feed = fed(learner)
    rng = np.random.default_rng(0)
    for episode_id in range(60):
        actions = [int(a) for a in rng.integers(0, 2, size=30)]
        feed(chain_episode(actions, episode_id))
        assert learner.ready()
        metrics = learner.update()
    assert not learner.ready()
    assert metrics["charts/epsilon"] == pytest.approx(0.02)  # at its floor
    greedy = [learner.greedy_action(np.array([s], np.float32)) for s in range(GOAL)]
    assert greedy == [1] * GOAL
    # The values converge to the optimal Q of the deterministic chain.
    optimal = [10.0 * GAMMA ** (4 - s) - sum(GAMMA**k for k in range(4 - s)) for s in range(5)]
    np.testing.assert_allclose([learner.table.row(s)[1] for s in range(5)], optimal, atol=0.5)


def test_the_spec_asks_for_whole_episodes_and_pushes_deltas():
    spec = make_learner(episodes_per_update=3).spec
    assert (spec.name, spec.on_policy, spec.data_kind, spec.deltas) == (
        "replay_q",
        False,
        "episodes",
        True,
    )
    assert spec.pacing is None and spec.pacing_meta() == {}


def test_an_episode_split_over_batches_is_reassembled_in_step_order():
    whole = chain_episode([1, 1, 0, 1, 1, 1, 1])
    first, second = piece(whole, slice(4, None)), piece(whole, slice(None, 4))
    learner = make_learner()
    feed = fed(learner)
    assert feed(first) == 3  # the end arrives first: the episode is complete only with both
    assert learner.ready()  # ... but the ending row closes what it has
    assert learner._complete[0].state.tolist() == chain_index(whole.obs[4:]).tolist()
    learner2 = make_learner()
    feed2 = fed(learner2)
    assert feed2(piece(second, slice(2, None))) == 0  # the middle first, then the start
    assert feed2(piece(second, slice(None, 2))) == 0
    assert not learner2.ready() and len(learner2._complete) == 0
    assert feed2(first) == len(whole.reward)
    assert learner2.ready()
    (episode,) = learner2._complete
    assert len(episode) == len(whole.reward)
    assert episode.state.tolist() == chain_index(whole.obs).tolist()
    assert episode.action.tolist() == whole.action.tolist()
    assert episode.next_state.tolist() == chain_index(whole.next_obs).tolist()


def test_episodes_of_two_actors_are_reassembled_apart():
    learner = make_learner()
    feed = fed(learner)
    mine = chain_episode([1, 1, 1, 1, 1], episode_id=0)
    theirs = dataclasses.replace(chain_episode([0, 1, 0], episode_id=0, start=2), run_id="other")
    assert feed(piece(mine, slice(None, 2))) == 0
    assert feed(piece(theirs, slice(None, 1))) == 0
    assert feed(piece(theirs, slice(1, None))) == 3
    assert feed(piece(mine, slice(2, None))) == 5
    assert [e.state.tolist() for e in learner._complete] == [[2, 1, 2], [0, 1, 2, 3, 4]]


def test_batches_that_do_not_fit_the_spaces_are_refused_by_the_check():
    learner = make_learner()
    feed = fed(learner)
    batch = chain_episode([1, 1])
    batch.action = np.array([0, 5])
    with pytest.raises(ValueError, match="out of range"):
        feed(batch)
    batch = chain_episode([1, 1])
    batch.action = np.array([0.0, 1.0], np.float32)
    with pytest.raises(ValueError, match="expected int"):
        feed(batch)
    batch = chain_episode([1, 1, 1])
    with pytest.raises(ValueError, match="obs"):  # not even its start is held
        feed(dataclasses.replace(piece(batch, slice(None, 2)), obs=np.zeros((2, 2), np.float32)))
    assert len(feed.feed.episodes) == 0 and not learner.ready()


def test_obs_that_are_no_state_are_refused_by_the_learner_whole():
    learner = make_learner()
    feed = fed(learner)
    batch = chain_episode([1, 1])
    batch.obs = np.array([[0], [99]], np.float32)
    with pytest.raises(ValueError, match="states"):
        feed(batch)
    batch = chain_episode([1, 1, 1], episode_id=1)
    batch.next_obs = np.array([[1], [2], [-1]], np.float32)
    assert feed(piece(batch, slice(None, 2))) == 0  # held until its episode ends, then refused
    with pytest.raises(ValueError, match="next_obs do not map to states"):
        feed(piece(batch, slice(2, None)))
    assert len(feed.feed.episodes) == 0 and not learner.ready() and not learner._complete
    assert not learner.table.written  # nothing learnt from either


def test_a_nan_reward_is_refused_by_the_decoder():
    batch = chain_episode([1, 1])
    TransitionBatch.from_map(batch.as_batch().to_map())
    batch.reward = np.array([np.nan, 1.0], np.float32)
    with pytest.raises(DecodeError) as refused:
        decode_message(encode_message(batch.as_batch()))
    assert refused.value.reason == "nonfinite" and "reward" in str(refused.value)


def test_lessons_seed_the_table_before_learning():
    lesson_batch = chain_episode([1] * 5)
    lesson = Episode(
        lesson_batch.obs,
        lesson_batch.action,
        lesson_batch.reward.astype(float),
        lesson_batch.next_obs,
        lesson_batch.terminated,
        lesson_batch.truncated,
    )
    cfg = ReplayQConfig(gamma=GAMMA, lessons=1, lesson_replays=20, seed=3)
    learner = ReplayQ(cfg, N, 2, chain_index, "chain", [lesson])
    assert [learner.greedy_action(np.array([s], np.float32)) for s in range(GOAL)] == [1] * GOAL
    assert learner.lessons and isinstance(learner.lessons[0], StateEpisode)


def test_config_rejects_unknown_and_bad_values():
    with pytest.raises((pydantic.ValidationError, TypeError)):
        ReplayQConfig(learning_rat=0.1)  # type: ignore[call-arg]
    with pytest.raises(pydantic.ValidationError):
        ReplayQConfig(gamma=1.0)
    with pytest.raises(pydantic.ValidationError):
        ReplayQConfig(epsilon_start=1.5)


def test_save_restore_round_trip_continues_identically():
    a = make_learner(epsilon_start=1.0)
    feed = fed(a)
    rng = np.random.default_rng(1)
    for episode_id in range(5):
        feed(chain_episode([int(x) for x in rng.integers(0, 2, 20)], episode_id))
        a.update()
    b = make_learner(epsilon_start=1.0)
    b.restore(a.save())
    follow_up = chain_episode([1, 0, 1, 1, 1, 1, 1], 99)
    for learner in (a, b):
        fed(learner)(follow_up)
        learner.update()
    assert a.variables()[1] == b.variables()[1]
    for key in ("rows", "values"):
        np.testing.assert_array_equal(a.variables()[0][key], b.variables()[0][key])
    with pytest.raises(ValueError, match="format"):
        b.restore({"format": "other"})


def test_sigmoid_rule_prefers_the_best_action_at_any_scale():
    for scale in (1.0, 100.0):
        probs = sigmoid_action_probs(np.array([1.0, 3.0, 0.0]) * scale, temperature=scale)
        assert probs.argmax() == 1 and probs.sum() == pytest.approx(1.0)
        assert probs[1] > probs[0] > probs[2]


def _weights(version: int, params: dict, meta: dict) -> Weights:
    return Weights(
        job_id="j", learner_id="l", seq=version, version=version, params=params, meta=meta
    )


def test_delta_message_round_trip_and_validation():
    delta = WeightsDelta(
        job_id="j",
        learner_id="l",
        seq=3,
        version=4,
        base_version=3,
        params={"rows": np.array([1, 2]), "values": np.zeros((2, 3), np.float32)},
        meta={"family": "q_table"},
    )
    back = decode_message(encode_message(delta), expected=WeightsDelta)
    assert back.base_version == 3 and back.params["rows"].tolist() == [1, 2]
    bad = dataclasses.replace(delta, base_version=4)
    with pytest.raises(DecodeError):
        decode_message(encode_message(bad))


def test_follower_applies_deltas_and_recovers_from_a_missed_one():
    bus = InMemoryBus()
    meta = {"family": "q_table", "n_states": 100, "n_actions": 3}
    table = SparseQTable(100, 3, init_seed=0)
    table.set(1, 0, 1.0)
    latest = {"payload": encode_message(_weights(0, table.snapshot(), meta))}
    handle = bus.serve(
        keys.weights_latest("j"), lambda sel: [(keys.weights_latest("j"), latest["payload"])]
    )
    pub = bus.publisher(keys.weights("j"), qos.WEIGHTS)
    drops = DropCounter()
    bus.declare_alive(keys.job_member("j", "learner", "l"))  # followers heed the job's learner
    follower = WeightsFollower(bus, "j", drops)
    follower.require(2.0)
    assert follower.current is not None and follower.current.version == 0

    def push(version: int, base: int) -> None:
        table.mark_published()
        table.set(version + 10, 1, float(version))
        delta = WeightsDelta(
            job_id="j",
            learner_id="l",
            seq=version,
            version=version,
            base_version=base,
            params=table.delta(),
            meta=meta,
        )
        latest["payload"] = encode_message(_weights(version, table.snapshot(), meta))
        pub.put(encode_message(delta))

    push(1, 0)
    assert follower.poll() and follower.current.version == 1
    assert follower.current.params["rows"].tolist() == [1, 11]
    push(2, 1)
    push(3, 2)
    follower._inbox.drain()  # lose both deltas on the way
    push(4, 3)  # starts from a version the follower never saw: it must query the whole table
    assert follower.poll() and follower.current.version == 4
    assert follower.current.params["rows"].tolist() == [1, 11, 12, 13, 14]
    follower.close()
    handle.close()
