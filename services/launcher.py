"""The embedded stack: router, API, learner, evaluator and N actors as local processes.

Every process runs the same ``zenrl`` subcommand that ``deploy/docker-compose.yml`` runs, with
the same ``ZENRL_*`` variables, so tests of this stack exercise what compose starts.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from services.launcher_commands import SERVICE_COMMANDS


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


@dataclass
class Stack:
    var_dir: Path
    actors: int = 2
    api_port: int = 0  # 0: pick a free port
    zenoh_port: int = 0
    token: str = ""
    log_level: str = "INFO"
    processes: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.var_dir = Path(self.var_dir).resolve()
        self.api_port = self.api_port or free_port()
        self.zenoh_port = self.zenoh_port or free_port()
        self.token = self.token or secrets.token_urlsafe(24)
        self.log_dir = self.var_dir / "logs"

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    @property
    def router_endpoint(self) -> str:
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
        if service == "router":
            env.update(ZENRL_MODE="router", ZENRL_LISTEN=self.router_endpoint)
            env.pop("ZENRL_CONNECT", None)
        else:
            env.update(ZENRL_MODE="client", ZENRL_CONNECT=self.router_endpoint)
            env.pop("ZENRL_LISTEN", None)
        return env

    def spawn(self, name: str, service: str) -> subprocess.Popen[bytes]:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - owned by the child
        process = subprocess.Popen(
            zenrl_command(service),
            env=self.environment(service),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the launcher, which stops children in order
        )
        log.close()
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
        for name, process in self.processes.items():
            if process.poll() is not None and name in ("router", "api"):
                raise RuntimeError(
                    f"{name} exited with {process.returncode}; see {self.log_dir / name}.log"
                )

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        process = self.processes[name]
        process.send_signal(sig)
        process.wait(timeout=10)

    def stop(self, timeout: float = 15.0) -> None:
        """SIGTERM in reverse start order (actors first, router last), then SIGKILL."""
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
