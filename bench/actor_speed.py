"""``python -m bench.actor_speed [--quick]``: one actor process's env steps per second against
``actors.envs_per_actor`` (K), on the APPO experiments of cartpole and emitter.

What is measured, for each task and K: a real :class:`services.sim_actor.actor.SimActor` (its
``run``: it finds the job on ``jobs/active``, joins it through the real bus keys and runs
:meth:`services.sim_actor.job_run.JobRun.loop`) serving one job alone on an
:class:`shared.bus.memory.InMemoryBus`, in a fresh process (``bench._common.SPAWN``) pinned to
one core, with OMP/OpenBLAS/MKL and torch threads at 1, so that the figure is one actor
process's on one core. The job is the task's ``experiments/<task>/appo.toml`` with
``actors.envs_per_actor = K`` and ``algorithm.config.rows_ahead = 10**9``: APPO publishes no
barrier, only a rows window, and this one is never reached, so the actor never waits.

There is no learner service (it would compete for the core). The process stands in for one on
the keys the actor needs: the job spec on ``jobs/active``, a learner's member token on the job,
one ``running`` status (an actor joins only jobs a learner reports on), and one weights version
on ``weights/latest``: the initial weights of the algorithm the experiment builds
(``build_algorithm``), encoded as ``services/learner/job.py::_make_weights`` does (its meta
with ``updates = env_steps = 0``, the evaluation task args and the spec's ``pacing_meta``). The
weights never change, so the policy acts with untrained, freshly initialised networks, and the
emitter's curriculum stays at its start (training progress 0). The transition batches the actor
sends go to a subscriber that only counts them and their bytes (no decoding); episode summaries
and stats go nowhere. Encoding and putting batches is in the actor's figure, as on a real bus.

Each measurement waits for the actor's first env step (joining is outside the figure), lets it
run ``warmup_s``, then takes env steps and the actor's time buckets (``actor.timing``: env,
policy, record, bus, wait; ``services/sim_actor/timing.py``) over a fixed wall window
``window_s`` (2 s + 5 s; quick: 0.5 s + 1.5 s). Reported per K: env steps/s, microseconds per
step, the buckets' seconds and shares over the window, ``measured_fraction`` (the buckets'
total over the window's wall time: what the loop's own clocks do not cover, e.g. the GIL handed
to the measuring thread, is 1 minus it), batches and bytes sent, episodes, and ``join_s`` (the
actor's start to its first env step, outside the figure); per task, the ratio of each K's
steps/s to K = 1's. The K runs of one task are taken one after another, in fresh processes;
the machine's other load weighs on each run as it comes (pinned to one core that others may
share, figures from a loaded machine vary by 2x from run to run: compare ratios of one run).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
import tomllib
import traceback
from collections.abc import Iterator, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from bench._common import SPAWN, reap

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("cartpole", "emitter")
KS = (1, 4, 16)
ROWS_AHEAD = 10**9  # APPO's rows window: never reached, so the actor never waits
JOB_ID = "actor-speed"
LEARNER_ID = "learner-bench"
ACTOR_ID = "actor-bench"
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def experiment_for(task: str, envs_per_actor: int) -> dict[str, Any]:
    """The task's APPO experiment with ``envs_per_actor`` envs and a window never reached."""
    with open(ROOT / "experiments" / task / "appo.toml", "rb") as handle:
        experiment = tomllib.load(handle)
    if experiment["algorithm"]["name"] != "appo":
        raise ValueError(f"experiments/{task}/appo.toml is not an appo experiment")
    experiment["algorithm"].setdefault("config", {})["rows_ahead"] = ROWS_AHEAD
    experiment.setdefault("actors", {})["envs_per_actor"] = envs_per_actor
    return experiment


@contextlib.contextmanager
def _one_thread_environment() -> Iterator[None]:
    """BLAS/OpenMP pools of one thread in what is started inside (a spawned child takes this
    process's environment); this process's own is put back after."""
    saved = {name: os.environ.get(name) for name in ONE_THREAD}
    os.environ.update(ONE_THREAD)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _pin(cpu: int | None) -> int | None:
    """Pin this process to ``cpu`` (default: the lowest it may use); the cpu, or None where the
    platform cannot pin."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    chosen = cpu if cpu is not None else min(os.sched_getaffinity(0))
    try:
        os.sched_setaffinity(0, {chosen})
    except OSError:
        return None
    return chosen


def _measure(
    task: str, envs_per_actor: int, warmup_s: float, window_s: float, join_timeout_s: float
) -> dict[str, Any]:
    """One SimActor alone on one job in this process, over ``window_s`` after ``warmup_s``."""
    import threading

    import torch

    torch.set_num_threads(1)

    from services.sim_actor.actor import ActorOptions, SimActor
    from shared.algorithms.registry import build_algorithm
    from shared.bus import keys, qos
    from shared.bus.memory import InMemoryBus
    from shared.bus.messages import JobSpec, LearnerStatus, Weights, encode_message
    from shared.experiment import parse_experiment
    from shared.policies.loading import TASK_ARGS_META
    from shared.tasks import get_task

    experiment_dict = experiment_for(task, envs_per_actor)
    experiment = parse_experiment(experiment_dict)
    env = get_task(experiment.task).make_env(**experiment.task_args)
    algorithm = build_algorithm(experiment, env.observation_space, env.action_space)
    env.close()
    params, meta = algorithm.variables()  # as services/learner/job.py::_make_weights does
    meta = dict(meta, updates=0, env_steps=0)
    meta[TASK_ARGS_META] = experiment.evaluation_task_args
    meta.update(algorithm.spec.pacing_meta())
    weights = encode_message(
        Weights(job_id=JOB_ID, learner_id=LEARNER_ID, seq=0, version=0, params=params, meta=meta)
    )

    bus = InMemoryBus()
    spec = encode_message(JobSpec(job_id=JOB_ID, experiment=experiment_dict))
    jobs_key, weights_key = keys.jobs_active(), keys.weights_latest(JOB_ID)
    handles = [
        bus.serve(jobs_key, lambda selector: [(jobs_key, spec)]),
        bus.serve(weights_key, lambda selector: [(weights_key, weights)]),
        bus.declare_alive(keys.job_member(JOB_ID, "learner", LEARNER_ID)),
    ]
    sent = {"batches": 0, "bytes": 0}

    def count(key: str, payload: bytes) -> None:  # on the actor's thread: keep it cheap
        sent["batches"] += 1
        sent["bytes"] += len(payload)

    handles.append(bus.subscribe(keys.transitions(JOB_ID, "*"), count))
    actor = SimActor(bus, ActorOptions(actor_id=ACTOR_ID, weights_timeout_s=join_timeout_s))
    # After the actor subscribed to statuses: it joins only jobs a learner reports on.
    status = LearnerStatus(
        job_id=JOB_ID,
        learner_id=LEARNER_ID,
        seq=0,
        state="running",
        env_steps=0,
        episodes=0,
        updates=0,
        weights_version=0,
        dropped={},
        metrics={},
    )
    bus.publisher(keys.status(JOB_ID), qos.REPORTS).put(encode_message(status))

    stop = threading.Event()
    failure: list[BaseException] = []

    def serve() -> None:
        try:
            actor.run(stop, max_jobs=1)
        except BaseException as exc:  # reported by the measuring thread
            failure.append(exc)

    thread = threading.Thread(target=serve, name="sim-actor", daemon=True)
    started = time.monotonic()
    thread.start()
    try:
        deadline = started + join_timeout_s
        while actor.env_steps == 0:
            if failure or not thread.is_alive():
                raise RuntimeError(f"the actor stopped before its first step: {failure!r}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the actor took no env step in {join_timeout_s:.0f} s")
            time.sleep(0.01)
        joined_s = time.monotonic() - started
        time.sleep(warmup_s)
        steps0, timing0, episodes0 = actor.env_steps, actor.timing.copy(), actor.episodes
        batches0, bytes0 = sent["batches"], sent["bytes"]
        t0 = time.perf_counter()
        time.sleep(window_s)
        t1 = time.perf_counter()
        steps, timing = actor.env_steps - steps0, actor.timing.since(timing0)
        episodes = actor.episodes - episodes0
        batches, payload_bytes = sent["batches"] - batches0, sent["bytes"] - bytes0
    finally:
        stop.set()
        thread.join(30.0)
        for handle in handles:
            handle.close()
    if failure:
        raise RuntimeError(f"the actor failed: {failure[0]!r}")
    seconds = t1 - t0
    return {
        "task": task,
        "envs_per_actor": envs_per_actor,
        "env_steps": steps,
        "seconds": round(seconds, 3),
        "steps_per_s": round(steps / seconds, 1),
        "us_per_step": round(1e6 * seconds / steps, 2) if steps else None,
        "bucket_seconds": {name: round(value, 4) for name, value in timing.seconds.items()},
        "shares": {name: round(value, 4) for name, value in timing.shares().items()},
        "measured_fraction": round(timing.total() / seconds, 4),
        "batches_sent": batches,
        "bytes_sent": payload_bytes,
        "episodes": episodes,
        "policy_family": meta.get("family"),
        "join_s": round(joined_s, 3),
    }


def _child(
    conn: Connection,
    task: str,
    envs_per_actor: int,
    warmup_s: float,
    window_s: float,
    join_timeout_s: float,
    cpu: int | None,
) -> None:
    """The spawned process: pin, measure, send the result (or the error) back."""
    os.environ.update(ONE_THREAD)  # before numpy is imported here, whatever the parent set
    try:
        pinned = _pin(cpu)
        result = _measure(task, envs_per_actor, warmup_s, window_s, join_timeout_s)
        result["cpu"] = pinned
        result["omp_threads"] = os.environ.get("OMP_NUM_THREADS")
        conn.send(result)
    except BaseException:
        conn.send({"error": traceback.format_exc()})
    finally:
        conn.close()


def measure_in_process(
    task: str,
    envs_per_actor: int,
    warmup_s: float,
    window_s: float,
    join_timeout_s: float = 60.0,
    cpu: int | None = None,
) -> dict[str, Any]:
    """:func:`_measure` in a fresh spawned process pinned to ``cpu`` (default: its lowest)."""
    receive, send = SPAWN.Pipe(duplex=False)
    args = (send, task, envs_per_actor, warmup_s, window_s, join_timeout_s, cpu)
    child = SPAWN.Process(target=_child, args=args, name=f"actor-speed-{task}-{envs_per_actor}")
    with _one_thread_environment():
        child.start()
    send.close()
    try:
        # start-up (imports, the algorithm built) + joining + warm-up + window, with room
        if not receive.poll(join_timeout_s + warmup_s + window_s + 120.0):
            raise TimeoutError(f"no result from {child.name}")
        result: dict[str, Any] = receive.recv()
    finally:
        receive.close()
        reap([child])
    if "error" in result:
        raise RuntimeError(f"{child.name} failed:\n{result['error']}")
    return result


def run(
    quick: bool = False,
    tasks: Sequence[str] = TASKS,
    ks: Sequence[int] = KS,
    warmup_s: float | None = None,
    window_s: float | None = None,
    cpu: int | None = None,
) -> dict[str, Any]:
    """Every task's actor speed at every K, each in its own process; the ratios to K = 1."""
    warmup_s = (0.5 if quick else 2.0) if warmup_s is None else warmup_s
    window_s = (1.5 if quick else 5.0) if window_s is None else window_s
    out: dict[str, Any] = {
        "description": (
            "env steps/s of one SimActor process (one core, 1 BLAS/torch thread) alone on an "
            "in-memory bus, serving the task's appo.toml job with actors.envs_per_actor = K "
            f"and rows_ahead = {ROWS_AHEAD} (it never waits); initial weights served by the "
            "bench, no learner; batches counted, not decoded"
        ),
        "warmup_s": warmup_s,
        "window_s": window_s,
        "tasks": {},
    }
    for task in tasks:
        by_k = {str(k): measure_in_process(task, k, warmup_s, window_s, cpu=cpu) for k in ks}
        base = by_k.get("1")
        ratios = (
            {
                k: round(row["steps_per_s"] / base["steps_per_s"], 3)
                for k, row in by_k.items()
                if k != "1"
            }
            if base is not None and base["steps_per_s"] > 0
            else {}
        )
        out["tasks"][task] = {
            "experiment": f"experiments/{task}/appo.toml",
            "by_k": by_k,
            "steps_per_s": {k: row["steps_per_s"] for k, row in by_k.items()},
            "ratio_to_k1": ratios,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="0.5 s warm-up, 1.5 s window")
    parser.add_argument("--task", action="append", choices=TASKS, help="default: all")
    parser.add_argument("--k", action="append", type=int, help="envs per actor (default 1 4 16)")
    parser.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: one)")
    parser.add_argument("--out", default=None, help="also write the JSON to this file")
    args = parser.parse_args(argv)
    result = run(args.quick, tasks=args.task or TASKS, ks=args.k or KS, cpu=args.cpu)
    text = json.dumps(result, indent=1, sort_keys=True)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
