"""``zenrl up --ray``, ``zenrl scale`` and ``zenrl cluster``: zenrl's processes on a Ray cluster.

Every service is a named, detached Ray actor (:class:`~services.ray_stack.hosts.ServiceHost`)
in the ``zenrl`` namespace, so a later command finds it by name. The router, the API, the
learner and the evaluator are pinned to the head node (the router is the address everyone
dials; the learner's checkpoints and the API's store stay on one disk); the actors are spread
over the nodes. Bus settings - the router's endpoint, credentials, the TLS files' contents -
reach each process through Ray's runtime environment (``env_vars``), never through a command
line or a log line.
"""

from __future__ import annotations

import logging
import secrets
import time
from dataclasses import dataclass, field
from typing import Any

from services.launcher_security import BusSecurity
from services.ray_stack import bus_files
from services.ray_stack.hosts import NAMESPACE, REGISTRY_NAME, Backoff, Registry, ServiceHost

HEAD_RESOURCE = "zenrl_head"  # a custom resource `zenrl up --ray` gives a head it starts
RAY_HEAD_RESOURCE = "node:__internal_head__"  # what Ray gives any head node
PINNED = ("router", "api", "learner", "evaluator")
SECURITY_SERVICE = {"actor": "sim_actor"}
STOP_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class ClusterPlan:
    """How many of each, what each declares, how they restart, where the router listens."""

    actors: int = 2
    zenoh_port: int = 7447
    api_port: int = 8642
    cpus: dict[str, float] = field(
        default_factory=lambda: {
            "router": 0.25,
            "api": 0.25,
            "learner": 1.0,
            "evaluator": 0.5,
            "actor": 0.5,
        }
    )
    max_restarts: int = 10
    backoff: Backoff = field(default_factory=Backoff)


def connect(address: str | None) -> Any:
    """Attach to the Ray cluster at ``address`` ("auto": the one this machine belongs to)."""
    import ray

    if not ray.is_initialized():
        ray.init(
            address=address or "auto",
            namespace=NAMESPACE,
            log_to_driver=False,
            logging_level=logging.WARNING,
        )
    return ray


def _head_node() -> dict[str, Any]:
    import ray

    for node in ray.nodes():
        if node.get("Alive") and RAY_HEAD_RESOURCE in node.get("Resources", {}):
            return dict(node)
    raise RuntimeError("the Ray cluster has no live head node")


def _pin_resources() -> dict[str, float]:
    """What pins a process to the head: our own resource where the head has it, else Ray's."""
    head = _head_node()
    name = HEAD_RESOURCE if HEAD_RESOURCE in head["Resources"] else RAY_HEAD_RESOURCE
    return {name: 0.001}


def role_environment(base: dict[str, str], role: str, router_endpoint: str) -> dict[str, str]:
    env = dict(base)
    if role == "router":
        port = router_endpoint.rsplit(":", 1)[1]
        scheme = router_endpoint.split("/", 1)[0]
        env.update(ZENRL_MODE="router", ZENRL_LISTEN=f"{scheme}/0.0.0.0:{port}")
        env.pop("ZENRL_CONNECT", None)
    else:
        env.update(ZENRL_MODE="client", ZENRL_CONNECT=router_endpoint)
        env.pop("ZENRL_LISTEN", None)
    return env


def _registry() -> Any:
    import ray

    return ray.get_actor(REGISTRY_NAME, namespace=NAMESPACE)


def _start_host(registry: Any, name: str, role: str, environment: dict[str, str]) -> Any:
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    plan: dict[str, Any] = ray.get(registry.snapshot.remote(), timeout=30)["plan"]
    options: dict[str, Any] = {
        "name": name,
        "namespace": NAMESPACE,
        "lifetime": "detached",
        "num_cpus": plan["cpus"][role],
        "max_restarts": plan["max_restarts"],
        "max_task_retries": 0,
        "runtime_env": {"env_vars": environment},
    }
    if role in PINNED:
        options["resources"] = plan["pin"]
        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(plan["head_id"], soft=True)
    else:
        options["scheduling_strategy"] = "SPREAD"
    host = ray.remote(ServiceHost).options(**options).remote(name, role, registry, plan["backoff"])
    ray.get(registry.add.remote(name, role), timeout=30)
    return host


def head_ip(address: str | None) -> str:
    """The address the Ray head joined with: the router's and the API's address."""
    connect(address)
    return str(_head_node()["NodeManagerAddress"])


def up(
    address: str | None,
    plan: ClusterPlan,
    environment: dict[str, str],
    security: BusSecurity | None = None,
    ready_timeout_s: float = 120.0,
) -> dict[str, Any]:
    """Start the router, API, learner, evaluator and ``plan.actors`` actors; their infos.

    With ``security`` (:class:`~services.launcher_security.BusSecurity`) every process signs in
    with its role's password, the router enforces the access-control config, and with its
    certificates every link is mutual TLS. Its passwords, and the files every ``ZENRL_*`` path
    variable names (:mod:`services.ray_stack.bus_files`), travel in the runtime env."""
    import ray

    connect(address)
    try:
        _registry()
    except ValueError:
        pass  # no zenrl on this Ray cluster yet
    else:
        raise RuntimeError("zenrl already runs on this Ray cluster: `zenrl cluster down` first")
    head = _head_node()
    ip = str(head["NodeManagerAddress"])
    scheme = security.scheme if security is not None else "tcp"
    router_endpoint = f"{scheme}/{ip}:{plan.zenoh_port}"
    base = dict(environment)
    base.update(
        ZENRL_API_TOKEN=environment.get("ZENRL_API_TOKEN") or secrets.token_urlsafe(24),
        ZENRL_API_HOST="0.0.0.0",
        ZENRL_API_PORT=str(plan.api_port),
        ZENRL_API_URL=f"http://{ip}:{plan.api_port}",
        ZENRL_SHM="false",  # Ray's workers share no zenoh shared-memory setup across nodes
        PYTHONUNBUFFERED="1",
    )
    environments = {}
    for role in ("router", "api", "learner", "evaluator", "actor"):
        environments[role] = role_environment(base, role, router_endpoint)
        if security is not None:
            # The embedded stack's service names: the actor's is its package, sim_actor.
            environments[role].update(security.environment(SECURITY_SERVICE.get(role, role)))
        environments[role] = bus_files.pack(environments[role])  # no node needs our disk
    registry_plan = {
        "actors": plan.actors,
        "cpus": dict(plan.cpus),
        "max_restarts": plan.max_restarts,
        "backoff": plan.backoff,
        "pin": _pin_resources(),
        "head_id": head["NodeID"],
        "router_endpoint": router_endpoint,
        "api_url": f"http://{ip}:{plan.api_port}",
    }
    registry = (
        ray.remote(Registry)
        .options(name=REGISTRY_NAME, namespace=NAMESPACE, lifetime="detached", num_cpus=0)
        .remote(environments, registry_plan)
    )
    hosts = {"router": _start_host(registry, "zenrl-router", "router", environments["router"])}
    ray.get(hosts["router"].info.remote(), timeout=ready_timeout_s)  # listening before clients
    for role in ("api", "learner", "evaluator"):
        hosts[role] = _start_host(registry, f"zenrl-{role}", role, environments[role])
    for i in range(plan.actors):
        hosts[f"actor-{i}"] = _start_host(
            registry, f"zenrl-actor-{i}", "actor", environments["actor"]
        )
    return {name: ray.get(h.info.remote(), timeout=ready_timeout_s) for name, h in hosts.items()}


def _actor_names(snapshot: dict[str, Any]) -> list[str]:
    names = [n for n, role in snapshot["hosts"].items() if role == "actor"]
    return sorted(names, key=lambda n: int(n.rsplit("-", 1)[1]))


def scale(address: str | None, actors: int, timeout_s: float = 120.0) -> list[str]:
    """Grow or shrink the actor pool to ``actors``; the actor hosts' names afterwards. An actor
    that goes is stopped first, so it leaves its job and drops its tokens before Ray kills it."""
    import ray

    if actors < 0:
        raise ValueError(f"actors must be >= 0, got {actors}")
    connect(address)
    registry = _registry()
    snapshot = ray.get(registry.snapshot.remote(), timeout=30)
    names = _actor_names(snapshot)
    environment = ray.get(registry.environment.remote("actor"), timeout=30)
    started = []
    next_index = max((int(n.rsplit("-", 1)[1]) for n in names), default=-1) + 1
    while len(names) < actors:
        name = f"zenrl-actor-{next_index}"
        started.append(_start_host(registry, name, "actor", environment))
        names.append(name)
        next_index += 1
    ray.get([h.info.remote() for h in started], timeout=timeout_s)
    _stop_hosts(registry, names[actors:])
    return names[:actors]


def _stop_hosts(registry: Any, names: list[str]) -> None:
    """Stop the hosts together (each leaves its job and drops its tokens), then kill them."""
    import ray

    hosts = {}
    for name in names:
        try:
            hosts[name] = ray.get_actor(name, namespace=NAMESPACE)
        except ValueError:  # already gone
            pass
    stopping: dict[str, Any] = {name: host.stop.remote() for name, host in hosts.items()}
    for name, ref in stopping.items():
        try:
            ray.get(ref, timeout=STOP_TIMEOUT_S)
        except Exception:  # a host that cannot stop cleanly is killed all the same
            pass
        ray.kill(hosts[name], no_restart=True)
    for name in names:
        ray.get(registry.remove.remote(name), timeout=30)


def status(address: str | None, timeout_s: float = 10.0) -> dict[str, Any]:
    """Every host's info (role, node, pid, restarts), or why it gave none, and the plan."""
    import ray

    connect(address)
    registry = _registry()
    snapshot = ray.get(registry.snapshot.remote(), timeout=30)
    infos: dict[str, Any] = {}
    for name, role in sorted(snapshot["hosts"].items()):
        try:
            infos[name] = ray.get(
                ray.get_actor(name, namespace=NAMESPACE).info.remote(), timeout=timeout_s
            )
        except Exception as exc:  # dead for good, or restarting: say so, do not hang
            infos[name] = {"name": name, "role": role, "alive": False, "error": type(exc).__name__}
    plan = dict(snapshot["plan"])
    plan.pop("backoff", None)
    return {"hosts": infos, "plan": plan, "starts": snapshot["starts"]}


def api_access(address: str | None) -> tuple[str, str]:
    """The API's URL and token, for a client on a machine of the cluster."""
    import ray

    connect(address)
    registry = _registry()
    plan = ray.get(registry.snapshot.remote(), timeout=30)["plan"]
    token = ray.get(registry.environment.remote("api"), timeout=30)["ZENRL_API_TOKEN"]
    return str(plan["api_url"]), str(token)


def down(address: str | None) -> list[str]:
    """Stop every host (actors first, the router last) and the registry; the names stopped."""
    import ray

    connect(address)
    try:
        registry = _registry()
    except ValueError:
        return []
    snapshot = ray.get(registry.snapshot.remote(), timeout=30)
    order = _actor_names(snapshot) + [f"zenrl-{role}" for role in ("evaluator", "learner", "api")]
    order += [n for n in snapshot["hosts"] if n not in order and n != "zenrl-router"]
    order.append("zenrl-router")
    stopped = [name for name in order if name in snapshot["hosts"]]
    actors = [name for name in stopped if snapshot["hosts"][name] == "actor"]
    _stop_hosts(registry, actors)  # together, then the head's services one by one
    for name in stopped:
        if name not in actors:
            _stop_hosts(registry, [name])
    ray.kill(registry, no_restart=True)
    return stopped


def wait_until(predicate: Any, timeout_s: float, period_s: float = 0.25) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())
