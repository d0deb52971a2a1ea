"""``zenrl healthcheck ROLE``: is this container's service working? For compose's healthchecks.

One command in the image rather than a ``python -c`` one-liner in the compose file: podman's
Docker API splits a healthcheck's ``CMD`` arguments at spaces (podman 4.3, measured), which
broke every one-liner, and a command here is tested like the rest of the code.

- ``router``: its zenoh port accepts a TCP connection.
- ``api``: ``GET /healthz`` answers 200 (the bus bridge runs).
- ``client`` (learner, evaluator, actor): the process holds an established TCP link to the
  router's port, read from this network namespace's ``/proc/net/tcp`` and ``tcp6``: its zenoh
  session is connected.

Each check is bounded by ``timeout_s`` and reads only the service's own ``ZENRL_*`` settings.
"""

from __future__ import annotations

import socket
import ssl
import urllib.request
from pathlib import Path

from services.common.settings import Settings

ROLES = ("router", "api", "client")
DEFAULT_ZENOH_PORT = 7447
TCP_ESTABLISHED = "01"


def _port(endpoint: str) -> int:
    """``tcp/0.0.0.0:7447`` -> 7447 (zenoh endpoints may carry ``#`` or ``?`` metadata)."""
    return int(endpoint.split("#", 1)[0].split("?", 1)[0].rsplit(":", 1)[1])


def router_healthy(settings: Settings, timeout_s: float = 3.0) -> bool:
    port = _port(settings.listen[0]) if settings.listen else DEFAULT_ZENOH_PORT
    try:
        socket.create_connection(("127.0.0.1", port), timeout=timeout_s).close()
    except OSError:
        return False
    return True


def api_healthy(settings: Settings, timeout_s: float = 3.0) -> bool:
    scheme = "https" if settings.api_tls else "http"
    # Liveness only: the certificate names the service's public name, not 127.0.0.1.
    context = ssl._create_unverified_context() if settings.api_tls else None  # noqa: S323
    url = f"{scheme}://127.0.0.1:{settings.api_port}/healthz"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s, context=context) as reply:  # noqa: S310
            return bool(reply.status == 200)
    except OSError:  # refused, timed out, or an HTTP error status (503: no bridge)
        return False


def client_healthy(settings: Settings, proc_net: Path = Path("/proc/net")) -> bool:
    ports = {_port(e) for e in settings.connect} or {DEFAULT_ZENOH_PORT}
    wanted = {f"{port:04X}" for port in ports}
    for name in ("tcp", "tcp6"):
        try:
            lines = (proc_net / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            # fields[2] is the remote address:port in hex, fields[3] the state.
            if len(fields) > 3 and fields[2].rsplit(":", 1)[-1] in wanted:
                if fields[3] == TCP_ESTABLISHED:
                    return True
    return False


def healthy(role: str, settings: Settings) -> bool:
    if role == "router":
        return router_healthy(settings)
    if role == "api":
        return api_healthy(settings)
    if role == "client":
        return client_healthy(settings)
    raise ValueError(f"unknown role {role!r}: one of {', '.join(ROLES)}")
