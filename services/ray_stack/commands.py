"""The ``zenrl`` commands of the Ray backend: ``up --ray``, ``scale`` and ``cluster``."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from services.common.settings import Settings

LOCAL = "local"  # `zenrl up --ray` with no address: start a Ray head on this machine
# The caller's settings travel to every process, except where each must differ: the bus mode
# and endpoints, and the API's address, which the cluster sets itself.
NOT_FORWARDED = {"ZENRL_MODE", "ZENRL_CONNECT", "ZENRL_LISTEN", "ZENRL_API_HOST", "ZENRL_API_URL"}


def forwarded_environment(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The caller's ``ZENRL_*`` settings (credentials and TLS files included) for the cluster's
    processes; they reach them through Ray's runtime environment only."""
    env = os.environ if environ is None else environ
    return {k: v for k, v in env.items() if k.startswith("ZENRL_") and k not in NOT_FORWARDED}


def start_local_head(cpus: int | None = None) -> str:
    """``ray start --head`` on this machine, with the resource that pins the router and the
    API to it; the address to attach to."""
    from services.ray_stack.cluster import HEAD_RESOURCE

    ray = shutil.which("ray") or os.path.join(os.path.dirname(sys.executable), "ray")
    command = [
        ray,
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        f"--num-cpus={cpus or os.cpu_count() or 2}",
        f"--resources={json.dumps({HEAD_RESOURCE: 1})}",
        "--include-dashboard=false",
        "--disable-usage-stats",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    if done.returncode != 0:
        raise SystemExit(f"zenrl: ray start failed: {done.stderr[-2000:]}")
    return "127.0.0.1:6379"


def cmd_up_ray(args: argparse.Namespace, settings: Settings) -> int:
    from services.launcher_security import BusSecurity
    from services.ray_stack import cluster

    address = start_local_head() if args.ray == LOCAL else args.ray
    security = None
    if args.no_tls and not args.secure:
        raise SystemExit("zenrl: --no-tls goes with --secure")
    if args.secure:
        # Fresh passwords and certificates per start, the router's naming the head's address.
        # They travel to every node in the runtime env (bus_files): no shared disk needed.
        ip = cluster.head_ip(address)
        directory = Path(settings.var_dir).resolve() / "bus-secrets"
        security = BusSecurity.generate(directory, tls=not args.no_tls, router_names=[f"IP:{ip}"])
    plan = cluster.ClusterPlan(
        actors=args.actors,
        zenoh_port=args.zenoh_port or 7447,
        api_port=args.port or 8642,
    )
    try:
        infos = cluster.up(address, plan, forwarded_environment(), security)
    except RuntimeError as exc:
        raise SystemExit(f"zenrl: {exc}") from None
    url, _ = cluster.api_access(address)
    print(f"zenrl on Ray at {address}: {len(infos)} processes; API {url}", file=sys.stderr)
    print("`zenrl cluster status` lists them, `zenrl cluster down` stops them.", file=sys.stderr)
    return 0


def cmd_scale(args: argparse.Namespace, settings: Settings) -> int:
    from services.ray_stack import cluster

    names = cluster.scale(args.address, args.actors)
    print(f"{len(names)} actors: {', '.join(names)}", file=sys.stderr)
    return 0


def _jobs_by_actor(address: str | None) -> dict[str, str]:
    """instance id -> job id, from the API's ``actors_alive`` of each running job."""
    from services.common.api_client import ApiClient, ApiError
    from services.ray_stack import cluster

    url, token = cluster.api_access(address)
    client = ApiClient(url, token, timeout=5.0)
    serving: dict[str, str] = {}
    try:
        for job in client.jobs():
            if job.get("state") == "running":
                for actor in job.get("actors_alive", []):
                    serving[actor] = str(job["id"])
    except (ApiError, OSError):
        pass  # the API is down: status still lists the processes
    finally:
        client.close()
    return serving


def status_rows(address: str | None) -> list[dict[str, Any]]:
    from services.ray_stack import cluster

    hosts = cluster.status(address)["hosts"]
    serving = _jobs_by_actor(address)
    rows = []
    for info in hosts.values():
        row = dict(info)
        row["job"] = serving.get(str(info.get("instance_id", "")), "")
        rows.append(row)
    return rows


def cmd_cluster(args: argparse.Namespace, settings: Settings) -> int:
    from services.ray_stack import cluster

    if args.action == "down":
        stopped = cluster.down(args.address)
        print(f"stopped {len(stopped)} processes", file=sys.stderr)
        return 0
    rows = status_rows(args.address)
    if args.json:
        print(json.dumps(rows))
        return 0
    columns = ("name", "role", "node_ip", "pid", "restarts", "alive", "job")
    print("  ".join(f"{c:<22}" for c in columns))
    for row in rows:
        print("  ".join(f"{str(row.get(c, '')):<22}" for c in columns))
    return 0


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("scale", help="grow or shrink the actor pool of a zenrl Ray cluster")
    p.add_argument("--actors", type=int, required=True)
    p.add_argument("--address", default=None, help="Ray address (default: this machine's)")
    p.set_defaults(func=cmd_scale)
    p = sub.add_parser("cluster", help="a zenrl Ray cluster: status (every process) or down")
    p.add_argument("action", choices=("status", "down"))
    p.add_argument("--address", default=None, help="Ray address (default: this machine's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_cluster)
