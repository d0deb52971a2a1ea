"""Ray's overhead against plain processes (issue 25): the same job on the embedded stack's
processes (``services/launcher.py``, as ``zenrl up`` starts them) and on a Ray head with
``zenrl up --ray``'s processes, one run of each in this benchmark.

For each: start-up, from starting the stack to the job's first env steps; and the emitter PPO
job's steady-state env steps per second over a window after a warm-up (the learner's pace and the
actors' together, as the job runs). Ray's head itself is started before its clock starts: it is
the cluster the user already has. ``python -m bench.run --only ray_stack``.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench import ray_netns
from bench.job_pace import ACTORS, compared, measure_job
from bench.netns_bus import job_experiment
from services.common.api_client import ApiClient


def _measure(client: ApiClient, started: float, warm_s: float, window_s: float) -> dict[str, Any]:
    job = client.submit(job_experiment("emitter", ACTORS, 10_000_000))
    return measure_job(
        lambda: int(client.job(job["id"])["env_steps"]),
        lambda: client.stop(job["id"]),
        started,
        warm_s,
        window_s,
    )


def plain(warm_s: float, window_s: float) -> dict[str, Any]:
    from services.launcher import Stack

    with tempfile.TemporaryDirectory(prefix="zenrl-bench-ray-") as var:
        started = time.monotonic()
        stack = Stack(var_dir=Path(var), actors=ACTORS, log_level="WARNING")
        stack.start()
        try:
            client = ApiClient(stack.api_url, stack.token)
            try:
                return _measure(client, started, warm_s, window_s)
            finally:
                client.close()
        finally:
            stack.stop()


def on_ray(warm_s: float, window_s: float) -> dict[str, Any]:
    from bench.ray_head import RayHead
    from services.launcher import free_port
    from services.ray_stack import cluster

    with RayHead() as head, tempfile.TemporaryDirectory(prefix="zenrl-bench-ray-") as var:
        plan = cluster.ClusterPlan(actors=ACTORS, zenoh_port=free_port(), api_port=free_port())
        started = time.monotonic()
        cluster.up(head.address, plan, {"ZENRL_VAR_DIR": var, "ZENRL_LOG_LEVEL": "WARNING"})
        try:
            url, token = cluster.api_access(head.address)
            client = ApiClient(url, token)
            try:
                while not client.healthy():
                    time.sleep(0.1)
                return _measure(client, started, warm_s, window_s)
            finally:
                client.close()
        finally:
            cluster.down(head.address)


def run(quick: bool = False) -> dict[str, Any]:
    warm_s, window_s = (5.0, 10.0) if quick else (10.0, 30.0)
    layouts: dict[str, Callable[[float, float], dict[str, Any]]] = {
        "plain": plain,
        "ray": on_ray,
    }
    results = {name: measure(warm_s, window_s) for name, measure in layouts.items()}
    # Then the same with one actor on each of two namespace nodes.
    return {**compared(results, warm_s, window_s), "two_nodes": ray_netns.run(quick=quick)}
