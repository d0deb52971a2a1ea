"""The in-process training loop (shared/algorithms/loop.py): what reaches the learner, when it
updates, and how an episode's actions are seeded."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from shared.algorithms.loop import TrainingLoop
from shared.algorithms.ppo import PPO, PPOConfig


def cartpole() -> gym.Env:
    return gym.make("CartPole-v1")


def ppo(env: gym.Env, n_steps: int = 64) -> PPO:
    config = PPOConfig(n_steps=n_steps, batch_size=32, n_epochs=1, seed=0)
    return PPO(config, env.observation_space, env.action_space)


def test_whole_episodes_go_as_one_batch_each_and_cut_ones_as_several() -> None:
    env = cartpole()
    whole = TrainingLoop(env, ppo(env, n_steps=10_000), np.random.default_rng(0), None)
    played = whole.run(5, iter(range(5)))
    assert whole.seq == 5 and whole.learner.buffered() == sum(e.length for e in played)
    cut = TrainingLoop(env, ppo(env, n_steps=10_000), np.random.default_rng(0), 8)
    played = cut.run(5, iter(range(5)))
    assert cut.seq == sum(-(-e.length // 8) for e in played)
    env.close()


def test_the_learner_updates_as_soon_as_it_is_ready_and_the_next_batch_plays_the_new_version() -> (
    None
):
    env = cartpole()
    loop = TrainingLoop(env, ppo(env, n_steps=64), np.random.default_rng(1), 16)
    played = loop.run(12, iter(range(12)))
    rows = sum(e.length for e in played)
    assert len(loop.updates) == loop.version >= rows // 80  # 64 rows, and at most a batch more
    assert [u.version for u in loop.updates] == list(range(1, loop.version + 1))
    assert all(
        a.policy_version <= b.policy_version for a, b in zip(played, played[1:], strict=False)
    )
    assert played[-1].policy_version <= loop.version
    env.close()


def test_an_episode_given_its_own_generator_plays_the_same_whatever_the_loops() -> None:
    env = cartpole()
    first = TrainingLoop(env, ppo(env, 10_000), np.random.default_rng(1), 32)
    second = TrainingLoop(env, ppo(env, 10_000), np.random.default_rng(2), 32)
    same = [loop.episode(7, np.random.default_rng(99)) for loop in (first, second)]
    assert same[0].length == same[1].length and same[0].episode_return == same[1].episode_return
    # The loops' own generators differ, and so do the episodes they play.
    apart = [[loop.episode(seed).length for seed in range(7, 12)] for loop in (first, second)]
    assert apart[0] != apart[1]
    env.close()


def test_whole_episodes_need_a_time_limit_and_a_batch_a_row() -> None:
    env = cartpole().unwrapped
    with pytest.raises(ValueError, match="time limit"):
        TrainingLoop(env, ppo(env), np.random.default_rng(0), None)
    with pytest.raises(ValueError, match="at least 1"):
        TrainingLoop(env, ppo(env), np.random.default_rng(0), 0)
