"""``python -m bench.env_speed [--env ID] [--env-arg K=V ...]``: env steps per second on one core.

With ``--env-arg``, the env with those arguments is measured beside the default one in the same
process, in interleaved slices (``--rounds``), and the ratio is printed: a speed figure against a
reference from the same run.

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


class _Stepper:
    """One env stepped with seeded random actions through ``gym.make`` (so the registration's
    wrappers are timed too), episodes reset as they end; steps and time add up over slices."""

    def __init__(
        self, env_id: str, seed: int, warmup_steps: int, env_kwargs: dict[str, Any]
    ) -> None:
        import gymnasium as gym

        import shared.tasks  # noqa: F401  (registers every zenrl env id)

        self.env_id = env_id
        self.env = gym.make(env_id, **env_kwargs)
        space = self.env.action_space
        if isinstance(space, gym.spaces.Discrete):
            rng = np.random.default_rng(seed)
            self.actions: Any = rng.integers(int(space.n), size=65_536)
        else:  # a Box (tetherball's stroke parameters): the space's own seeded samples
            space.seed(seed)
            self.actions = [space.sample() for _ in range(65_536)]
        self.env.reset(seed=seed)
        warm_until = time.perf_counter() + 1.0  # a slow env (a tetherball turn) warms for 1 s
        for i in range(warmup_steps):
            _, _, terminated, truncated, _ = self.env.step(self.actions[i])
            if terminated or truncated:
                self.env.reset()
            if time.perf_counter() > warm_until:
                break
        self.env.reset(seed=seed + 1)
        self.steps = self.episodes = self.terminated_episodes = 0
        self.elapsed = 0.0

    def run_for(self, seconds: float) -> None:
        env, actions = self.env, self.actions
        start = time.perf_counter()
        deadline = start + seconds
        chunk = 1  # steps between looks at the clock: doubled up to 256 while they are fast
        while True:
            chunk_start = time.perf_counter()
            for _ in range(chunk):
                _, _, terminated, truncated, _ = env.step(actions[self.steps & 65_535])
                self.steps += 1
                if terminated or truncated:
                    self.episodes += 1
                    self.terminated_episodes += bool(terminated)
                    env.reset()
            now = time.perf_counter()
            if now >= deadline:
                break
            if now - chunk_start < 0.01:
                chunk = min(256, 2 * chunk)
        self.elapsed += now - start

    def result(self) -> dict[str, Any]:
        self.env.close()
        return {
            "env": self.env_id,
            "policy": "random",
            "steps": self.steps,
            "seconds": round(self.elapsed, 3),
            "steps_per_s": round(self.steps / self.elapsed, 1),
            "us_per_step": round(1e6 * self.elapsed / self.steps, 2),
            "episodes": self.episodes,
            "terminated_episodes": self.terminated_episodes,
            "omp_threads": os.environ.get("OMP_NUM_THREADS"),
            "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        }


def measure_env_steps_per_second(
    seconds: float = 5.0,
    seed: int = 0,
    warmup_steps: int = 500,
    env_id: str = "zenrl/Emitter-v0",
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Step the env with uniformly random actions for ``seconds``; steps/s and episode counts."""
    stepper = _Stepper(env_id, seed, warmup_steps, env_kwargs)
    stepper.run_for(seconds)
    return stepper.result()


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
    shares = [
        [f"{Path(file).name}:{line}({name})", round(row[2] / total, 3)]
        for (file, line, name), row in ranked
    ]
    return {"env": env_id, "profiled_steps_per_s": measured["steps_per_s"], "shares": shares}


def against_default(
    seconds: float, seed: int, env_id: str, env_args: dict[str, Any], rounds: int = 4
) -> dict[str, Any]:
    """The env with ``env_args`` and with its defaults, ``seconds`` each, in this process: both
    measurements and the ratio of their steps per second (variant / default).

    The time is cut into ``rounds`` slices per env, taken in the order ABBA ABBA ..., so that a
    machine getting faster or slower during the run (other jobs, clocks) weighs on both alike.
    """
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    reference = _Stepper(env_id, seed, 500, {})
    variant = _Stepper(env_id, seed, 500, env_args)
    slice_s = seconds / rounds
    for i in range(rounds):
        first, second = (reference, variant) if i % 2 == 0 else (variant, reference)
        first.run_for(slice_s / 2)
        second.run_for(slice_s)
        first.run_for(slice_s / 2)
    ref, var = reference.result(), variant.result()
    return {
        "env_args": env_args,
        "reference": ref,
        "variant": var,
        "rounds": rounds,
        "ratio": round(var["steps_per_s"] / ref["steps_per_s"], 3),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="zenrl/Emitter-v0")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: one)")
    parser.add_argument("--profile", action="store_true", help="where the time goes, instead")
    parser.add_argument(
        "--env-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an env argument (TOML value); with any, the default env is also "
        "measured in the same process, and the ratio printed",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=4,
        help="with --env-arg: interleaved slices per env (ABBA order)",
    )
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
        result = against_default(args.seconds, args.seed, args.env, env_args, args.rounds)
    else:
        result = measure_env_steps_per_second(args.seconds, args.seed, env_id=args.env)
    text = json.dumps(result, sort_keys=True)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
