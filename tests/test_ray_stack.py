"""zenrl on a real Ray cluster (services/ray_stack): a Ray head started here, every service a
named, detached Ray actor, experience and weights over zenoh as everywhere else.

One node for now: the job trains to done, a SIGKILLed actor process is restarted by Ray and
rejoins, and ``zenrl scale`` grows and shrinks the pool while a job runs. Every test cleans up
its Ray processes (the head is started in its own session and stopped with it).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bench.ray_head import RayHead
from services.common.api_client import ApiClient, ApiError
from services.launcher import free_port
from services.launcher_security import BusSecurity
from tests.fakes import tiny_cartpole_experiment

ray = pytest.importorskip("ray")

from services.ray_stack import cluster  # noqa: E402 (after the skip: it needs ray)
from services.ray_stack.commands import status_rows  # noqa: E402

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def ray_head() -> Iterator[str]:
    """A Ray head on this machine (bench/ray_head.py), stopped with all its processes."""
    with RayHead() as head:
        yield head.address


@pytest.fixture()
def stack(ray_head: str, tmp_path: Path) -> Iterator[tuple[str, ApiClient]]:
    """zenrl up on the Ray head: 2 actors; the address and an API client."""
    plan = cluster.ClusterPlan(actors=2, zenoh_port=free_port(), api_port=free_port())
    started = time.monotonic()
    infos = cluster.up(ray_head, plan, {"ZENRL_VAR_DIR": str(tmp_path), "ZENRL_LOG_LEVEL": "INFO"})
    print(f"\nzenrl up on Ray: {len(infos)} processes in {time.monotonic() - started:.1f} s")
    url, token = cluster.api_access(ray_head)
    client = ApiClient(url, token)
    assert cluster.wait_until(client.healthy, 30)
    try:
        yield ray_head, client
    finally:
        client.close()
        cluster.down(ray_head)


def long_job(actors: int = 2, env_steps: int = 40_000) -> dict[str, Any]:
    return tiny_cartpole_experiment(
        budget={"env_steps": env_steps},
        actors={"count": actors, "batch_size": 64},
    )


def wait_for(predicate: Any, timeout_s: float, describe: Any = None) -> float:
    """Seconds until ``predicate()`` held; fails the test past ``timeout_s``, with what
    ``describe()`` says of the state then."""
    started = time.monotonic()
    held = cluster.wait_until(predicate, timeout_s)
    assert held, f"not within {timeout_s} s: {describe() if describe else ''}"
    return time.monotonic() - started


def test_every_process_is_a_named_ray_actor_and_a_job_trains_to_done(
    stack: tuple[str, ApiClient],
) -> None:
    address, client = stack
    hosts = cluster.status(address)["hosts"]
    assert sorted(h["role"] for h in hosts.values()) == sorted(
        ["router", "api", "learner", "evaluator", "actor", "actor"]
    )
    assert all(h["alive"] and h["pid"] > 0 and h["node_id"] for h in hosts.values())
    with pytest.raises(RuntimeError, match="already runs"):  # one zenrl per Ray cluster
        cluster.up(address, cluster.ClusterPlan(actors=1), {})
    bad = tiny_cartpole_experiment(algorithm={"name": "ppo", "config": {"n_steps": -1}})
    with pytest.raises(ApiError, match="422"):  # the API on Ray checks algorithms as zenrl api
        client.submit(bad)
    job = client.submit(tiny_cartpole_experiment())
    final = client.wait(job["id"], timeout=240)
    assert final["state"] == "done", final
    assert final["final_evaluation"] is not None


def test_a_sigkilled_actor_is_restarted_by_ray_and_rejoins_its_job(
    stack: tuple[str, ApiClient],
) -> None:
    address, client = stack
    job = client.submit(long_job())
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 60)
    victim = cluster.status(address)["hosts"]["zenrl-actor-0"]
    os.kill(victim["pid"], signal.SIGKILL)

    def restarted() -> bool:
        host = cluster.status(address, timeout_s=2)["hosts"]["zenrl-actor-0"]
        return bool(host.get("alive")) and host.get("pid") != victim["pid"]

    restart_s = wait_for(restarted, 30)
    again = cluster.status(address)["hosts"]["zenrl-actor-0"]
    assert again["restarts"] == victim["restarts"] + 1

    def rejoined() -> bool:
        state = client.job(job["id"])
        assert state["state"] == "running", state  # the job must still need its actors
        return again["instance_id"] in state["actors_alive"]

    def seen() -> str:
        state = client.job(job["id"])
        hosts = cluster.status(address, timeout_s=2)["hosts"]
        return f"job {state['state']}, actors {state['actors_alive']}, hosts {hosts}"

    rejoin_s = wait_for(rejoined, 10, seen)
    print(f"\nRay restart {restart_s:.1f} s; rejoined the job {rejoin_s:.1f} s later")
    assert client.wait(job["id"], timeout=300)["state"] == "done"


def test_zenrl_scale_grows_and_shrinks_the_pool_while_a_job_runs(
    stack: tuple[str, ApiClient],
) -> None:
    address, client = stack
    job = client.submit(long_job(actors=8, env_steps=60_000))
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 60)
    started = time.monotonic()
    assert len(cluster.scale(address, 6)) == 6
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 6, 10)
    grow_s = time.monotonic() - started
    started = time.monotonic()
    assert len(cluster.scale(address, 2)) == 2
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 10)
    shrink_s = time.monotonic() - started
    print(f"\nscale 2 -> 6: the API saw 6 after {grow_s:.1f} s; 6 -> 2: {shrink_s:.1f} s")
    rows = status_rows(address)
    serving = [r for r in rows if r["role"] == "actor" and r["job"] == job["id"]]
    assert len(serving) == 2 and all(r["alive"] for r in serving)
    assert client.wait(job["id"], timeout=300)["state"] == "done"


def test_the_cli_trains_lists_and_scales_the_cluster_on_ray(
    stack: tuple[str, ApiClient], tmp_path: Path
) -> None:
    address, _ = stack
    experiment = tmp_path / "tiny.toml"
    experiment.write_text(_toml(tiny_cartpole_experiment()))
    env = dict(os.environ, RAY_AUTH_MODE="disabled")

    def zenrl(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "services.cli", *argv],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )

    trained = zenrl("train", str(experiment), "--ray", address, "--json")
    assert trained.returncode == 0, trained.stderr[-2000:]
    assert json.loads(trained.stdout.strip().splitlines()[-1])["state"] == "done"
    scaled = zenrl("scale", "--actors", "3", "--address", address)
    assert scaled.returncode == 0, scaled.stderr[-2000:]
    listed = zenrl("cluster", "status", "--address", address, "--json")
    assert listed.returncode == 0, listed.stderr[-2000:]
    rows = json.loads(listed.stdout.strip().splitlines()[-1])
    assert sum(r["role"] == "actor" and r["alive"] for r in rows) == 3
    assert {"name", "role", "node_ip", "pid", "restarts", "job"} <= set(rows[0])


def _toml(table: dict[str, Any], prefix: str = "") -> str:
    """A TOML file of nested tables of plain values (the test experiment)."""
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    lines = [f"[{prefix}]"] if prefix and scalars else []
    lines += [f"{k} = {json.dumps(v)}" for k, v in scalars.items()]
    for key, sub in table.items():
        if isinstance(sub, dict):
            lines.append(_toml(sub, f"{prefix}.{key}" if prefix else key))
    return "\n".join(lines) + "\n"


def test_the_locked_down_bus_works_on_ray(ray_head: str, tmp_path: Path) -> None:
    """Passwords per role, the router's access-control config and mutual TLS, as `zenrl up
    --secure` gives the embedded stack; the router's certificate names the head's address.
    The files travel by value (bus_files): with the originals deleted after `up`, an actor
    started later still signs in over TLS and serves the job."""
    ip = cluster.head_ip(ray_head)
    security = BusSecurity.generate(tmp_path / "secrets", tls=True, router_names=[f"IP:{ip}"])
    plan = cluster.ClusterPlan(actors=2, zenoh_port=free_port(), api_port=free_port())
    cluster.up(ray_head, plan, {"ZENRL_VAR_DIR": str(tmp_path / "var")}, security)
    try:
        assert cluster.status(ray_head)["plan"]["router_endpoint"].startswith(f"tls/{ip}:")
        shutil.rmtree(tmp_path / "secrets")  # as on a node that never had them
        url, token = cluster.api_access(ray_head)
        with contextlib.closing(ApiClient(url, token)) as client:
            assert cluster.wait_until(client.healthy, 30)
            job = client.submit(long_job(actors=3, env_steps=60_000))
            wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 60)
            assert len(cluster.scale(ray_head, 3)) == 3
            wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 3, 10)
            final = client.wait(job["id"], timeout=240)
        assert final["state"] == "done", final
    finally:
        cluster.down(ray_head)
