"""A lab of Linux network namespaces standing in for machines, for tests and benchmarks.

A "switch" namespace holds a bridge; each host is a namespace plugged into it by a veth pair
(its ``eth0``), with an address of the caller's choosing. Everything is named with a random
prefix and removed by :meth:`Lab.close`. Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN):
:func:`netns_refusal` says why not, where the machine forbids it.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from services.launcher import zenrl_command


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def netns_refusal() -> str | None:
    """Why this test cannot build namespaces here, or None if it can."""
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    if shutil.which("curl") is None:
        return "curl queries the API from inside the head namespace and is not installed"
    probe = f"zrl-probe-{secrets.token_hex(3)}"
    added = ip("netns", "add", probe, check=False)
    if added.returncode != 0:
        why = added.stderr.strip()
        return f"`ip netns add` is not permitted (needs root / CAP_SYS_ADMIN): {why}"
    try:
        bridge = ip("-n", probe, "link", "add", "br0", "type", "bridge", check=False)
        if bridge.returncode != 0:
            return f"cannot create a bridge in a namespace: {bridge.stderr.strip()}"
    finally:
        ip("netns", "del", probe, check=False)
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
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")
        for host, address in hosts.items():
            ns = self.ns(host)
            self._add_namespace(ns)
            # The host's end is its eth0; the switch's end is a bridge port named after the host.
            ip(
                "-n",
                self.switch,
                "link",
                "add",
                f"p-{host}",
                "type",
                "veth",
                "peer",
                "name",
                "eth0",
                "netns",
                ns,
            )
            ip("-n", self.switch, "link", "set", f"p-{host}", "master", "br0", "up")
            ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")

    def _add_namespace(self, ns: str) -> None:
        ip("netns", "add", ns)
        self.namespaces.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")

    def spawn(self, host: str, name: str, service: str, env: dict[str, str], *args: str) -> None:
        """Run ``zenrl <service>`` in ``host``'s namespace until the lab closes."""
        self.start(host, name, [*zenrl_command(service), *args], env)

    def start(self, host: str, name: str, argv: list[str], env: dict[str, str]) -> None:
        """Run ``argv`` in ``host``'s namespace until the lab closes (its output in the logs)."""
        log_dir = self.workdir / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        with open(log_dir / f"{name}.log", "ab") as log:
            # `ip netns exec` execs the command, so the Popen's pid is the command itself.
            process = subprocess.Popen(
                ["ip", "netns", "exec", self.ns(host), *argv],
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        self.processes[name] = (self.ns(host), process)

    def run(
        self, host: str, argv: list[str], env: dict[str, str], timeout: float = 120.0
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` to its end in ``host``'s namespace."""
        return subprocess.run(
            ["ip", "netns", "exec", self.ns(host), *argv],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )

    def unplug(self, host: str) -> None:
        """Pull the host's cable: deleting the switch's end of the veth pair deletes both ends."""
        ip("-n", self.switch, "link", "del", f"p-{host}")

    def remove(self, host: str) -> None:
        """Kill every process in the host's namespace, then delete the namespace."""
        ns = self.ns(host)
        self._kill(ns, signal.SIGKILL, 0)
        ip("netns", "del", ns)
        self.namespaces.remove(ns)
        self.processes = {k: (where, p) for k, (where, p) in self.processes.items() if where != ns}

    def exited(self) -> list[str]:
        """Processes that ended by themselves (every service here should run until stopped)."""
        return [name for name, (_, process) in self.processes.items() if process.poll() is not None]

    def _kill(self, ns: str, sig: int, grace_s: float) -> None:
        mine = [p for where, p in self.processes.values() if where == ns]
        # Anything else in a namespace this test made was started by this test's processes.
        pids = {int(pid) for pid in ip("netns", "pids", ns, check=False).stdout.split()}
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
            ip("netns", "del", ns, check=False)
        self.namespaces.clear()

    def curl(
        self, host: str, method: str, url: str, body: Any = None, token: str = ""
    ) -> tuple[int, Any]:
        """(HTTP status, decoded JSON or None) of a request made inside ``host``'s namespace.

        A GET is polled again by its caller, so 5 s bound it; anything else may not be sent twice
        (a second POST /jobs is a second job), so it gets 30 s: on 2 cores shared by every
        "host", the API once took over 5 s to accept a job while the actors started."""
        command = [
            "ip",
            "netns",
            "exec",
            self.ns(host),
            "curl",
            "-sS",
            "--max-time",
            "5" if method == "GET" else "30",
            "-X",
            method,
            "-H",
            f"Authorization: Bearer {token}",
            "-w",
            "\n%{http_code}",
            url,
        ]
        if body is not None:
            command += ["-H", "Content-Type: application/json", "--data-binary", "@-"]
        result = subprocess.run(
            command,
            input=None if body is None else json.dumps(body),
            capture_output=True,
            text=True,
            timeout=15,
        )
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
