"""Actors on other machines, with Linux network namespaces standing in for the machines.

Four namespaces, all made here and named with a random suffix: a "switch" holding a bridge, and a
head and two actor hosts, each plugged into the bridge by a veth pair with an address in
10.213.7.0/24. The head runs what ``deploy/docker-compose.yml`` runs (router on
tcp/10.213.7.1:7447, API, learner, evaluator, the clients dialling that address, shared memory
off); each actor host runs two ``zenrl actor`` processes dialling the same address, as
``deploy/docker-compose.actors.yml`` does. The API listens on the head's loopback and is queried
with ``ip netns exec <head> curl``, so no traffic leaves the test's namespaces.

The test runs twice: on the open bus compose starts by default, and on the locked-down bus of
docs/scale-out.md (router-acl.json5, a password per role and per actor host, mutual TLS with a
router certificate naming 10.213.7.1), so authentication and access control are proven across
hosts, not only on loopback. Actors get no ``--id``: as under compose, ``ZENRL_HOST_LABEL``
names their machine in the ids they make up, which is how the API tells the hosts apart (and,
on the locked-down bus, which ids each host's username may use).

Mid-job one actor host is removed the way a machine dies: its cable is pulled first (the veth
deleted, so no FIN or RST reaches the head and only the 2 s zenoh lease can tell), then its
processes are killed and its namespace deleted. The job must still finish and the API must list
only the surviving host's actors.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) for ``ip netns``; skips with the reason otherwise.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from bench.netns_lab import Lab, netns_refusal
from services.launcher import BusSecurity
from tests.fakes import tiny_cartpole_experiment

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
SUBNET = "10.213.7"
HEAD_IP = f"{SUBNET}.1"
ROUTER_PORT = 7447
API_URL = "http://127.0.0.1:8642"  # the head namespace's own loopback
API_TOKEN = "test-netns-token"
ACTOR_HOSTS = {"a1": f"{SUBNET}.11", "a2": f"{SUBNET}.12"}
ACTORS_PER_HOST = 2
BUDGET_STEPS = 40_000  # long enough that the host goes mid-job, at a fifth of it
T = TypeVar("T")


def _environment(
    workdir: Path, service: str, security: BusSecurity | None, **zenrl: str
) -> dict[str, str]:
    """The ZENRL_* variables that deploy/docker-compose*.yml give ``service``, and no others;
    with ``security``, those of the locked-down bus on top."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENRL_")}
    # What compose's clients dial as tcp/router:7447 (tls/: the name the certificate holds).
    router = f"{'tcp' if security is None else security.scheme}/{HEAD_IP}:{ROUTER_PORT}"
    config = "router.json5" if service == "router" else "client.json5"
    env.update(
        PYTHONUNBUFFERED="1",
        ZENRL_LEASE_MS="2000",
        ZENRL_SHM="false",
        ZENRL_ZENOH_CONFIG=str(ZENOH_DIR / config),
        ZENRL_VAR_DIR=str(workdir / "var"),
    )
    if service == "router":
        env.update(ZENRL_MODE="router", ZENRL_LISTEN=router)
    else:
        env.update(ZENRL_MODE="client", ZENRL_CONNECT=router)
    if security is not None:
        env.update(security.environment(service, zenrl.get("host_label", "")))
    env.update({f"ZENRL_{k.upper()}": v for k, v in zenrl.items()})
    return env


def _hosts(actor_ids: list[str]) -> dict[str, int]:
    """How many of ``actor_ids`` (``actor-<host label>-<random>``) each host runs."""
    counts: dict[str, int] = {}
    for actor_id in actor_ids:
        host = actor_id.split("-")[1]
        counts[host] = counts.get(host, 0) + 1
    return counts


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    reason = netns_refusal()
    if reason:
        pytest.skip(reason)
    lab = Lab(tmp_path)
    try:
        lab.build({"head": f"{HEAD_IP}", **ACTOR_HOSTS})
        yield lab
    finally:
        lab.close()


def _wait_for(lab: Lab, predicate: Callable[[], T | None], timeout: float, what: str) -> T:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if lab.exited():
            raise AssertionError(f"{lab.exited()} exited waiting for {what}\n{lab.log_tails()}")
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{lab.log_tails()}")


@pytest.mark.parametrize("bus", ["open", "locked-down"])
def test_job_survives_losing_an_actor_host(lab: Lab, bus: str) -> None:
    security = None
    if bus == "locked-down":
        if shutil.which("openssl") is None:
            pytest.skip("openssl makes the test certificates")
        security = BusSecurity.generate(
            lab.workdir / "secrets", router_names=[f"IP:{HEAD_IP}"], actor_hosts=tuple(ACTOR_HOSTS)
        )
    head = lab.workdir / "head"
    for service in ("router", "api", "learner", "evaluator"):
        env = _environment(
            head, service, security, api_host="127.0.0.1", api_port="8642", api_token=API_TOKEN
        )
        if service == "learner":
            # Every "host" shares this machine's cores with the others: one torch thread is much
            # faster for a small net on busy cores (services/common/settings.py).
            env["ZENRL_TORCH_THREADS"] = "1"
        lab.spawn("head", service, service, env)
    for host in ACTOR_HOSTS:
        env = _environment(lab.workdir / host, "sim_actor", security, host_label=host)
        for i in range(1, ACTORS_PER_HOST + 1):
            lab.spawn(host, f"{host}-actor-{i}", "sim_actor", env)

    def api(method: str, path: str, body: Any = None) -> tuple[int, Any]:
        return lab.curl("head", method, f"{API_URL}{path}", body, API_TOKEN)

    def job() -> dict[str, Any]:
        code, value = api("GET", f"/jobs/{job_id}")
        return value if code == 200 else {}

    _wait_for(lab, lambda: api("GET", "/healthz")[0] == 200, 120, "the API on the head")
    experiment = tiny_cartpole_experiment(name="netns")
    experiment["algorithm"]["config"] = {"n_steps": 512, "batch_size": 128, "n_epochs": 4}
    experiment["budget"] = {"env_steps": BUDGET_STEPS}
    experiment["actors"] = {"count": len(ACTOR_HOSTS) * ACTORS_PER_HOST, "batch_size": 128}
    code, created = api("POST", "/jobs", {"experiment": experiment})
    assert code == 201, created
    job_id = created["id"]
    submitted = time.monotonic()

    everyone = dict.fromkeys(ACTOR_HOSTS, ACTORS_PER_HOST)
    _wait_for(
        lab,
        lambda: _hosts(job().get("actors_alive", [])) == everyone,
        120,
        f"actors from both hosts on the job ({everyone})",
    )
    _wait_for(lab, lambda: job().get("env_steps", 0) >= BUDGET_STEPS // 5, 120, "progress")
    before = job()
    assert before["state"] == "running" and before["env_steps"] < BUDGET_STEPS, (
        f"the job ended before the host could be removed mid-job: {before['state']}, "
        f"{before['env_steps']} steps; raise BUDGET_STEPS"
    )

    lab.unplug("a2")
    unplugged = time.monotonic()
    lab.remove("a2")
    _wait_for(
        lab,
        lambda: _hosts(job().get("actors_alive", [])) == {"a1": ACTORS_PER_HOST},
        15,
        "only host a1's actors to be listed",
    )
    gone_after = time.monotonic() - unplugged

    done = _wait_for(
        lab,
        lambda: (j := job()).get("state") in ("done", "failed", "stopped") and j,
        180,
        "the job to finish",
    )
    wall = time.monotonic() - submitted
    assert done["state"] == "done", done
    assert done["env_steps"] >= BUDGET_STEPS
    # Both hosts' actors fed the learner, and the tail of the run came from the survivor alone.
    code, curve = api("GET", f"/jobs/{job_id}/curve")
    assert code == 200
    assert set(_hosts([e["actor_id"] for e in curve["episodes"]])) == set(ACTOR_HOSTS)
    last = max(curve["episodes"], key=lambda e: e["env_steps"])
    assert _hosts([last["actor_id"]]) == {"a1": 1}, last

    print(
        f"\nnetns job {job_id} ({bus} bus): {done['env_steps']} env steps, "
        f"{done['updates']} updates in {wall:.1f} s wall (submit to done); "
        f"host a2 pulled at {before['env_steps']} steps, "
        f"its actors gone from the API {gone_after:.1f} s after the cable was pulled"
    )
