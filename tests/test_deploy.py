"""The container deployment: Dockerfile, deploy/docker-compose.yml and deploy/zenoh/*.json5.

There is no container engine here, so compose is checked through ``docker-compose config`` (its own
validation and the effective, interpolated file) and the zenoh configs by opening real sessions from
them on loopback. Each service must run exactly ``SERVICE_COMMANDS``: what the end-to-end tests
launch is what compose starts.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.cli import build_parser
from services.launcher_commands import SERVICE_COMMANDS

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "deploy" / "docker-compose.yml"
ACTORS_COMPOSE_FILE = ROOT / "deploy" / "docker-compose.actors.yml"  # for actor machines
ZENOH_DIR = ROOT / "deploy" / "zenoh"
DOCKERFILE = ROOT / "Dockerfile"
API_TOKEN = "test-deploy-token"
CLIENTS = sorted(set(SERVICE_COMMANDS) - {"router"})
ROUTER_PORT = 7447


# --- compose -----------------------------------------------------------------------------------


def _compose(
    *args: str,
    token: str | None = API_TOKEN,
    file: Path = COMPOSE_FILE,
    head: str | None = None,
    **zenrl: str,
) -> subprocess.CompletedProcess[str]:
    """``docker-compose`` with none of the caller's ``ZENRL_*`` variables, only ``zenrl``'s
    (``host_label="a1"`` sets ``ZENRL_HOST_LABEL=a1``)."""
    if shutil.which("docker-compose") is None:
        pytest.skip("docker-compose is not installed (Debian package docker-compose)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENRL_") and k != "HEAD"}
    if token is not None:
        env["ZENRL_API_TOKEN"] = token
    if head is not None:
        env["HEAD"] = head
    env.update({f"ZENRL_{name.upper()}": value for name, value in zenrl.items()})
    return subprocess.run(
        ["docker-compose", "-f", str(file), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture(scope="module")
def services() -> dict[str, dict[str, Any]]:
    """The effective compose services, as ``docker-compose config`` resolves them."""
    result = _compose("config")
    assert result.returncode == 0, result.stderr
    yaml = pytest.importorskip("yaml", reason="PyYAML reads `docker-compose config` output")
    return yaml.safe_load(result.stdout)["services"]


def test_compose_config_is_valid() -> None:
    result = _compose("config", "--quiet")
    assert result.returncode == 0, result.stderr


def test_compose_refuses_to_start_without_an_api_token() -> None:
    result = _compose("config", "--quiet", token=None)
    assert result.returncode != 0
    assert "ZENRL_API_TOKEN" in result.stderr


def test_services_are_the_launcher_services(services: dict[str, dict[str, Any]]) -> None:
    assert set(services) == set(SERVICE_COMMANDS)


@pytest.mark.parametrize("name", sorted(SERVICE_COMMANDS))
def test_each_service_runs_its_launcher_command(
    services: dict[str, dict[str, Any]], name: str
) -> None:
    service = services[name]
    entrypoint = _as_argv(service["entrypoint"]) if "entrypoint" in service else _entrypoint()
    assert entrypoint + _as_argv(service.get("command", [])) == SERVICE_COMMANDS[name]


def test_actor_machine_compose_runs_only_actors_that_dial_the_head() -> None:
    result = _compose("config", "--quiet", file=ACTORS_COMPOSE_FILE, token=None)
    assert result.returncode != 0
    assert "HEAD" in result.stderr  # refuses to start without the head's address
    result = _compose("config", file=ACTORS_COMPOSE_FILE, token=None, head="10.0.0.2")
    assert result.returncode == 0, result.stderr
    yaml = pytest.importorskip("yaml", reason="PyYAML reads `docker-compose config` output")
    [(name, actor)] = yaml.safe_load(result.stdout)["services"].items()
    assert name == "sim_actor"
    assert _entrypoint() + _as_argv(actor["command"]) == SERVICE_COMMANDS["sim_actor"]
    env = actor["environment"]
    assert env["ZENRL_MODE"] == "client"
    assert _endpoints(env["ZENRL_CONNECT"]) == [f"tcp/10.0.0.2:{ROUTER_PORT}"]
    assert env["ZENRL_SHM"] == "false"
    assert _mounted(actor, env["ZENRL_ZENOH_CONFIG"]) == ZENOH_DIR / "client.json5"
    assert "container_name" not in actor and not actor.get("ports")  # `--scale sim_actor=N`
    labelled = _compose("config", file=ACTORS_COMPOSE_FILE, token=None, head="h", host_label="a1")
    [actor] = yaml.safe_load(labelled.stdout)["services"].values()
    assert actor["environment"]["ZENRL_HOST_LABEL"] == "a1"  # the machine's name in actor ids


def test_router_listens_for_the_clients(services: dict[str, dict[str, Any]]) -> None:
    router = services["router"]
    env = router["environment"]
    assert env["ZENRL_MODE"] == "router"
    assert f"tcp/0.0.0.0:{ROUTER_PORT}" in _endpoints(env["ZENRL_LISTEN"])
    assert env["ZENRL_SHM"] == "false"
    assert _mounted(router, env["ZENRL_ZENOH_CONFIG"]) == ZENOH_DIR / "router.json5"


@pytest.mark.parametrize("name", CLIENTS)
def test_clients_connect_to_the_router(services: dict[str, dict[str, Any]], name: str) -> None:
    service = services[name]
    env = service["environment"]
    assert env["ZENRL_MODE"] == "client"
    assert f"tcp/router:{ROUTER_PORT}" in _endpoints(env["ZENRL_CONNECT"])
    # Containers do not share /dev/shm (ZENOH-NOTES pitfall 5).
    assert env["ZENRL_SHM"] == "false"
    assert _mounted(service, env["ZENRL_ZENOH_CONFIG"]) == ZENOH_DIR / "client.json5"
    assert service["depends_on"]["router"]["condition"] == "service_healthy"


def test_sim_actor_scales(services: dict[str, dict[str, Any]]) -> None:
    # `--scale sim_actor=N` fails on a fixed container name or host port.
    actor = services["sim_actor"]
    assert "container_name" not in actor
    assert not actor.get("ports")


def test_api_serves_on_all_interfaces_with_the_token(services: dict[str, dict[str, Any]]) -> None:
    api = services["api"]
    env = api["environment"]
    assert env["ZENRL_API_HOST"] == "0.0.0.0"
    assert env["ZENRL_API_TOKEN"] == API_TOKEN
    assert any(_container_port(port) == 8642 for port in api["ports"])


def test_api_and_learner_share_the_state_volume(services: dict[str, dict[str, Any]]) -> None:
    sources = {name: _volume_source(services[name], "/app/var") for name in ("api", "learner")}
    assert sources["api"] == sources["learner"]
    assert sources["api"] is not None and not sources["api"].startswith(("/", "."))  # named


@pytest.mark.parametrize("name", sorted(SERVICE_COMMANDS))
def test_every_service_restarts_and_has_a_real_healthcheck(
    services: dict[str, dict[str, Any]], name: str
) -> None:
    service = services[name]
    assert service["restart"] == "unless-stopped"
    role = {"router": "router", "api": "api"}.get(name, "client")
    # One command, no spaces in an argument: podman's Docker API splits them (services/healthcheck).
    assert service["healthcheck"]["test"] == ["CMD", "zenrl", "healthcheck", role]
    assert build_parser().parse_args(service["healthcheck"]["test"][2:]).role == role


def test_healthchecks_tell_a_connected_client_from_an_unconnected_one(
    services: dict[str, dict[str, Any]],
) -> None:
    # The compose healthchecks, run here against a router on a free port.
    port = _free_port()
    router_check = (services["router"]["healthcheck"]["test"][1:], f"tcp/0.0.0.0:{port}")
    client_check = (services["sim_actor"]["healthcheck"]["test"][1:], f"tcp/127.0.0.1:{port}")
    assert _passes(*router_check, variable="ZENRL_LISTEN") is False
    with _session(_router_config(port)) as router:
        assert router is not None
        assert _passes(*router_check, variable="ZENRL_LISTEN") is True
        assert _passes(*client_check, variable="ZENRL_CONNECT") is False
        with _session(_client_config(port)):
            assert _passes(*client_check, variable="ZENRL_CONNECT") is True


def test_the_api_healthcheck_wants_a_200_from_healthz(tmp_path: Path) -> None:
    import http.server
    import threading

    codes = [503]

    class Health(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (the stdlib's name)
            self.send_response(codes[0] if self.path == "/healthz" else 404)
            self.end_headers()

        def log_message(self, *_: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Health)
    port = server.server_address[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        check = ["zenrl", "healthcheck", "api"]
        assert _passes(check, str(port), variable="ZENRL_API_PORT") is False  # 503: no bridge
        codes[0] = 200
        assert _passes(check, str(port), variable="ZENRL_API_PORT") is True
    finally:
        server.shutdown()
    assert _passes(check, str(port), variable="ZENRL_API_PORT") is False  # nothing listens


# --- zenoh configs -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "mode", "endpoints_key", "endpoints"),
    [
        ("router.json5", "router", "listen/endpoints", [f"tcp/0.0.0.0:{ROUTER_PORT}"]),
        ("client.json5", "client", "connect/endpoints", [f"tcp/router:{ROUTER_PORT}"]),
    ],
)
def test_zenoh_config_loads(name: str, mode: str, endpoints_key: str, endpoints: list[str]) -> None:
    config = zenoh.Config.from_file(str(ZENOH_DIR / name))
    assert json.loads(config.get_json("mode")) == mode
    assert json.loads(config.get_json(endpoints_key)) == endpoints
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(config.get_json("transport/shared_memory/enabled")) is False


def test_a_client_reaches_the_router_through_the_configs() -> None:
    port = _free_port()
    assert _delivers(_router_config(port), _client_config(port))


def test_commented_usrpwd_blocks_admit_only_the_right_password(tmp_path: Path) -> None:
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("actor:change-me\n")
    router_text = _uncomment(ZENOH_DIR / "router.json5", "auth")
    client_text = _uncomment(ZENOH_DIR / "client.json5", "auth")
    for password, admitted in (("change-me", True), ("wrong", False)):
        port = _free_port()
        router = _router_config(port, router_text, tmp_path)
        router.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))
        client = _client_config(port, client_text, tmp_path)
        client.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        assert _delivers(router, client) is admitted, password


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificates")
def test_commented_mtls_blocks_admit_only_certificates_from_the_ca(tmp_path: Path) -> None:
    _make_certificates(tmp_path)
    router_text = _uncomment(ZENOH_DIR / "router.json5", "tls")
    client_text = _uncomment(ZENOH_DIR / "client.json5", "tls")
    for client_name, admitted in (("client", True), ("rogue", False)):
        port = _free_port()
        router = _router_config(port, router_text, tmp_path, scheme="tls")
        _set_tls(router, tmp_path, listen="router")
        client = _client_config(port, client_text, tmp_path, scheme="tls")
        _set_tls(client, tmp_path, connect=client_name)
        assert _delivers(router, client) is admitted, client_name


# --- Dockerfile --------------------------------------------------------------------------------


def test_dockerfile_installs_the_cpu_torch_pin_before_the_package() -> None:
    runs = [args for instruction, args in _dockerfile() if instruction == "RUN"]
    torch_run = next(i for i, args in enumerate(runs) if "torch==" in args)
    package_run = next(i for i, args in enumerate(runs) if re.search(r"pip install \"?\.", args))
    assert torch_run < package_run
    words = runs[torch_run].replace(";", " ").split()
    assert "torch==2.13.0" in words  # from the index: the plain pin, CPU by the index
    assert "torch==2.13.0+cpu" in words  # from a local wheel: the CPU build by name
    assert "--index-url ${TORCH_INDEX_URL}" in runs[torch_run]
    args = [args for instruction, args in _dockerfile() if instruction == "ARG"]
    assert "TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu" in args  # users' default
    assert "BASE_IMAGE=python:3.11-slim" in args and "NODE_IMAGE=node:22-slim" in args
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert '"torch==2.13.0"' in pyproject  # the same pin as the package's


def test_dockerfile_runs_zenrl_as_a_non_root_user() -> None:
    instructions = _dockerfile()
    assert _entrypoint() == ["zenrl"]
    users = [args for instruction, args in instructions if instruction == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert ("WORKDIR", "/app") in instructions
    assert ("VOLUME", "/app/var") in instructions
    assert any(i == "ENV" and "ZENRL_VAR_DIR=/app/var" in args for i, args in instructions)


def test_dockerfile_vendors_the_makefiles_uplot() -> None:
    version = re.search(r"^UPLOT_VERSION := (\S+)$", (ROOT / "Makefile").read_text(), re.M)
    assert version is not None
    runs = " ".join(args for instruction, args in _dockerfile() if instruction == "RUN")
    assert f"uplot@{version.group(1)}" in runs


# --- helpers -----------------------------------------------------------------------------------


def _dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined and comments dropped."""
    lines = [
        line for line in DOCKERFILE.read_text().splitlines() if not line.lstrip().startswith("#")
    ]
    joined = re.sub(r"\\\n", " ", "\n".join(lines))
    instructions = []
    for line in joined.splitlines():
        if line.strip():
            instruction, _, args = line.strip().partition(" ")
            instructions.append((instruction.upper(), args.strip()))
    return instructions


def _entrypoint() -> list[str]:
    entrypoints = [args for instruction, args in _dockerfile() if instruction == "ENTRYPOINT"]
    assert entrypoints, "the Dockerfile has no ENTRYPOINT"
    return json.loads(entrypoints[-1])  # exec form: a shell-form entrypoint ignores `command`


def _as_argv(value: str | list[str] | None) -> list[str]:
    if value is None:
        return []
    return shlex.split(value) if isinstance(value, str) else list(value)


def _endpoints(value: str) -> list[str]:
    return [part.strip() for part in value.split(",") if part.strip()]


def _volumes(service: dict[str, Any]) -> Iterator[tuple[str, str]]:
    """(source, target) of each mount, from compose v1's short or v2's long syntax."""
    for volume in service.get("volumes", []):
        if isinstance(volume, str):
            source, target = volume.split(":")[:2]
            yield source, target
        else:
            yield volume.get("source", ""), volume["target"]


def _volume_source(service: dict[str, Any], target: str) -> str | None:
    return next((source for source, mount in _volumes(service) if mount == target), None)


def _mounted(service: dict[str, Any], target: str) -> Path | None:
    source = _volume_source(service, target)
    return Path(source).resolve() if source else None


def _container_port(port: str | dict[str, Any]) -> int:
    if isinstance(port, dict):
        return int(port["target"])
    return int(str(port).split("/")[0].rsplit(":", 1)[-1])


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _passes(argv: list[str], value: str, variable: str) -> bool:
    """Run ``zenrl healthcheck ...`` as the container would, with ``variable`` set to ``value``.
    A child process shares this process's network namespace, so it sees these sockets."""
    assert argv[0] == "zenrl", argv
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENRL_")}
    env[variable] = value
    command = [sys.executable, "-m", "services.cli", *argv[1:]]
    return subprocess.run(command, capture_output=True, timeout=30, env=env).returncode == 0


def _config(text: str | None, name: str, directory: Path | None) -> zenoh.Config:
    if text is None:
        return zenoh.Config.from_file(str(ZENOH_DIR / name))
    assert directory is not None
    path = directory / name
    path.write_text(text)
    return zenoh.Config.from_file(str(path))


def _router_config(
    port: int, text: str | None = None, directory: Path | None = None, scheme: str = "tcp"
) -> zenoh.Config:
    config = _config(text, "router.json5", directory)
    host = "localhost" if scheme == "tls" else "127.0.0.1"  # a certificate names a host
    config.insert_json5("listen/endpoints", json.dumps([f"{scheme}/{host}:{port}"]))
    return config


def _client_config(
    port: int, text: str | None = None, directory: Path | None = None, scheme: str = "tcp"
) -> zenoh.Config:
    config = _config(text, "client.json5", directory)
    host = "localhost" if scheme == "tls" else "127.0.0.1"
    config.insert_json5("connect/endpoints", json.dumps([f"{scheme}/{host}:{port}"]))
    return config


@contextmanager
def _session(config: zenoh.Config, may_fail: bool = False) -> Iterator[zenoh.Session | None]:
    """A zenoh session, closed on exit; None if it may fail to open and did (rejected at login)."""
    try:
        session = zenoh.open(config)
    except zenoh.ZError:
        if not may_fail:
            raise
        yield None
        return
    try:
        yield session
    finally:
        session.close()


def _delivers(router_config: zenoh.Config, client_config: zenoh.Config) -> bool:
    """Whether a put from a client session reaches a subscriber on the router session."""
    received: list[bytes] = []
    with _session(router_config) as router:
        assert router is not None
        subscriber = router.declare_subscriber(
            "zenrl/deploy-check", lambda sample: received.append(sample.payload.to_bytes())
        )
        with _session(client_config, may_fail=True) as client:
            if client is None:
                return False
            publisher = client.declare_publisher("zenrl/deploy-check")
            # Puts before the subscriber's declaration arrives are dropped (ZENOH-NOTES pitfall 1).
            deadline = time.monotonic() + 5
            while not publisher.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            publisher.put(b"ping")
            while not received and time.monotonic() < deadline:
                time.sleep(0.01)
        subscriber.undeclare()
    return received == [b"ping"]


def _uncomment(path: Path, block: str) -> str:
    """The file with its commented-out ``block: { ... }`` made live, as a reader would do it."""
    lines, depth = [], 0
    for line in path.read_text().splitlines():
        commented = re.match(r"^(\s*)// (.*)$", line)
        if commented and (depth or commented.group(2).startswith(f"{block}: {{")):
            body = commented.group(2)
            depth += body.count("{") - body.count("}")
            line = commented.group(1) + body
        lines.append(line)
    text = "\n".join(lines)
    assert text != path.read_text().rstrip("\n"), f"no commented {block} block in {path}"
    return text


def _make_certificates(directory: Path) -> None:
    """A CA, a router and a client certificate it signed, and a self-signed "rogue" one."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True)

    new_key = ["-newkey", "rsa:2048", "-nodes"]
    openssl(
        "req",
        "-x509",
        *new_key,
        "-days",
        "1",
        "-subj",
        "/CN=zenrl-ca",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
    )
    (directory / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("router", "client", "rogue"):
        openssl(
            "req",
            *new_key,
            "-subj",
            f"/CN={name}",
            "-keyout",
            f"{name}-key.pem",
            "-out",
            f"{name}.csr",
        )
        signer = (
            ["-signkey", f"{name}-key.pem"]
            if name == "rogue"
            else ["-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial"]
        )
        openssl(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            *signer,
            "-days",
            "1",
            "-extfile",
            "san.ext",
            "-out",
            f"{name}.pem",
        )


def _set_tls(
    config: zenoh.Config, directory: Path, listen: str | None = None, connect: str | None = None
) -> None:
    """Point the uncommented tls block's paths at the test certificates."""
    paths = {"root_ca_certificate": "ca.pem"}
    for side, name in (("listen", listen), ("connect", connect)):
        if name:
            paths[f"{side}_certificate"] = f"{name}.pem"
            paths[f"{side}_private_key"] = f"{name}-key.pem"
    for key, file_name in paths.items():
        config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(directory / file_name)))
