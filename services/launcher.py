"""The embedded stack: router, API, learner, evaluator and N actors as local processes.

Every process runs the same ``zenrl`` subcommand that ``deploy/docker-compose.yml`` runs, with
the same ``ZENRL_*`` variables, so tests of this stack exercise what compose starts. With a
:class:`BusSecurity` the stack runs on the locked-down bus of docs/scale-out.md: the router
carries ``deploy/zenoh/router-acl.json5``, each service signs in as its role, and with
certificates every link is mutual TLS (its identities: ``launcher_security.py``).

Once up, the stack supervises its children: one that exits is reaped and started again, under
the same name, command, environment and log file, after a backoff that grows while it keeps
crashing (:class:`RestartPolicy`).
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from services.launcher_commands import SERVICE_COMMANDS
from services.launcher_security import (
    BUS_IDENTITY_VARIABLES,
    REPO,
    SERVICE_ROLES,
    ZENOH_CONFIG_DIR,
    BusSecurity,
)

__all__ = [
    "REPO",
    "SERVICE_ROLES",
    "ZENOH_CONFIG_DIR",
    "BusSecurity",
    "RestartPolicy",
    "Stack",
    "free_port",
    "zenrl_command",
]

log = logging.getLogger("zenrl.launcher")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def zenrl_command(service: str) -> list[str]:
    """The service's command line; the ``zenrl`` script beside this Python if it is there."""
    script = Path(sys.executable).with_name("zenrl")
    if not script.exists():
        found = shutil.which("zenrl")
        script = Path(found) if found else script
    head = [str(script)] if script.exists() else [sys.executable, "-m", "services.cli"]
    return head + SERVICE_COMMANDS[service][1:]


SUPERVISE_PERIOD_S = 0.5
"""How often the supervisor looks for dead children: a death is noticed within half a second,
for a few ``waitpid`` calls a second."""


@dataclass(frozen=True)
class RestartPolicy:
    """How long the supervisor waits before starting a dead child again."""

    first_delay_s: float = 0.5
    """A one-off crash costs the role half a second, and a crash loop cannot spin the CPU."""
    max_delay_s: float = 30.0
    """A child that cannot start (bad settings, port taken) is still retried twice a minute,
    without a log line and a process start every half second."""
    reset_after_s: float = 60.0
    """A child that stayed up this long did not die of the same cause that killed it last time;
    its next restart is quick again."""

    def delay_s(self, previous_delay_s: float | None, uptime_s: float) -> float:
        """The wait before the next restart of a child that exited after ``uptime_s`` up, whose
        last restart waited ``previous_delay_s`` (``None``: it never was restarted)."""
        if previous_delay_s is None or uptime_s >= self.reset_after_s:
            return self.first_delay_s
        return min(self.max_delay_s, 2.0 * previous_delay_s)


@dataclass
class _Child:
    """What the supervisor needs to start a child again, and where its backoff stands."""

    service: str
    environment: dict[str, str]
    started_at: float = 0.0  # time.monotonic() at the last start
    last_delay_s: float | None = None  # the wait before its last restart; None: none yet
    restart_at: float | None = None  # set while it is dead and waiting out its delay


@dataclass
class Stack:
    var_dir: Path
    actors: int = 2
    api_port: int = 0  # 0: pick a free port
    zenoh_port: int = 0
    token: str = ""
    log_level: str = "INFO"
    security: BusSecurity | None = None  # None: an open bus on loopback
    supervise: bool = True  # False: start() leaves dead children dead
    restart_policy: RestartPolicy = field(default_factory=RestartPolicy)
    processes: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict, init=False)
    """How many times the supervisor has restarted each child."""
    _children: dict[str, _Child] = field(default_factory=dict, init=False, repr=False)
    # The supervisor thread, kill, spawn and stop all touch processes and _children.
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _supervisor: threading.Thread | None = field(default=None, init=False, repr=False)
    _stop_supervising: threading.Event = field(
        default_factory=threading.Event, init=False, repr=False
    )

    def __post_init__(self) -> None:
        self.var_dir = Path(self.var_dir).resolve()
        self.api_port = self.api_port or free_port()
        self.zenoh_port = self.zenoh_port or free_port()
        self.token = self.token or secrets.token_urlsafe(24)
        self.log_dir = self.var_dir / "logs"
        if self.security is not None and self.security.actor_hosts:
            raise ValueError(
                "per-host actor identities are for actors on other machines; "
                "the embedded stack's actors share the `actor` identity"
            )

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    @property
    def router_endpoint(self) -> str:
        if self.security is not None and self.security.scheme == "tls":
            return f"tls/localhost:{self.zenoh_port}"  # the name the router's certificate holds
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def environment(self, service: str) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            ZENRL_VAR_DIR=str(self.var_dir),
            ZENRL_API_HOST="127.0.0.1",
            ZENRL_API_PORT=str(self.api_port),
            ZENRL_API_URL=self.api_url,
            ZENRL_API_TOKEN=self.token,
            ZENRL_LOG_LEVEL=self.log_level,
            PYTHONUNBUFFERED="1",
        )
        for name in ("ZENRL_API_TLS_CERT", "ZENRL_API_TLS_KEY"):
            env.pop(name, None)  # the embedded API serves plain http on loopback (api_url)
        env.pop("ZENRL_ACL_ACTOR_HOSTS", None)  # a router setting; only BusSecurity sets it
        if service == "router":
            env.update(ZENRL_MODE="router", ZENRL_LISTEN=self.router_endpoint)
            env.pop("ZENRL_CONNECT", None)
        else:
            env.update(ZENRL_MODE="client", ZENRL_CONNECT=self.router_endpoint)
            env.pop("ZENRL_LISTEN", None)
        if self.security is not None:
            # The stack's own bus identities, not whatever the caller's shell was set up for.
            for name in BUS_IDENTITY_VARIABLES:
                env.pop(name, None)
            env.update(self.security.environment(service))
        return env

    def spawn(self, name: str, service: str) -> subprocess.Popen[bytes]:
        """Start child ``name`` running ``service``, its output appended to ``logs/<name>.log``.
        If it already runs, return it: a caller restarting a child by hand and the supervisor
        must not leave two of it running, one of them unknown to :meth:`stop`."""
        with self._lock:
            running = self.processes.get(name)
            if running is not None and running.poll() is None:
                if self._children[name].service != service:
                    raise ValueError(f"{name} already runs {self._children[name].service}")
                return running
            child = _Child(service, self.environment(service))
            self._children[name] = child
            self.restarts.setdefault(name, 0)
            return self._launch(name, child, time.monotonic())

    def _launch(self, name: str, child: _Child, now: float) -> subprocess.Popen[bytes]:
        """Start the child's process; the caller holds the lock."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        child.started_at, child.restart_at = now, None
        with open(self.log_dir / f"{name}.log", "ab") as log:  # the child keeps its own copy
            process = subprocess.Popen(
                zenrl_command(child.service),
                env=child.environment,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,  # Ctrl-C reaches the launcher, which stops children
            )
        self.processes[name] = process
        return process

    def start(self, ready_timeout: float = 90.0) -> None:
        self.spawn("router", "router")
        self._wait_port(self.zenoh_port, ready_timeout)
        self.spawn("api", "api")
        self.spawn("learner", "learner")
        self.spawn("evaluator", "evaluator")
        for i in range(self.actors):
            self.spawn(f"actor-{i + 1}", "sim_actor")
        self.wait_ready(ready_timeout)
        if self.supervise:
            self.start_supervisor()

    # -- supervision ---------------------------------------------------------------------------
    def supervise_once(self, now: float | None = None) -> None:
        """One pass: reap every dead child, and start again those whose backoff is over.

        ``now`` is a ``time.monotonic()`` reading; tests pass their own to step the backoff
        without sleeping through it."""
        now = time.monotonic() if now is None else now
        with self._lock:
            for name, process in list(self.processes.items()):
                if process.poll() is None:  # poll() also reaps it, so no zombie is left
                    continue
                child = self._children[name]
                if child.restart_at is None:
                    uptime_s = now - child.started_at
                    child.last_delay_s = self.restart_policy.delay_s(child.last_delay_s, uptime_s)
                    child.restart_at = now + child.last_delay_s
                    log.warning(
                        "%s exited with %s after %.1f s up; restart %d in %.1f s",
                        name,
                        process.returncode,
                        uptime_s,
                        self.restarts[name] + 1,
                        child.last_delay_s,
                    )
                if now >= child.restart_at:
                    try:
                        restarted = self._launch(name, child, now)
                    except OSError:
                        # Counted as one more crash: the next pass waits a longer delay.
                        log.exception("could not restart %s", name)
                        continue
                    self.restarts[name] += 1
                    log.info("restarted %s as pid %d", name, restarted.pid)

    def start_supervisor(self, period_s: float = SUPERVISE_PERIOD_S) -> None:
        """Run :meth:`supervise_once` every ``period_s`` on a thread of its own until
        :meth:`stop_supervisor` (or :meth:`stop`)."""
        if self.supervisor_running:
            return
        self._stop_supervising.clear()
        self._supervisor = threading.Thread(
            target=self._supervise, args=(period_s,), name="zenrl-supervisor", daemon=True
        )
        self._supervisor.start()

    def stop_supervisor(self) -> None:
        self._stop_supervising.set()
        if self._supervisor is not None:
            self._supervisor.join()
            self._supervisor = None

    @property
    def supervisor_running(self) -> bool:
        return self._supervisor is not None and self._supervisor.is_alive()

    def _supervise(self, period_s: float) -> None:
        while not self._stop_supervising.wait(period_s):
            try:
                self.supervise_once()
            except Exception:  # a supervisor that dies quietly supervises nothing
                log.exception("supervisor pass failed")

    def _wait_port(self, port: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._check_alive()
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    return
            time.sleep(0.1)
        raise TimeoutError(f"zenoh router did not listen on {port} within {timeout:.0f} s")

    def wait_ready(self, timeout: float) -> None:
        """Readiness retry: the API answers /healthz once its bus bridge runs."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._check_alive()
            try:
                if httpx.get(f"{self.api_url}/healthz", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"API not ready within {timeout:.0f} s; logs in {self.log_dir}")

    def _check_alive(self) -> None:
        """Start-up only: without router or API the stack cannot come up, so fail at once."""
        with self._lock:
            processes = list(self.processes.items())
        for name, process in processes:
            if process.poll() is not None and name in ("router", "api"):
                raise RuntimeError(
                    f"{name} exited with {process.returncode}; see {self.log_dir / name}.log"
                )

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Signal child ``name`` and wait for it to exit; a running supervisor restarts it."""
        with self._lock:
            process = self.processes[name]
        process.send_signal(sig)
        process.wait(timeout=10)

    def stop(self, timeout: float = 15.0) -> None:
        """Stop the supervisor, so nothing is restarted behind us; then SIGTERM in reverse start
        order (actors first, router last), then SIGKILL."""
        self.stop_supervisor()
        with self._lock:
            for name in reversed(list(self.processes)):
                process = self.processes[name]
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)
                if name in ("api", "router"):
                    self._reap(process, timeout)
            for process in self.processes.values():
                self._reap(process, timeout)

    @staticmethod
    def _reap(process: subprocess.Popen[bytes], timeout: float) -> None:
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)

    def __enter__(self) -> Stack:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
