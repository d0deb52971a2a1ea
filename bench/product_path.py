"""``python -m bench.product_path``: the product path, ``zenrl train`` over the bus on the
embedded stack, against Stable-Baselines3 PPO with the same settings, in the same run.

zenrl, once per mode, each on a fresh embedded stack (:class:`services.launcher.Stack`: router,
API, learner, evaluator and 2 actor processes, INFO logs, 1 torch thread):

- ``ppo``: ``experiments/cartpole/ppo.toml`` (synchronous: actors stop after each version's
  share of ``n_steps`` rows);
- ``appo``: ``experiments/cartpole/appo.toml`` (asynchronous, V-trace; its gradient steps in
  numpy), and ``appo_torch``, the same with the torch backend;

each without its stop target, so that both run the whole 300,000-step budget as SB3 does. The
clock runs from ``zenrl train EXPERIMENT --json`` starting (the stack already up) to its exit:
submitting, training, the periodic evaluations and the final match. The stack's own start-up
is timed apart. Each role's time split: the learner's ``time/ingest_s``, ``time/update_s``,
``time/publish_s`` of ``time/elapsed_s`` (its status metrics), and each actor's buckets (env,
policy, record, bus, wait) from the line it logs when it leaves the job.

SB3: :func:`bench.ppo_wallclock.train_sb3` in a fresh process (training time only, so the
ratio is conservative for zenrl, whose clock also covers its evaluations), once before the
CartPole jobs and once after; the ratios take the mean.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from bench import ppo_wallclock

ROOT = Path(__file__).resolve().parents[1]
MODES = {"ppo": "experiments/cartpole/ppo.toml", "appo": "experiments/cartpole/appo.toml"}
# The CartPole jobs against SB3: (experiment, the PPO learner's backend if not the file's).
CARTPOLE = {
    "ppo": (MODES["ppo"], None),
    "appo": (MODES["appo"], None),
    "appo_torch": (MODES["appo"], "torch"),
}
ACTORS = 2
SHARE = re.compile(r"time spent: (.*)$")


def _bench_experiment(
    path: Path, budget: int, into: Path, name: str, quiet: bool, backend: str | None = None
) -> Path:
    """The experiment file as TOML without its ``[stop]`` table, with ``budget`` env steps;
    ``quiet``: no periodic evaluation and a 10-episode final match (a throughput figure);
    ``backend``: the PPO learner's gradient backend, where not the file's."""
    experiment = tomllib.loads(path.read_text())
    experiment.pop("stop", None)
    experiment["budget"]["env_steps"] = budget
    if backend is not None:
        experiment["algorithm"].setdefault("config", {})["backend"] = backend
    if quiet:
        experiment["evaluation"].update(every_updates=10**6, final_episodes=10)
    out = into / f"{name}.toml"
    out.write_text(_toml(experiment))
    return out


def _toml(table: dict[str, Any], prefix: str = "") -> str:
    """A small TOML writer for experiment tables (str, int, float, bool, lists, tables)."""
    scalars, tables = [], []
    for key, value in table.items():
        if isinstance(value, dict) and not prefix.endswith("task_args") and key != "task_args":
            tables.append((key, value))
        else:
            scalars.append(f"{key} = {_value(value)}")
    out = ([f"[{prefix}]"] if prefix and scalars else []) + scalars
    for key, value in tables:
        out.append(_toml(value, f"{prefix}.{key}" if prefix else key))
    return "\n".join(out) + "\n"


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_value(v)}" for k, v in value.items()) + " }"
    return repr(value)


def actor_shares(log_dir: Path) -> list[dict[str, float]]:
    """Each actor's time shares on the job, from the ``time spent: env 5%, ...`` log line."""
    shares = []
    for log in sorted(log_dir.glob("actor-*.log")):
        for line in log.read_text(errors="replace").splitlines():
            found = SHARE.search(line)
            if found:
                parts = (item.rsplit(" ", 1) for item in found.group(1).split(", "))
                shares.append({name: float(pct.rstrip("%")) / 100 for name, pct in parts})
    return shares


def train_on_stack(
    experiment_file: str,
    budget: int,
    timeout_s: float,
    work: Path,
    name: str,
    actors: int = ACTORS,
    quiet: bool = False,
    backend: str | None = None,
) -> dict[str, Any]:
    """``zenrl train`` of ``experiment_file`` (no stop target, ``budget`` env steps) on a fresh
    embedded stack of ``actors`` actors; its time, result and each role's time split."""
    from services.launcher import Stack

    experiment = _bench_experiment(ROOT / experiment_file, budget, work, name, quiet, backend)
    var_dir = work / f"var-{name}"
    stack = Stack(var_dir=var_dir, actors=actors, log_level="INFO")
    env = dict(os.environ, ZENRL_TORCH_THREADS="1")
    started = time.monotonic()
    os.environ["ZENRL_TORCH_THREADS"] = "1"  # the stack's children inherit it
    try:
        stack.start()
        stack_start_s = time.monotonic() - started
        env.update(ZENRL_API_URL=stack.api_url, ZENRL_API_TOKEN=stack.token)
        began = time.monotonic()
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.cli",
                "train",
                str(experiment),
                "--json",
                "--actors",
                str(actors),
            ],  # fmt: skip
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
        seconds = time.monotonic() - began
    finally:
        stack.stop()
        os.environ.pop("ZENRL_TORCH_THREADS", None)
    if done.returncode != 0:
        raise RuntimeError(f"zenrl train {name} failed: {done.stderr[-2000:]}")
    job = json.loads(done.stdout.strip().splitlines()[-1])
    metrics = job["metrics"]
    final = job.get("final_evaluation") or {}
    rows = final.get("rows", []) if isinstance(final, dict) else final
    learned = next((r for r in rows if r.get("policy") == "learned"), {})
    elapsed = metrics["time/elapsed_s"]
    learner = {name: metrics[f"time/{name}_s"] for name in ("ingest", "update", "publish")}
    shares = actor_shares(stack.log_dir)
    buckets = shares[0].keys() if shares else ()
    return {
        "experiment": experiment_file,
        "backend": backend,
        "actors": actors,
        "seconds": seconds,
        "stack_start_s": stack_start_s,
        "env_steps": job["env_steps"],
        "updates": job["updates"],
        "dropped": job.get("dropped", {}),
        "final_mean_return": learned.get("mean_return"),
        "learner_elapsed_s": elapsed,
        "env_steps_per_s": job["env_steps"] / elapsed,
        "learner_seconds": learner,
        "learner_shares": {name: value / elapsed for name, value in learner.items()},
        "actor_shares": shares,
        "actor_mean_shares": {b: sum(s[b] for s in shares) / len(shares) for b in buckets},
        "lag": {k: v for k, v in metrics.items() if k.startswith("lag/")},
    }


EMITTER = {"ppo": "experiments/emitter/ppo.toml", "appo": "experiments/emitter/appo.toml"}
# The emitter scaling's jobs: (experiment, backend if not the file's). The shipped files keep
# torch (the PPO one is the paper's reproduction; APPO on numpy beat myopic on fewer seeds,
# docs/performance.md); the "_numpy" ones are the same jobs on the numpy backend.
SCALING = {
    "ppo": (EMITTER["ppo"], None),
    "ppo_numpy": (EMITTER["ppo"], "numpy"),
    "appo": (EMITTER["appo"], None),
    "appo_numpy": (EMITTER["appo"], "numpy"),
}


def emitter_scaling(quick: bool, timeout_s: float, work: Path) -> dict[str, Any]:
    """The emitter task's PPO (torch and numpy backends) and APPO jobs with 1 and 2 actors: env
    steps per second of the learner's elapsed time (periodic evaluation off, as a throughput
    figure), and 2 over 1. A job lasts seconds, so each count runs ``repeats`` times, 1 and 2
    alternating (a slow spell of the machine then falls on both); each count's row is its
    median run."""
    budget = 8_000 if quick else 40_000
    repeats = 1 if quick else 3
    out: dict[str, Any] = {"budget_env_steps": budget, "repeats": repeats}
    for mode, (path, backend) in SCALING.items():
        runs: dict[int, list[dict[str, Any]]] = {1: [], 2: []}
        for rep in range(repeats):
            for n in (1, 2):
                name = f"emitter-{mode}-{n}-{rep}"
                run = train_on_stack(path, budget, timeout_s, work, name, n, True, backend)
                runs[n].append(run)
        middle = {n: _median_run(r) for n, r in runs.items()}
        out[mode] = {
            **{f"actors_{n}": r for n, r in middle.items()},
            **{f"actors_{n}_steps_per_s": [r["env_steps_per_s"] for r in runs[n]] for n in runs},
            "speedup_2_over_1": middle[2]["env_steps_per_s"] / middle[1]["env_steps_per_s"],
        }
    return out


def _median_run(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run whose env steps/s is the median (the lower middle one of an even count)."""
    ordered = sorted(runs, key=lambda r: r["env_steps_per_s"])
    return ordered[(len(ordered) - 1) // 2]


def actor_counts(quick: bool, timeout_s: float, work: Path) -> dict[str, Any]:
    """APPO jobs (CartPole, emitter) with 1, 2, 4 and 8 actors on one embedded stack each:
    env steps/s of the learner's elapsed time, its update share and the actors' waiting, for
    the scale model (docs/performance.md)."""
    counts = (1, 2) if quick else (1, 2, 4, 8)
    budgets = {"cartpole": 20_000 if quick else 100_000, "emitter": 8_000 if quick else 40_000}
    files = {"cartpole": MODES["appo"], "emitter": EMITTER["appo"]}
    out: dict[str, Any] = {}
    for task, path in files.items():
        out[task] = {}
        for n in counts:
            r = train_on_stack(path, budgets[task], timeout_s, work, f"{task}-n{n}", n, True)
            out[task][str(n)] = {
                "env_steps_per_s": r["env_steps_per_s"],
                "learner_update_share": r["learner_shares"]["update"],
                "actor_wait_share": r["actor_mean_shares"].get("wait", 0.0),
                "actor_shares": r["actor_mean_shares"],
                "mean_lag": r["lag"].get("lag/mean"),
                "updates": r["updates"],
                "env_steps": r["env_steps"],
                "learner_seconds": r["learner_seconds"],
            }
    return out


def run(quick: bool = False, timeout_s: float = 1800.0) -> dict[str, Any]:
    budget = 30_000 if quick else 300_000
    values = ppo_wallclock.ppo_config_values(0)

    def sb3_run() -> dict[str, Any]:
        return dict(
            ppo_wallclock._in_fresh_process(
                ppo_wallclock.train_sb3, budget, values, 1, timeout=timeout_s
            )
        )

    # SB3 runs before and after the zenrl jobs, and the ratio takes the mean of the two: a slow
    # spell of the machine during either side moves the ratio less.
    sb3_before = sb3_run()
    work = Path(tempfile.mkdtemp(prefix="zenrl-bench-product-"))
    try:
        zenrl = {
            mode: train_on_stack(path, budget, timeout_s, work, f"cartpole-{mode}", backend=backend)
            for mode, (path, backend) in CARTPOLE.items()
        }
        sb3_after = sb3_run()
        scaling = emitter_scaling(quick, timeout_s, work)
        counts = actor_counts(quick, timeout_s, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    runs = [sb3_before["seconds"], sb3_after["seconds"]]
    sb3 = {**sb3_after, "seconds": sum(runs) / 2, "seconds_before_after": runs}
    return {
        "budget_env_steps": budget,
        "actors": ACTORS,
        "zenrl": zenrl,
        "sb3": sb3,
        "ratios_over_sb3": {mode: r["seconds"] / sb3["seconds"] for mode, r in zenrl.items()},
        "emitter_scaling": scaling,
        "actor_counts": counts,
    }


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
