"""Ray against plain processes with actors on two "machines" (issue 25): network namespaces
from :mod:`bench.netns_lab`, a head and a second host on one bridge, one actor on each.

- plain: ``zenrl router``, ``api``, ``learner``, ``evaluator`` and one ``zenrl actor`` in the head
  namespace, one ``zenrl actor`` in the other, as compose and ``docs/scale-out.md`` run them;
- Ray: a Ray head in the head namespace and a Ray worker node in the other, then
  ``zenrl up --ray ADDRESS --actors 2`` (the actors spread, one per node).

The same measures as :mod:`bench.ray_stack`: start-up to the job's first env steps (Ray's nodes
already up), then the emitter PPO job's env steps per second. Needs root for ``ip netns``.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.job_pace import ACTORS, compared, measure_job
from bench.netns_bus import job_experiment
from bench.netns_lab import Lab, netns_refusal
from bench.ray_head import start_ray_nodes

SUBNET = "10.214.11"  # neither tests/test_netns.py's nor tests/test_ray_netns.py's
HEAD_IP, NODE_IP = f"{SUBNET}.1", f"{SUBNET}.2"
TOKEN = "bench-ray-netns"
API = f"http://{HEAD_IP}:8642"


def _env(workdir: Path, **zenrl: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENRL_")}
    env.update(
        PYTHONUNBUFFERED="1",
        RAY_AUTH_MODE="disabled",
        ZENRL_SHM="false",
        ZENRL_VAR_DIR=str(workdir / "var"),
        ZENRL_API_TOKEN=TOKEN,
        ZENRL_LOG_LEVEL="WARNING",
    )
    env.update({f"ZENRL_{k.upper()}": v for k, v in zenrl.items()})
    return env


def _measure(lab: Lab, started: float, warm_s: float, window_s: float) -> dict[str, Any]:
    body = {"experiment": job_experiment("emitter", ACTORS, 10_000_000)}
    deadline = time.monotonic() + 120
    while True:
        status, job = lab.curl("head", "POST", f"{API}/jobs", body, token=TOKEN)
        if status == 201 or status == 200:
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"the API refused the job ({status})\n{lab.log_tails()}")
        time.sleep(0.2)

    def steps() -> int:
        status, state = lab.curl("head", "GET", f"{API}/jobs/{job['id']}", token=TOKEN)
        return int(state["env_steps"]) if status == 200 and state else 0

    def stop() -> None:
        lab.curl("head", "POST", f"{API}/jobs/{job['id']}/stop", token=TOKEN)

    return measure_job(steps, stop, started, warm_s, window_s, poll_s=0.2)


def plain(warm_s: float, window_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="zenrl-bench-raynetns-") as work:
        workdir = Path(work)
        lab = Lab(workdir)
        try:
            lab.build({"head": HEAD_IP, "node2": NODE_IP})
            router = f"tcp/{HEAD_IP}:7447"
            started = time.monotonic()
            lab.spawn("head", "router", "router", _env(workdir, mode="router", listen=router))
            client = _env(workdir, mode="client", connect=router)
            lab.spawn("head", "api", "api", dict(client, ZENRL_API_HOST=HEAD_IP))
            for service in ("learner", "evaluator"):
                lab.spawn("head", service, service, client)
            lab.spawn("head", "actor-head", "sim_actor", dict(client, ZENRL_HOST_LABEL="head"))
            lab.spawn("node2", "actor-node2", "sim_actor", dict(client, ZENRL_HOST_LABEL="node2"))
            return _measure(lab, started, warm_s, window_s)
        finally:
            lab.close()


def on_ray(warm_s: float, window_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="zenrl-bench-raynetns-") as work:
        workdir = Path(work)
        temp = tempfile.mkdtemp(prefix="zr-", dir="/tmp")  # Ray's socket paths stay short
        lab = Lab(workdir)
        env = _env(workdir)
        try:
            lab.build({"head": HEAD_IP, "node2": NODE_IP})
            address = start_ray_nodes(lab, HEAD_IP, NODE_IP, temp, env)
            started = time.monotonic()
            up = [
                sys.executable,
                "-m",
                "services.cli",
                "up",
                "--ray",
                address,
                "--actors",
                str(ACTORS),
            ]
            done = lab.run("head", up, env, timeout=180)
            if done.returncode != 0:
                raise RuntimeError(f"zenrl up --ray failed: {done.stderr[-2000:]}")
            return _measure(lab, started, warm_s, window_s)
        finally:
            lab.close()
            shutil.rmtree(temp, ignore_errors=True)


def run(quick: bool = False) -> dict[str, Any]:
    reason = netns_refusal()
    if reason:
        return {"skipped": reason}
    warm_s, window_s = (5.0, 10.0) if quick else (10.0, 30.0)
    results = {"plain": plain(warm_s, window_s), "ray": on_ray(warm_s, window_s)}
    return compared(results, warm_s, window_s)
