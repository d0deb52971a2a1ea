"""gymnasium's check_env on every env id zenrl registers, as ``gym.make`` returns it: with the
time limit and wrappers of its registration, not only the unwrapped env (a TimeLimit of 1 on an
env that terminates its one step itself made every tetherball turn terminated *and* truncated)."""

from __future__ import annotations

import gymnasium as gym
import pytest

import shared.tasks  # noqa: F401 - registers every task's env ids
from tests.fakes import check_env_without_warnings

ZENRL_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("zenrl/"))


def test_every_task_registers_its_env() -> None:
    assert len(ZENRL_IDS) >= 5, ZENRL_IDS


# The warnings each env's own check_env test allows too.
ALLOWED = {
    "zenrl/Emitter-v0": ("observation space minimum", "observation space maximum"),
    "zenrl/Tetherball-v0": ("symmetric and normalized",),
}

# gymnasium's mountain car renders with pygame (gymnasium[classic_control]), not a zenrl package.
NO_RENDER_CHECK = {"zenrl/MountainCar-v0"}


@pytest.mark.parametrize("env_id", ZENRL_IDS)
def test_check_env_on_the_registered_env(env_id: str) -> None:
    check_env_without_warnings(
        env_id,
        allow=ALLOWED.get(env_id, ()),
        registered=True,
        skip_render_check=env_id in NO_RENDER_CHECK,
    )


@pytest.mark.parametrize("env_id", ZENRL_IDS)
def test_a_registered_episode_is_never_both_terminated_and_truncated(env_id: str) -> None:
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(env.spec.max_episode_steps or 10_000):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            assert not (terminated and truncated), env_id
            break
    env.close()
