"""zenrl on a two-node Ray cluster whose nodes are network namespaces (issue 25).

The lab (``bench/netns_lab.py``) makes a head and a second host, each a namespace on one bridge.
A Ray head runs in the first, a Ray worker node in the second; everything else is what a user
types there: ``zenrl up --ray``, ``zenrl train --ray``, ``zenrl cluster status``. Actors run on
both nodes; an actor on the second node is SIGKILLed, restarted by Ray and rejoins; the pool
grows with ``zenrl scale``; then the second node is stopped mid-job, its actors leave the API,
and the job finishes on the head's. Needs root for ``ip netns`` (skips otherwise).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from bench.netns_lab import Lab, netns_refusal
from bench.ray_head import start_ray_nodes

pytest.importorskip("ray")

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(600)]

SUBNET = "10.214.9"
HEAD_IP, NODE_IP = f"{SUBNET}.1", f"{SUBNET}.2"
RAY_ADDRESS = f"{HEAD_IP}:6379"
API_PORT, ZENOH_PORT = 8642, 7447
TOKEN = "test-ray-netns-token"


def _zenrl(*argv: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *argv]


def _wait(predicate: Callable[[], Any], timeout_s: float, what: str, lab: Lab) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"{what}: not within {timeout_s} s\n{lab.log_tails()}")


@pytest.fixture
def ray_lab(tmp_path: Path) -> Iterator[tuple[Lab, dict[str, str]]]:
    reason = netns_refusal()
    if reason:
        pytest.skip(reason)
    lab = Lab(tmp_path)
    temp = tempfile.mkdtemp(prefix="zr-", dir="/tmp")  # Ray's socket paths must stay short
    env = dict(
        os.environ,
        RAY_AUTH_MODE="disabled",
        ZENRL_VAR_DIR=str(tmp_path / "var"),
        ZENRL_API_TOKEN=TOKEN,
        ZENRL_LOG_LEVEL="INFO",
    )
    try:
        lab.build({"head": HEAD_IP, "node2": NODE_IP})
        assert start_ray_nodes(lab, HEAD_IP, NODE_IP, temp, env) == RAY_ADDRESS
        yield lab, env
    finally:
        lab.close()
        shutil.rmtree(temp, ignore_errors=True)


def _status(lab: Lab, env: dict[str, str]) -> list[dict[str, Any]]:
    done = lab.run("head", _zenrl("cluster", "status", "--address", RAY_ADDRESS, "--json"), env)
    assert done.returncode == 0, done.stderr[-2000:]
    return list(json.loads(done.stdout.strip().splitlines()[-1]))


def _job(lab: Lab) -> dict[str, Any] | None:
    status, jobs = lab.curl("head", "GET", f"http://{HEAD_IP}:{API_PORT}/jobs", token=TOKEN)
    return jobs[0] if status == 200 and jobs else None


def test_a_job_trains_with_actors_on_both_nodes_and_survives_losing_one(
    ray_lab: tuple[Lab, dict[str, str]], tmp_path: Path
) -> None:
    lab, env = ray_lab
    up = lab.run(
        "head",
        _zenrl(
            "up",
            "--ray",
            RAY_ADDRESS,
            "--actors",
            "4",
            "--port",
            str(API_PORT),
            "--zenoh-port",
            str(ZENOH_PORT),
        ),
        env,
        timeout=180,
    )
    assert up.returncode == 0, up.stderr[-3000:]
    actors = [r for r in _status(lab, env) if r["role"] == "actor"]
    assert {r["node_ip"] for r in actors} == {HEAD_IP, NODE_IP}, actors
    experiment = tmp_path / "job.toml"
    experiment.write_text(_JOB_TOML)
    lab.start("head", "train", _zenrl("train", str(experiment), "--ray", RAY_ADDRESS), env)

    labels = {ip.replace(".", "-") for ip in (HEAD_IP, NODE_IP)}

    def both_nodes_serving() -> dict[str, Any] | None:
        job = _job(lab)
        serving = {r["node_ip"] for r in _status(lab, env) if r["job"] and r["alive"]}
        both = bool(job and job["state"] == "running" and serving == {HEAD_IP, NODE_IP})
        # ... and in the API's own view: each actor's machine, named by its id.
        return job if both and job and set(job["actor_nodes"].values()) == labels else None

    _wait(both_nodes_serving, 90, "actors of both nodes on the job, in the API's actor_nodes", lab)

    # SIGKILL of an actor's worker on the second node: Ray restarts it there, and it rejoins.
    victim = next(r for r in _status(lab, env) if r["role"] == "actor" and r["node_ip"] == NODE_IP)
    os.kill(victim["pid"], signal.SIGKILL)  # one pid namespace: only the network is split
    killed_at = time.monotonic()

    def restarted() -> dict[str, Any] | None:
        row = next((r for r in _status(lab, env) if r["name"] == victim["name"]), None)
        fresh = row and row["alive"] and row["pid"] != victim["pid"]
        return row if fresh else None

    again = _wait(restarted, 30, "the killed actor restarted by Ray", lab)
    restart_s = time.monotonic() - killed_at
    assert again["restarts"] == victim["restarts"] + 1

    def rejoined() -> bool:
        job = _job(lab)
        return bool(job and again["instance_id"] in job["actors_alive"])

    _wait(rejoined, 10, "the restarted actor back in the job", lab)
    rejoin_s = time.monotonic() - killed_at - restart_s

    # `zenrl scale` across the two nodes: 4 -> 6, and the API follows.
    scaled_at = time.monotonic()
    scale = lab.run("head", _zenrl("scale", "--actors", "6", "--address", RAY_ADDRESS), env)
    assert scale.returncode == 0, scale.stderr[-2000:]
    _wait(lambda: len((_job(lab) or {}).get("actors_alive", [])) == 6, 10, "6 actors on it", lab)
    grow_s = time.monotonic() - scaled_at
    print(
        f"\ntwo nodes: Ray restart {restart_s:.1f} s, rejoined {rejoin_s:.1f} s later; "
        f"scale 4 -> 6 seen by the API after {grow_s:.1f} s"
    )
    on_node2 = {r["instance_id"] for r in _status(lab, env) if r["node_ip"] == NODE_IP}
    serving = _job(lab)
    assert serving and serving["state"] == "running" and on_node2 & set(serving["actors_alive"])
    lab.remove("node2")  # the machine goes: every process of it killed, its link gone
    gone_at = time.monotonic()

    def node2_gone() -> bool:
        job = _job(lab)
        return bool(job and not on_node2 & set(job["actors_alive"]))

    _wait(node2_gone, 5, "the lost node's actors out of the API", lab)
    print(f"\nthe lost node's actors left the API {time.monotonic() - gone_at:.1f} s after")
    trained = lab.processes["train"][1]
    assert trained.wait(timeout=400) == 0, lab.log_tails()
    job = _job(lab)
    assert job is not None and job["state"] == "done", job


_JOB_TOML = """
name = "ray_netns"
task = "cartpole"
seed = 5

[algorithm]
name = "ppo"

[algorithm.config]
n_steps = 512
batch_size = 128
n_epochs = 2

[budget]
env_steps = 200_000  # still running when the second node goes, after a restart and a resize

[actors]
count = 6
batch_size = 64

[evaluation]
every_updates = 5
episodes = 3
final_episodes = 5
baselines = ["pole_angle", "random"]

[checkpoint]
every_updates = 5
"""
