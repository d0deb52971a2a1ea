"""The Ray actors that host zenrl's services, and the registry that keeps the cluster's plan.

A :class:`ServiceHost` is one zenrl service in one Ray worker process: its ``__init__`` starts
the service with :func:`services.roles.start_role`, exactly as ``zenrl <service>`` does, from
the ``ZENRL_*`` settings that Ray's runtime environment put in the process's environment. Ray
places it, and restarts it when its process dies (``max_restarts``); the host waits out a
backoff before it starts again. Ray carries no experience, weights or control: those go over
zenoh as everywhere else.

The :class:`Registry` (one named, detached actor per cluster) is what a later ``zenrl``
command finds: the settings every service starts from, each host's starts, the pool's size.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import time
from dataclasses import asdict, dataclass
from typing import Any

from services.common.settings import load_settings
from services.ray_stack import bus_files
from services.roles import start_role

log = logging.getLogger(__name__)

NAMESPACE = "zenrl"
REGISTRY_NAME = "zenrl-registry"


@dataclass(frozen=True)
class Backoff:
    """The wait before a restarted host starts its service again: ``first_s``, doubling per
    restart up to ``max_s`` (a crash loop must not hammer the router)."""

    first_s: float = 0.5
    max_s: float = 10.0

    def delay_s(self, restarts: int) -> float:
        return 0.0 if restarts <= 0 else min(self.max_s, self.first_s * 2 ** (restarts - 1))


@dataclass(frozen=True)
class HostInfo:
    name: str
    role: str
    instance_id: str
    node_id: str
    node_ip: str
    hostname: str
    pid: int
    restarts: int
    started_at: float  # time.time() when this start's service came up
    alive: bool


class ServiceHost:
    """One zenrl service in this Ray actor's process."""

    def __init__(self, name: str, role: str, registry: Any, backoff: Backoff) -> None:
        import ray

        self.name, self.role = name, role
        # The registry counts this host's starts: the first is 0 restarts, each Ray restart one
        # more (the process that counted before is gone).
        self.restarts = int(ray.get(registry.host_started.remote(name), timeout=30))
        time.sleep(backoff.delay_s(self.restarts))
        context = ray.get_runtime_context()
        self.node_id = context.get_node_id()
        # The address the node joined Ray with (the one its peers reach it on).
        self.node_ip = next(
            (str(n["NodeManagerAddress"]) for n in ray.nodes() if n["NodeID"] == self.node_id),
            ray.util.get_node_ip_address(),
        )
        # The bus's files came by value (bus_files.pack): onto this node's disk before the
        # settings name them.
        self.files = bus_files.unpack(os.environ, name)
        settings = load_settings()
        if role != "router" and not settings.host_label:
            # Service ids name the Ray node, as they name a compose machine: by its address,
            # the one name that tells apart every node of any cluster (the API's actor_nodes).
            settings = settings.with_overrides(host_label=self.node_ip.replace(".", "-"))
        self.running = start_role(role, settings)
        self.started_at = time.time()
        log.info("%s: %s %s on node %s", name, role, self.running.instance_id, self.node_ip)

    def info(self) -> dict[str, Any]:
        return asdict(
            HostInfo(
                name=self.name,
                role=self.role,
                instance_id=self.running.instance_id,
                node_id=self.node_id,
                node_ip=self.node_ip,
                hostname=socket.gethostname(),
                pid=os.getpid(),
                restarts=self.restarts,
                started_at=self.started_at,
                alive=self.running.alive,
            )
        )

    def stop(self) -> bool:
        """End the service cleanly (an actor leaves its job and drops its tokens)."""
        self.running.stop()
        if self.files is not None:
            shutil.rmtree(self.files, ignore_errors=True)
        return True


class Registry:
    """The cluster's plan: the settings hosts start from, each host's role and starts."""

    def __init__(self, environments: dict[str, dict[str, str]], plan: dict[str, Any]) -> None:
        self.environments = {role: dict(env) for role, env in environments.items()}
        self.plan = dict(plan)
        self.hosts: dict[str, str] = {}  # name -> role
        self.starts: dict[str, int] = {}

    def host_started(self, name: str) -> int:
        """Count a start of ``name``; the restarts before this one."""
        self.starts[name] = self.starts.get(name, 0) + 1
        return self.starts[name] - 1

    def add(self, name: str, role: str) -> None:
        self.hosts[name] = role

    def remove(self, name: str) -> None:
        self.hosts.pop(name, None)

    def snapshot(self) -> dict[str, Any]:
        return {"hosts": dict(self.hosts), "starts": dict(self.starts), "plan": dict(self.plan)}

    def environment(self, role: str) -> dict[str, str]:
        """The ``ZENRL_*`` variables a new host of ``role`` starts with (``zenrl scale``)."""
        return dict(self.environments[role])
