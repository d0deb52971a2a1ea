"""A Ray head on this machine for a test or a benchmark: started in its own session with
``ray start --head --block``, stopped with its whole process group (nothing left behind)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any

from services.launcher import free_port


def ray_cli() -> str:
    return shutil.which("ray") or str(Path(sys.executable).with_name("ray"))


class RayHead:
    """``with RayHead() as head: ... head.address``. Token auth is off: the cluster is on
    loopback, for the caller's processes only."""

    def __init__(self, cpus: int = 8, node_ip: str = "127.0.0.1") -> None:
        from services.ray_stack.cluster import HEAD_RESOURCE

        os.environ["RAY_AUTH_MODE"] = "disabled"  # for this process's drivers too
        self.temp = tempfile.mkdtemp(prefix="zr-", dir="/tmp")  # Ray's socket paths stay short
        self.address = f"{node_ip}:{free_port()}"
        self.process = subprocess.Popen(
            [
                ray_cli(),
                "start",
                "--head",
                "--block",
                f"--node-ip-address={node_ip}",
                f"--port={self.address.rsplit(':', 1)[1]}",
                f"--num-cpus={cpus}",
                f"--resources={json.dumps({HEAD_RESOURCE: 1})}",
                "--include-dashboard=false",
                "--disable-usage-stats",
                f"--temp-dir={self.temp}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )

    def connect(self, timeout_s: float = 60.0) -> str:
        """Attach this process to the head once it answers; its address."""
        from services.ray_stack import cluster

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                cluster.connect(self.address)
                return self.address
            except ConnectionError:
                if time.monotonic() > deadline or self.process.poll() is not None:
                    raise
                time.sleep(1.0)

    def stop(self) -> None:
        import ray

        ray.shutdown()
        try:
            os.killpg(self.process.pid, signal.SIGTERM)
            self.process.wait(30)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(10)
        subprocess.run(["pkill", "-9", "-f", self.temp], check=False)  # a worker left behind
        shutil.rmtree(self.temp, ignore_errors=True)

    def __enter__(self) -> RayHead:
        self.connect()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def start_ray_nodes(
    lab: Any, head_ip: str, node_ip: str, temp: str, env: dict[str, str], timeout_s: float = 90.0
) -> str:
    """A Ray head in the lab's ``head`` namespace and a Ray worker node in ``node2``
    (:class:`bench.netns_lab.Lab`), both running until the lab closes; returns once both are
    live, the head's address. ``temp`` is the head's (short) session directory."""
    from services.ray_stack.cluster import HEAD_RESOURCE

    address = f"{head_ip}:6379"
    ray_start = [ray_cli(), "start", "--disable-usage-stats", "--block"]
    head = [
        *ray_start,
        "--head",
        f"--node-ip-address={head_ip}",
        "--port=6379",
        "--num-cpus=6",
        f"--resources={json.dumps({HEAD_RESOURCE: 1})}",
        "--include-dashboard=false",
        f"--temp-dir={temp}",
    ]
    lab.start("head", "ray-head", head, env)
    time.sleep(5)  # the worker's first dial must find the head's GCS listening
    worker = [*ray_start, f"--address={address}", f"--node-ip-address={node_ip}", "--num-cpus=4"]
    lab.start("node2", "ray-node2", worker, env)
    count = (
        f"import ray; ray.init(address='{address}', logging_level='ERROR'); "
        "print(sum(1 for n in ray.nodes() if n['Alive']))"
    )
    deadline = time.monotonic() + timeout_s
    while not lab.run("head", [sys.executable, "-c", count], env).stdout.strip().endswith("2"):
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"the two Ray nodes did not meet in {timeout_s} s\n{lab.log_tails()}"
            )
        time.sleep(1.0)
    return address
