"""Actors on other machines, with Linux network namespaces standing in for the machines.

Four namespaces, all made here and named with a random suffix: a "switch" holding a bridge, and a
head and two actor hosts, each plugged into the bridge by a veth pair with an address in
10.213.7.0/24. The head runs what ``deploy/docker-compose.yml`` runs (router on
tcp/10.213.7.1:7447, API, learner, evaluator, the clients dialling that address, shared memory
off); each actor host runs two ``zenrl actor`` processes dialling the same address, as
``deploy/docker-compose.actors.yml`` does. The API listens on the head's loopback and is queried
with ``ip netns exec <head> curl``, so no traffic leaves the test's namespaces.

The test runs twice: on the open bus compose starts by default, and on the locked-down bus of
docs/scale-out.md (router-acl.json5, a password per role, mutual TLS with a router certificate
naming 10.213.7.1), so authentication and access control are proven across hosts, not only on
loopback. Actors get no ``--id``: as under compose, ``ZENRL_HOST_LABEL`` names their machine in
the ids they make up, which is how the API tells the hosts apart.

Mid-job one actor host is removed the way a machine dies: its cable is pulled first (the veth
deleted, so no FIN or RST reaches the head and only the 2 s zenoh lease can tell), then its
processes are killed and its namespace deleted. The job must still finish and the API must list
only the surviving host's actors.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) for ``ip netns``; skips with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from services.launcher import BusSecurity, zenrl_command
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


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def _netns_refusal() -> str | None:
    """Why this test cannot build namespaces here, or None if it can."""
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    if shutil.which("curl") is None:
        return "curl queries the API from inside the head namespace and is not installed"
    probe = f"zrl-probe-{secrets.token_hex(3)}"
    added = _ip("netns", "add", probe, check=False)
    if added.returncode != 0:
        why = added.stderr.strip()
        return f"`ip netns add` is not permitted (needs root / CAP_SYS_ADMIN): {why}"
    try:
        bridge = _ip("-n", probe, "link", "add", "br0", "type", "bridge", check=False)
        if bridge.returncode != 0:
            return f"cannot create a bridge in a namespace: {bridge.stderr.strip()}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


class Lab:
    """The namespaces, the links between them and the processes in them; ``close`` undoes all."""

    def __init__(self, workdir: Path) -> None:
        self.prefix = f"zrl-{secrets.token_hex(3)}"
        self.switch = f"{self.prefix}-sw"
        self.workdir = workdir
        self.namespaces: list[str] = []
        self.processes: dict[str, tuple[str, subprocess.Popen[bytes]]] = {}  # name -> (ns, proc)

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def build(self, hosts: dict[str, str]) -> None:
        self._add_namespace(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for host, address in hosts.items():
            ns = self.ns(host)
            self._add_namespace(ns)
            # The host's end is its eth0; the switch's end is a bridge port named after the host.
            _ip("-n", self.switch, "link", "add", f"p-{host}", "type", "veth",
                "peer", "name", "eth0", "netns", ns)  # fmt: skip
            _ip("-n", self.switch, "link", "set", f"p-{host}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def _add_namespace(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self.namespaces.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def spawn(self, host: str, name: str, service: str, env: dict[str, str], *args: str) -> None:
        log_dir = self.workdir / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        with open(log_dir / f"{name}.log", "ab") as log:
            # `ip netns exec` execs the command, so the Popen's pid is the zenrl process itself.
            process = subprocess.Popen(
                ["ip", "netns", "exec", self.ns(host), *zenrl_command(service), *args],
                env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip
        self.processes[name] = (self.ns(host), process)

    def unplug(self, host: str) -> None:
        """Pull the host's cable: deleting the switch's end of the veth pair deletes both ends."""
        _ip("-n", self.switch, "link", "del", f"p-{host}")

    def remove(self, host: str) -> None:
        """Kill every process in the host's namespace, then delete the namespace."""
        ns = self.ns(host)
        self._kill(ns, signal.SIGKILL, 0)
        _ip("netns", "del", ns)
        self.namespaces.remove(ns)
        self.processes = {k: (where, p) for k, (where, p) in self.processes.items() if where != ns}

    def exited(self) -> list[str]:
        """Processes that ended by themselves (every service here should run until stopped)."""
        return [name for name, (_, process) in self.processes.items() if process.poll() is not None]

    def _kill(self, ns: str, sig: int, grace_s: float) -> None:
        mine = [p for where, p in self.processes.values() if where == ns]
        # Anything else in a namespace this test made was started by this test's processes.
        pids = {int(pid) for pid in _ip("netns", "pids", ns, check=False).stdout.split()}
        pids |= {p.pid for p in mine if p.poll() is None}
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        for process in mine:
            try:
                process.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10)

    def close(self) -> None:
        # Actor hosts first, the head's services last, then the namespaces (and with them the
        # veths and the bridge).
        for ns in reversed(self.namespaces):
            self._kill(ns, signal.SIGTERM, 10.0)
        for ns in reversed(self.namespaces):
            self._kill(ns, signal.SIGKILL, 0)
            _ip("netns", "del", ns, check=False)
        self.namespaces.clear()

    def curl(self, host: str, method: str, url: str, body: Any = None) -> tuple[int, Any]:
        """(HTTP status, decoded JSON or None) of a request made inside ``host``'s namespace."""
        command = ["ip", "netns", "exec", self.ns(host), "curl", "-sS", "--max-time", "5",
                   "-X", method, "-H", f"Authorization: Bearer {API_TOKEN}",
                   "-w", "\n%{http_code}", url]  # fmt: skip
        if body is not None:
            command += ["-H", "Content-Type: application/json", "--data-binary", "@-"]
        result = subprocess.run(
            command, input=None if body is None else json.dumps(body), capture_output=True,
            text=True, timeout=15,
        )  # fmt: skip
        text, _, code = result.stdout.rpartition("\n")
        if result.returncode != 0 or not code.isdigit():
            return 0, None  # not listening yet, or timed out
        try:
            return int(code), json.loads(text) if text else None
        except json.JSONDecodeError:
            return int(code), None

    def log_tails(self, lines: int = 15) -> str:
        tails = []
        for log in sorted((self.workdir / "logs").glob("*.log")):
            tail = log.read_text(errors="replace").splitlines()[-lines:]
            tails.append(f"--- {log.name}\n" + "\n".join(tail))
        return "\n".join(tails)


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
        env.update(security.environment(service))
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
    reason = _netns_refusal()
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
        security = BusSecurity.generate(lab.workdir / "secrets", router_names=[f"IP:{HEAD_IP}"])
    head = lab.workdir / "head"
    for service in ("router", "api", "learner", "evaluator"):
        env = _environment(head, service, security, api_host="127.0.0.1", api_port="8642",
                           api_token=API_TOKEN)  # fmt: skip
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
        return lab.curl("head", method, f"{API_URL}{path}", body)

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
    _wait_for(lab, lambda: _hosts(job().get("actors_alive", [])) == everyone, 120,
              f"actors from both hosts on the job ({everyone})")  # fmt: skip
    _wait_for(lab, lambda: job().get("env_steps", 0) >= BUDGET_STEPS // 5, 120, "progress")
    before = job()
    assert before["state"] == "running" and before["env_steps"] < BUDGET_STEPS, (
        f"the job ended before the host could be removed mid-job: {before['state']}, "
        f"{before['env_steps']} steps; raise BUDGET_STEPS"
    )

    lab.unplug("a2")
    unplugged = time.monotonic()
    lab.remove("a2")
    _wait_for(lab, lambda: _hosts(job().get("actors_alive", [])) == {"a1": ACTORS_PER_HOST}, 15,
              "only host a1's actors to be listed")  # fmt: skip
    gone_after = time.monotonic() - unplugged

    done = _wait_for(lab, lambda: (j := job()).get("state") in ("done", "failed", "stopped") and j,
                     180, "the job to finish")  # fmt: skip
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
