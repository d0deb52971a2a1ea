"""The bus across a namespace "network", next to the same figures on loopback.

Hosts are Linux network namespaces (:mod:`bench.netns_lab`): a head at 10.213.9.1 holding the
router and the learner side, and 1 or 2 actor hosts with two actor processes each, all plugged
into one bridge. Every real hop between an actor host and the head crosses a veth pair and the
bridge; shared memory is off everywhere (it would bypass the network between namespaces of one
machine, as it cannot between machines), so the loopback runs beside them are off too. For each
layout, interleaved, on loopback and across the namespaces:

- **ingest**: :func:`bench.ingest.run_once` on the learner's real path, publishers on the actor
  hosts (the median of ``repeats`` runs);
- **weights**: :func:`bench.weights_broadcast.run`, 1 MiB of weights from the head to every actor;
- **actor time**: real PPO jobs, on CartPole (the cheapest env zenrl has, about 5 µs a step, so
  the bus's largest share) and on the emitter task: the real
  :class:`~services.learner.service.LearnerService` on the head and real
  :class:`~services.sim_actor.actor.SimActor` processes on the hosts, each reporting its
  :class:`~services.sim_actor.timing.TimeShares` when the job ends.

Needs root for ``ip netns``; without it the result records why it was skipped.
``python -m bench.run --only netns_bus`` runs it alone.
"""

from __future__ import annotations

import contextlib
import queue
import shutil
import tempfile
import time
import tomllib
from collections.abc import Iterator
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Any

from bench import ingest, weights_broadcast
from bench._common import (
    LOOPBACK,
    SPAWN,
    Placement,
    client_settings,
    median,
    process,
    reap,
    start_router,
    wait_events,
)
from bench.netns_lab import Lab, netns_refusal

ROOT = Path(__file__).resolve().parents[1]
SUBNET = "10.213.9"  # not tests/test_netns.py's, so the two never meet
HEAD_IP = f"{SUBNET}.1"
ACTORS_PER_HOST = 2
JOB_ID = "bench-netns"
JOBS = {"cartpole": "cartpole/{}.toml", "emitter": "emitter/{}.toml"}  # in experiments/
SCALE_HOSTS = (2, 4)  # the scale model's larger actor counts: 4 and 8 actors on their own hosts


@contextlib.contextmanager
def lab(hosts: int) -> Iterator[Placement]:
    """A head and ``hosts`` actor hosts; the placement that puts processes on them."""
    with tempfile.TemporaryDirectory(prefix="zenrl-bench-netns-") as workdir:
        built = Lab(Path(workdir))
        try:
            names = [f"a{i + 1}" for i in range(hosts)]
            built.build({"head": HEAD_IP, **{n: f"{SUBNET}.{11 + i}" for i, n in enumerate(names)}})
            # Actor i on host i // ACTORS_PER_HOST, as bench.ingest and weights_broadcast count.
            actor_ns = tuple(built.ns(n) for n in names for _ in range(ACTORS_PER_HOST))
            yield Placement(HEAD_IP, built.ns("head"), actor_ns)
        finally:
            built.close()


def loopback_twin(placement: Placement) -> Placement:
    """The same processes, all in this namespace on loopback."""
    return Placement(LOOPBACK.router_address, None, (None,) * len(placement.actor_ns))


# -- a real job: the learner service on the head, sim actors on the hosts --------------------


def job_experiment(
    task: str, actors: int, env_steps: int, algorithm: str = "ppo"
) -> dict[str, Any]:
    """The task's shipped PPO (or APPO) experiment, cut to ``env_steps`` on ``actors`` actors,
    with no evaluation or checkpoint to speak of (the learner and the actors are what is
    measured)."""
    with open(ROOT / "experiments" / JOBS[task].format(algorithm), "rb") as handle:
        experiment = tomllib.load(handle)
    experiment.pop("stop", None)  # run the whole budget
    experiment["name"] = "bench-netns"
    experiment["budget"] = {"env_steps": env_steps}
    experiment["actors"] = {"count": actors, "batch_size": experiment["actors"]["batch_size"]}
    experiment["evaluation"] = {
        "every_updates": 10_000,
        "episodes": 1,
        "final_episodes": 1,
        "baselines": [],
    }
    experiment["checkpoint"] = {"every_updates": 10_000}
    return experiment


def head_main(router: str, experiment: dict[str, Any], ready: Event, results: Any) -> None:
    """Serve the job spec (as the API does) and run the learner service for that one job, on
    one torch thread (as bench.product_path's learner: the actors need the other core)."""
    import threading

    import torch

    torch.set_num_threads(1)
    from services.common.zenoh_bus import ZenohBus
    from services.learner.service import LearnerOptions, LearnerService
    from shared.bus import keys
    from shared.bus.messages import JobSpec, encode_message

    bus = ZenohBus(client_settings(router, False))
    checkpoints = Path(tempfile.mkdtemp(prefix="zenrl-bench-netns-ckpt-"))
    try:
        spec = encode_message(JobSpec(job_id=JOB_ID, experiment=experiment))
        served = bus.serve(keys.jobs_active(), lambda _: [(keys.jobs_active(), spec)])
        learner = LearnerService(
            bus, LearnerOptions("bench-learner", checkpoints, linger_s=1.0, idle_poll_s=0.2)
        )
        ready.set()
        started = time.monotonic()
        learner.run(threading.Event(), max_jobs=1)
        results.put({"role": "learner", "seconds": time.monotonic() - started})
        served.close()
    finally:
        shutil.rmtree(checkpoints, ignore_errors=True)
        bus.close()


def actor_main(router: str, actor_id: str, ready: Event, results: Any) -> None:
    import threading

    from services.common.zenoh_bus import ZenohBus
    from services.sim_actor.actor import ActorOptions, SimActor

    bus = ZenohBus(client_settings(router, False))
    try:
        actor = SimActor(bus, ActorOptions(actor_id, idle_poll_s=0.2))
        ready.set()
        actor.run(threading.Event(), max_jobs=1)
        results.put(
            {
                "role": "actor",
                "actor_id": actor_id,
                "env_steps": actor.env_steps,
                "seconds": dict(actor.timing.seconds),
            }
        )
    finally:
        bus.close()


def actor_time(
    task: str,
    placement: Placement,
    env_steps: int,
    timeout_s: float = 300.0,
    algorithm: str = "ppo",
) -> dict[str, Any]:
    """One job to its budget; the actors' summed time buckets and the job's steps per second."""
    actors = len(placement.actor_ns)
    endpoint, router, router_stop = start_router(False, placement=placement)
    results = SPAWN.Queue()
    ready = [SPAWN.Event() for _ in range(actors + 1)]
    experiment = job_experiment(task, actors, env_steps, algorithm)
    head = process(
        head_main, (endpoint, experiment, ready[0], results), "bench-head", placement.head_ns
    )
    sims = [
        process(
            actor_main,
            (endpoint, f"actor-{i}", ready[i + 1], results),
            f"bench-sim-actor-{i}",
            placement.actor(i),
        )
        for i in range(actors)
    ]
    collected: list[dict[str, Any]] = []
    try:
        head.start()
        for sim in sims:
            sim.start()
        wait_events(ready, 60.0, [head, *sims])
        deadline = time.monotonic() + timeout_s
        while len(collected) < actors + 1:
            try:
                collected.append(results.get(timeout=0.5))
            except queue.Empty:
                dead = [p.name for p in (head, *sims) if p.exitcode not in (None, 0)]
                if dead or time.monotonic() > deadline:
                    raise RuntimeError(f"the bench job did not finish (failed: {dead})") from None
    finally:
        reap([head, *sims])
        router_stop.set()
        reap([router])
    reports = [c for c in collected if c["role"] == "actor"]
    seconds = {name: sum(r["seconds"][name] for r in reports) for name in reports[0]["seconds"]}
    total = sum(seconds.values())
    working = total - seconds["wait"]
    learner_seconds = next(c["seconds"] for c in collected if c["role"] == "learner")
    steps = sum(r["env_steps"] for r in reports)
    # The actors' time in the job, without the processes' start and the job's discovery and
    # linger (the learner's seconds count them): the rate bench.product_path's jobs report.
    in_job = max(sum(r["seconds"].values()) for r in reports)
    return {
        "task": task,
        "actors": actors,
        "env_steps": steps,
        "job_seconds": learner_seconds,
        "steps_per_s": steps / learner_seconds,
        "steps_per_s_in_job": steps / in_job if in_job > 0 else float("nan"),
        "actor_seconds": seconds,
        "shares": {name: value / total for name, value in seconds.items()},
        "bus_share_of_working_time": seconds["bus"] / working if working > 0 else float("nan"),
    }


# -- the benchmark ----------------------------------------------------------------------------


def run(quick: bool = False, repeats: int = 3) -> dict[str, Any]:
    refusal = netns_refusal()
    if refusal:
        return {"skipped": refusal}
    repeats = 1 if quick else repeats
    window_s, publishes = (1.5, 15) if quick else (3.0, 50)
    job_steps = (
        {"cartpole": 8_192, "emitter": 4_096} if quick else {"cartpole": 40_960, "emitter": 20_480}
    )
    layouts: dict[str, Any] = {}
    for hosts in (1, 2):
        with lab(hosts) as netns:
            places = {"loopback": loopback_twin(netns), "netns": netns}
            actors = len(netns.actor_ns)
            runs: dict[str, dict[str, Any]] = {where: {"ingest": []} for where in places}
            for _ in range(repeats):  # interleaved: machine noise hits both sides alike
                for where, placement in places.items():
                    runs[where]["ingest"].append(
                        ingest.run_once(
                            "learner",
                            publishers=actors,
                            shm=False,
                            warmup_s=1.0,
                            window_s=window_s,
                            placement=placement,
                        )
                    )
            for where, placement in places.items():
                runs[where]["weights"] = weights_broadcast.run(
                    actors=actors, publishes=publishes, shm=False, placement=placement
                )
                runs[where]["jobs"] = {
                    task: actor_time(task, placement, steps) for task, steps in job_steps.items()
                }
        layouts[f"{hosts}_hosts"] = summarize(hosts, actors, runs)
    # bench.product_path's APPO budgets, so that the rates compare with its loopback ones.
    appo_counts = appo_actor_counts(
        {"cartpole": 20_000, "emitter": 8_000}
        if quick
        else {"cartpole": 100_000, "emitter": 40_000}
    )
    return {
        "description": (
            "actor hosts and a head as Linux network namespaces on one bridge (veth pairs), "
            f"{ACTORS_PER_HOST} actor processes per host, against the same processes on "
            "loopback; zenoh shared memory off on both sides; ingest = bench.ingest learner "
            "path, weights = bench.weights_broadcast (1 MiB), actor time = real CartPole and "
            "emitter PPO jobs (LearnerService on the head, SimActor processes on the hosts)"
        ),
        "repeats": repeats,
        "layouts": layouts,
        "appo_actor_counts": appo_counts,
    }


def appo_actor_counts(job_steps: dict[str, int]) -> dict[str, dict[str, Any]]:
    """The scale model's check at its larger counts (docs/performance.md): each task's APPO job
    with 2 actors on each of :data:`SCALE_HOSTS` hosts, beside the same processes on loopback
    (one job each, loopback first). ``{task: {actors: {"loopback": ..., "netns": ...}}}``."""
    out: dict[str, dict[str, Any]] = {task: {} for task in job_steps}
    for hosts in SCALE_HOSTS:
        with lab(hosts) as netns:
            for task, steps in job_steps.items():
                out[task][str(len(netns.actor_ns))] = {
                    where: _job_summary(actor_time(task, placement, steps, algorithm="appo"))
                    for where, placement in (("loopback", loopback_twin(netns)), ("netns", netns))
                }
    return out


def _job_summary(job: dict[str, Any]) -> dict[str, Any]:
    return {
        "steps_per_s": job["steps_per_s"],
        "steps_per_s_in_job": job["steps_per_s_in_job"],
        "actor_shares": job["shares"],
        "actor_bus_share_of_working_time": job["bus_share_of_working_time"],
    }


def summarize(hosts: int, actors: int, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"hosts": hosts, "actors": actors}
    for where, measured in runs.items():
        out[where] = {
            "ingest_rows_per_s": median([r["rows_per_s"] for r in measured["ingest"]]),
            "weights_all_actors_ms": measured["weights"]["all_actors_ms"],
            "weights_complete": measured["weights"]["complete_publishes"],
            "weights_publishes": measured["weights"]["publishes"],
            "jobs": {task: _job_summary(job) for task, job in measured["jobs"].items()},
            "raw": measured,
        }
    loop, net = out["loopback"], out["netns"]
    out["ingest_ratio_netns_over_loopback"] = net["ingest_rows_per_s"] / loop["ingest_rows_per_s"]
    out["weights_p50_ratio_netns_over_loopback"] = (
        net["weights_all_actors_ms"]["p50"] / loop["weights_all_actors_ms"]["p50"]
    )
    out["job_ratio_netns_over_loopback"] = {
        task: net["jobs"][task]["steps_per_s"] / loop["jobs"][task]["steps_per_s"]
        for task in net["jobs"]
    }
    return out
