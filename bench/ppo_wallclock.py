"""PPO wall-clock on CartPole-v1: zenrl's PPO in-process against Stable-Baselines3's PPO.

zenrl: :class:`shared.algorithms.ppo.PPO` with the config of
``experiments/cartpole/ppo.toml``, driven by a plain loop over 2 envs that acts with
:class:`shared.policies.mlp.MlpPolicy` built from ``variables()`` after every update, fills
one :class:`shared.experience.TransitionWriter` per env (each env is one "actor" with its own run
id) and hands the batches to ``observe`` - the maths of the distributed run without the bus.
Each env collects ``n_steps / 2`` rows per policy version, as the two actors' quota does.

SB3: ``stable_baselines3.PPO("MlpPolicy")`` on a ``DummyVecEnv`` of 2 envs with the same
hyperparameters (``n_steps`` per env = zenrl's ``n_steps / 2``, batch size, epochs, learning
rate, gamma, lambda, clip, value clip, advantage normalisation, entropy and value coefficients,
max grad norm, target KL, separate 64x64 tanh actor and critic with orthogonal init, Adam eps
1e-5), on the CPU, with the same number of torch threads.

Each side runs in its own fresh process, one after the other; the clock covers training only
(from the first env step to the last update), not imports or the final evaluation. Both stop
at the first update boundary at or past the step budget (SB3's rule), so both train on the
same number of steps. The final evaluation plays the same seeded episodes greedily.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from bench._common import SPAWN

ROOT = Path(__file__).resolve().parents[1]
N_ENVS = 2
EVAL_EPISODES = 20
EVAL_SEED = 10_000


def ppo_config_values(seed: int) -> dict[str, Any]:
    """The PPOConfig fields that ``experiments/cartpole/ppo.toml`` gives the learner.

    Read once, in the parent, and handed to both children, so that both train (and the results
    record) the same settings even if the file changes during the run.
    """
    from shared.algorithms.registry import algorithm_config
    from shared.experiment import parse_experiment

    with open(ROOT / "experiments" / "cartpole" / "ppo.toml", "rb") as handle:
        data = tomllib.load(handle)
    data["seed"] = seed
    values = dataclasses.asdict(algorithm_config(parse_experiment(data)))
    values["hidden_sizes"] = list(values["hidden_sizes"])
    return values


def _config(values: dict[str, Any]) -> Any:
    from shared.algorithms.ppo import PPOConfig

    return PPOConfig(**{**values, "hidden_sizes": tuple(values["hidden_sizes"])})


def _evaluate(act: Any, episodes: int = EVAL_EPISODES) -> dict[str, float]:
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + k)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return {
        "mean_return": float(np.mean(returns)),
        "min_return": float(np.min(returns)),
        "episodes": episodes,
    }


def train_zenrl(
    total_steps: int, config_values: dict[str, Any], torch_threads: int
) -> dict[str, Any]:
    import gymnasium as gym
    import torch

    from shared.algorithms.ppo import PPO
    from shared.experience import TransitionWriter
    from shared.policies.mlp import MlpPolicy

    torch.set_num_threads(torch_threads)
    config = _config(config_values)
    seed = config.seed
    envs = [gym.make("CartPole-v1") for _ in range(N_ENVS)]
    algorithm = PPO(config, envs[0].observation_space, envs[0].action_space)
    per_env = config.n_steps // N_ENVS
    obs_shape = tuple(envs[0].observation_space.shape)
    writers = [
        TransitionWriter(obs_shape, (), np.int64, per_env, extras={"logp": ((), np.float32)})
        for _ in envs
    ]
    rng = np.random.default_rng(seed)
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]).astype(np.float32)
    episode_id = [0] * N_ENVS
    step_index = [0] * N_ENVS
    running_return = [0.0] * N_ENVS
    episode_returns: list[float] = []
    steps = version = 0
    update_s = 0.0

    # Not shared.algorithms.loop.TrainingLoop: that loop plays one env episode by episode, while
    # SB3's rollout, which this must match step for step, is vectorised - one batched
    # select_actions draw for all envs, n_steps / N rows per env per version, then exactly
    # one update - and the clock must time the updates apart.
    started = time.perf_counter()
    while steps < total_steps:
        params, meta = algorithm.variables()
        policy = MlpPolicy.from_weights(params, meta)
        for _ in range(per_env):
            actions, logps = policy.select_actions(obs, rng)
            for i, env in enumerate(envs):
                next_obs, reward, terminated, truncated, _ = env.step(int(actions[i]))
                writers[i].add(
                    obs[i],
                    actions[i],
                    float(reward),
                    next_obs,
                    terminated,
                    truncated,
                    episode_id[i],
                    step_index[i],
                    version,
                    logp=logps[i],
                )
                running_return[i] += float(reward)
                step_index[i] += 1
                if terminated or truncated:
                    episode_returns.append(running_return[i])
                    running_return[i] = 0.0
                    episode_id[i] += 1
                    step_index[i] = 0
                    obs[i] = env.reset()[0]
                else:
                    obs[i] = next_obs
        steps += per_env * N_ENVS
        for i, writer in enumerate(writers):
            algorithm.observe(writer.flush("bench", f"env-{i}", f"run-{i}", version))
        update_start = time.perf_counter()
        algorithm.update()
        update_s += time.perf_counter() - update_start
        version += 1
    seconds = time.perf_counter() - started

    params, meta = algorithm.variables()
    final = MlpPolicy.from_weights(params, meta)
    eval_rng = np.random.default_rng(0)
    evaluation = _evaluate(
        lambda o: int(final.select_action(np.asarray(o, np.float32), eval_rng, True)[0])
    )
    for env in envs:
        env.close()
    return {
        "seconds": seconds,
        "update_seconds": update_s,
        "env_steps": steps,
        "updates": version,
        "steps_per_s": steps / seconds,
        "train_return_last20": float(np.mean(episode_returns[-20:])) if episode_returns else 0.0,
        "final_eval": evaluation,
        "torch_threads": torch.get_num_threads(),
    }


def sb3_hyperparameters(config_values: dict[str, Any]) -> dict[str, Any]:
    """SB3 PPO keyword arguments equal to zenrl's config (``n_steps`` per env)."""
    config = _config(config_values)
    unsupported = {
        "anneal_lr": False,
        "normalize_obs": False,
    }
    for name, value in unsupported.items():
        if getattr(config, name) != value:
            raise ValueError(f"the SB3 comparison assumes {name}={value}")
    return {
        "n_steps": config.n_steps // N_ENVS,
        "batch_size": config.batch_size,
        "n_epochs": config.n_epochs,
        "learning_rate": config.learning_rate,
        "gamma": config.gamma,
        "gae_lambda": config.gae_lambda,
        "clip_range": config.clip_range,
        "clip_range_vf": config.clip_range_vf,
        "normalize_advantage": config.norm_adv,
        "ent_coef": config.ent_coef,
        "vf_coef": config.vf_coef,
        "max_grad_norm": config.max_grad_norm,
        "target_kl": config.target_kl,
        "net_arch": list(config.hidden_sizes),
        "activation": config.activation,
    }


def train_sb3(
    total_steps: int, config_values: dict[str, Any], torch_threads: int
) -> dict[str, Any]:
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3.common.env_util import make_vec_env
    from torch import nn

    torch.set_num_threads(torch_threads)
    seed = int(config_values["seed"])
    hp = sb3_hyperparameters(config_values)
    arch = hp.pop("net_arch")
    activation = nn.Tanh if hp.pop("activation") == "tanh" else nn.ReLU
    env = make_vec_env("CartPole-v1", n_envs=N_ENVS, seed=seed)
    model = SB3PPO(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": {"pi": arch, "vf": arch}, "activation_fn": activation},
        seed=seed,
        device="cpu",
        verbose=0,
        **hp,
    )
    started = time.perf_counter()
    model.learn(total_timesteps=total_steps)
    seconds = time.perf_counter() - started
    evaluation = _evaluate(lambda o: int(model.predict(o, deterministic=True)[0]))
    infos = [info["r"] for info in model.ep_info_buffer][-20:]
    env.close()
    return {
        "seconds": seconds,
        "env_steps": int(model.num_timesteps),
        "updates": int(model._n_updates // max(1, hp["n_epochs"])),
        "steps_per_s": model.num_timesteps / seconds,
        "train_return_last20": float(np.mean(infos)) if infos else 0.0,
        "final_eval": evaluation,
        "torch_threads": torch.get_num_threads(),
        "sb3_version": stable_baselines3.__version__,
    }


def _in_fresh_process(fn: Any, *args: Any, timeout: float) -> dict[str, Any]:
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=SPAWN) as pool:
        result: dict[str, Any] = pool.submit(fn, *args).result(timeout=timeout)
    return result


def run(
    quick: bool = False,
    total_steps: int | None = None,
    seed: int = 0,
    torch_threads: int = 1,
    timeout_s: float = 3600.0,
) -> dict[str, Any]:
    total = total_steps or (30_000 if quick else 300_000)
    values = ppo_config_values(seed)
    zenrl = _in_fresh_process(train_zenrl, total, values, torch_threads, timeout=timeout_s)
    sb3 = _in_fresh_process(train_sb3, total, values, torch_threads, timeout=timeout_s)
    return {
        "description": (
            f"CartPole-v1, {N_ENVS} envs, {total} env-step budget, seed {seed}; zenrl PPO "
            "driven in-process (MlpPolicy actions, TransitionWriter batches) vs SB3 PPO with "
            "the same hyperparameters; each in a fresh process, one after the other; training "
            f"time only; final eval = {EVAL_EPISODES} greedy episodes, seeds {EVAL_SEED}+"
        ),
        "budget_env_steps": total,
        "seed": seed,
        "torch_threads": torch_threads,
        "zenrl_config": values,
        "sb3_hyperparameters": sb3_hyperparameters(values),
        "zenrl": zenrl,
        "sb3": sb3,
        "ratio_zenrl_over_sb3": zenrl["seconds"] / sb3["seconds"],
    }
