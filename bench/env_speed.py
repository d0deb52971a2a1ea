"""``python -m bench.env_speed [--env ID] [--env-arg K=V ...]``: env steps per second on one core.

With ``--env-arg``, the env with those arguments is measured beside the default one in the same
process, and the ratio is printed: a speed figure against a reference from the same run.

Random actions through ``gym.make`` (so the registration's wrappers are timed too), episodes
reset as they end; no torch. Run as a script, the module pins numpy's BLAS/OpenMP pools to one
thread before numpy is imported; imported from a bench driver, the caller's process settings
apply (the env itself does no BLAS-sized work: its sums are dot products of <= 500 numbers).
"""

from __future__ import annotations

import os

if __name__ == "__main__":
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = "1"

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def measure_env_steps_per_second(
    seconds: float = 5.0,
    seed: int = 0,
    warmup_steps: int = 500,
    env_id: str = "zenrl/Emitter-v0",
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Step the env with uniformly random actions for ``seconds``; steps/s and episode counts."""
    import gymnasium as gym

    import shared.tasks  # noqa: F401  (registers every zenrl env id)

    env = gym.make(env_id, **env_kwargs)
    rng = np.random.default_rng(seed)
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    actions = rng.integers(n_actions, size=65_536)
    env.reset(seed=seed)
    for i in range(warmup_steps):
        _, _, terminated, truncated, _ = env.step(actions[i])
        if terminated or truncated:
            env.reset()
    env.reset(seed=seed + 1)
    steps = episodes = terminated_episodes = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(256):
            _, _, terminated, truncated, _ = env.step(actions[steps & 65_535])
            steps += 1
            if terminated or truncated:
                episodes += 1
                terminated_episodes += bool(terminated)
                env.reset()
        now = time.perf_counter()
        if now >= deadline:
            break
    elapsed = now - start
    env.close()
    return {
        "env": env_id,
        "policy": "random",
        "steps": steps,
        "seconds": round(elapsed, 3),
        "steps_per_s": round(steps / elapsed, 1),
        "us_per_step": round(1e6 * elapsed / steps, 2),
        "episodes": episodes,
        "terminated_episodes": terminated_episodes,
        "omp_threads": os.environ.get("OMP_NUM_THREADS"),
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
    }


def time_shares(seconds: float, seed: int, env_id: str, top: int = 10) -> dict[str, Any]:
    """Where one core's time goes when stepping the env: the ``top`` functions by own time
    (cProfile, so the total is slower than an unprofiled run), as [name, share] pairs, largest
    first."""
    import cProfile
    import pstats

    profile = cProfile.Profile()
    profile.enable()
    measured = measure_env_steps_per_second(seconds, seed, warmup_steps=50, env_id=env_id)
    profile.disable()
    stats = pstats.Stats(profile)
    rows = stats.stats  # type: ignore[attr-defined]
    total = sum(row[2] for row in rows.values())
    ranked = sorted(rows.items(), key=lambda item: item[1][2], reverse=True)[:top]
    shares = [[f"{Path(file).name}:{line}({name})", round(row[2] / total, 3)]
              for (file, line, name), row in ranked]  # fmt: skip
    return {"env": env_id, "profiled_steps_per_s": measured["steps_per_s"], "shares": shares}


def against_default(seconds: float, seed: int, env_id: str, env_args: dict[str, Any]
                    ) -> dict[str, Any]:  # fmt: skip
    """The env with ``env_args`` and with its defaults, one after the other in this process:
    both measurements and the ratio of their steps per second (variant / default)."""
    reference = measure_env_steps_per_second(seconds, seed, env_id=env_id)
    variant = measure_env_steps_per_second(seconds, seed, env_id=env_id, **env_args)
    return {"env_args": env_args, "reference": reference, "variant": variant,
            "ratio": round(variant["steps_per_s"] / reference["steps_per_s"], 3)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="zenrl/Emitter-v0")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: one)")
    parser.add_argument("--profile", action="store_true", help="where the time goes, instead")
    parser.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE",
                        help="an env argument (TOML value); with any, the default env is also "
                             "measured in the same process, and the ratio printed")  # fmt: skip
    parser.add_argument("--out", default=None, help="also write the JSON to this file")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        cpu = args.cpu if args.cpu is not None else min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
    if args.profile:
        print(json.dumps(time_shares(args.seconds, args.seed, args.env), sort_keys=True))
        return 0
    if args.env_arg:
        from shared.sweep import parse_set_items

        env_args = parse_set_items(args.env_arg)
        result = against_default(args.seconds, args.seed, args.env, env_args)
    else:
        result = measure_env_steps_per_second(args.seconds, args.seed, env_id=args.env)
    text = json.dumps(result, sort_keys=True)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
