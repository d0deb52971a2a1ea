"""deploy/docker-compose.yml built and run for real, in containers, under podman (issue 26).

What a user does with Docker, done with Debian's docker-compose against podman's Docker API
socket (``../shared/PODMAN-NOTES.md``): docker-compose is the tool the compose file is written
for, so it reads the file exactly as a Docker user's would, and podman-compose is not needed.

The image is built from the repo's own Dockerfile on a local Debian base
(``deploy/build-base-image.sh``), with torch from a local wheel, because no image registry is
reachable here; the official bases stay the Dockerfile's defaults. Then: every service up,
``--scale sim_actor=2``, every healthcheck healthy, a CartPole job through the API with the
token to ``done`` with a sane final match, 3 actors, one actor container killed (gone from the
API within 5 s, restarted by compose's policy, the job goes on), and ``down`` then ``up`` with
the job's history and curve still there (the volume keeps the store).

Everything the test makes has its own name: a containers.conf (``CONTAINERS_CONF``), the API
socket, the compose project (so its network and volume). It removes them all. Skips, with the
reason, only where podman cannot start a container. Timings are printed (``pytest -s``).
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from bench.netns_lab import ip, netns_refusal
from services.common.api_client import ApiClient
from services.launcher import free_port
from tests.fakes import tiny_cartpole_experiment

REPO = Path(__file__).resolve().parents[1]
BASE_IMAGE = "localhost/zenrl-base:bookworm"
TORCH_WHEEL_DIRS = (Path("/opt/wheels"),)  # where this machine keeps the torch CPU wheel
TOKEN = "test-compose-podman-token"
SERVICES = ("router", "api", "learner", "evaluator", "sim_actor")
ACTORS_FILE = "deploy/docker-compose.actors.yml"

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(1500)]


def _which(tool: str) -> str | None:
    return shutil.which(tool) or shutil.which(tool, path="/usr/sbin:/sbin")


def _refusal() -> str | None:
    """Why this machine cannot run the compose stack in containers, or None."""
    missing = [t for t in ("podman", "docker-compose", "debootstrap") if _which(t) is None]
    if missing:
        return f"not installed: {', '.join(missing)} (make tools installs them from Debian)"
    if not Path("/usr/libexec/podman/catatonit").exists():
        return "not installed: catatonit, podman's init for `init: true` (make tools has it)"
    if os.geteuid() != 0:
        return "needs root: rootful podman, and debootstrap for the local base image"
    return None


def _torch_wheel() -> Path | None:
    for directory in TORCH_WHEEL_DIRS:
        found = sorted(directory.glob("torch-2.13.0+cpu-cp311-*.whl"))
        if found:
            return found[0]
    return None


class Podman:
    """podman and docker-compose with this test's own containers.conf, socket and project."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        conf = workdir / "containers.conf"
        # Within the host's own limits, or runc cannot start a container (PODMAN-NOTES.md).
        nofile = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
        nproc = min(4096, max(256, resource.getrlimit(resource.RLIMIT_NPROC)[1] // 2))
        conf.write_text(
            "[containers]\n"
            f'default_ulimits = ["nofile={nofile}:{nofile}", "nproc={nproc}:{nproc}"]\n'
            '[engine]\nruntime = "runc"\n'
        )
        self.env = dict(os.environ, CONTAINERS_CONF=str(conf))
        self.socket = workdir / "podman.sock"
        self.project = f"zenrl-test-{os.getpid()}"
        self.services: list[subprocess.Popen[bytes]] = []
        self.image = ""  # the zenrl image this test builds

    def run(self, *args: str, timeout: float = 120, check: bool = True) -> str:
        done = subprocess.run(
            ["podman", *args],
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        if check and done.returncode != 0:
            raise AssertionError(f"podman {' '.join(args)}: {done.stderr[-3000:]}")
        return done.stdout

    def start_socket(self, socket: Path, netns: str = "") -> None:
        """podman's Docker API on ``socket``, for docker-compose; ended by :meth:`close`. With
        ``netns`` the service runs in that network namespace, so the containers it starts are
        that "machine's" (nsenter, not ``ip netns exec``: that remounts /sys, and runc then
        finds no cgroup mount)."""
        enter = ["nsenter", f"--net=/run/netns/{netns}"] if netns else []
        with open(socket.with_suffix(".log"), "wb") as log:  # the child keeps its own copy
            self.services.append(
                subprocess.Popen(
                    [*enter, "podman", "system", "service", "--time=0", f"unix://{socket}"],
                    env=self.env,
                    stdout=subprocess.DEVNULL,
                    stderr=log,
                    start_new_session=True,
                )
            )
        deadline = time.monotonic() + 30
        while not socket.exists():
            assert time.monotonic() < deadline, "podman's API socket did not appear in 30 s"
            time.sleep(0.2)

    def compose(
        self,
        *args: str,
        extra_env: dict[str, str],
        timeout: float = 300,
        file: str = "deploy/docker-compose.yml",
        socket: Path | None = None,
        project: str = "",
    ) -> subprocess.CompletedProcess[str]:
        env = dict(self.env, DOCKER_HOST=f"unix://{socket or self.socket}", **extra_env)
        command = ["docker-compose", "-p", project or self.project, "-f", file]
        return subprocess.run(
            [*command, *args],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )

    def containers(self, project: str = "") -> list[dict[str, Any]]:
        """A compose project's containers (default: the head's): name, service, state, health,
        pid."""
        out = self.run(
            "ps", "-a", "--filter", f"label=com.docker.compose.project={project or self.project}",
            "--format", "json",
        )  # fmt: skip
        rows = []
        for row in json.loads(out or "[]"):
            name = row["Names"][0]
            inspect = json.loads(self.run("inspect", name, check=False) or "[{}]")[0]
            state = inspect.get("State", {})
            rows.append(
                {
                    "name": name,
                    "service": row["Labels"].get("com.docker.compose.service", ""),
                    "running": bool(state.get("Running")),
                    "health": (state.get("Health") or state.get("Healthcheck") or {}).get(
                        "Status", ""
                    ),
                    "pid": int(state.get("Pid") or 0),
                    "restarts": int(inspect.get("RestartCount") or 0),
                }
            )
        return rows

    def close(self) -> None:
        """End the API services (SIGTERM, then SIGKILL past 10 s) and remove the test's image."""
        for service in self.services:
            _end_group(service, grace_s=10)
        if self.image:
            self.run("rmi", "-f", self.image, check=False, timeout=120)


class HealthcheckDriver:
    """Runs every container's healthcheck every ``period_s``. podman schedules healthchecks with
    systemd timers; a machine without systemd (this one, most CI runners) needs someone to run
    them, or every health stays ``starting`` and compose's ``service_healthy`` waits forever."""

    def __init__(self, podman: Podman, projects: list[str], period_s: float = 3.0) -> None:
        self.podman, self.projects, self.period_s = podman, projects, period_s
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="healthchecks", daemon=True)

    def _loop(self) -> None:
        while not self.stop.wait(self.period_s):
            with contextlib.suppress(Exception):
                for row in [r for p in self.projects for r in self.podman.containers(p)]:
                    if self.stop.is_set():
                        return
                    if row["running"]:
                        self.podman.run("healthcheck", "run", row["name"], check=False, timeout=10)

    def __enter__(self) -> HealthcheckDriver:
        self.thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop.set()
        self.thread.join(timeout=60)  # one healthcheck run at most (10 s) after the stop


class ActorHost:
    """A second machine: a network namespace joined to this one by a veth pair, this side
    ``{subnet}.1`` (where the head publishes its router), that side ``{subnet}.2``."""

    def __init__(self, subnet: str = "10.217.5") -> None:
        tag = f"{os.getpid() % 100000}"
        self.netns, self.link = f"zr-ah-{tag}", f"zrah{tag}"
        self.head_ip, self.ip = f"{subnet}.1", f"{subnet}.2"

    def __enter__(self) -> ActorHost:
        ip("netns", "add", self.netns)
        try:
            peer = ("peer", "name", "eth0", "netns", self.netns)
            ip("link", "add", self.link, "type", "veth", *peer)
            ip("addr", "add", f"{self.head_ip}/24", "dev", self.link)
            ip("link", "set", self.link, "up")
            for args in (("addr", "add", f"{self.ip}/24", "dev", "eth0"),
                         ("link", "set", "eth0", "up"), ("link", "set", "lo", "up")):  # fmt: skip
                ip("-n", self.netns, *args)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_: object) -> None:
        ip("netns", "del", self.netns, check=False)  # takes the veth pair with it
        ip("link", "del", self.link, check=False)


def _end_group(process: subprocess.Popen[Any], grace_s: float) -> None:
    """SIGTERM to the process's group, SIGKILL to it past ``grace_s``."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 10.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=wait_s)
            return


def _run_group(argv: list[str], env: dict[str, str], timeout_s: float) -> tuple[int, str]:
    """Run ``argv`` in its own process group; past ``timeout_s`` the whole group is ended
    (debootstrap's children too, not only the shell), and the script's trap cleans up."""
    with subprocess.Popen(
        argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    ) as process:  # fmt: skip
        try:
            _, errors = process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _end_group(process, grace_s=30)
            raise AssertionError(f"{' '.join(argv)}: not done within {timeout_s:.0f} s") from None
    return process.returncode, errors


def _build_context(workdir: Path, wheel: Path) -> Path:
    """The repo's files as git sees them (tracked and untracked, not ignored), plus the torch
    wheel in deploy/wheels/: the working tree itself gets no 190 MB file."""
    context = workdir / "context"
    listed = subprocess.run(
        ["git", "ls-files", "-z", "-co", "--exclude-standard"],
        cwd=REPO, capture_output=True, check=True, timeout=60,
    ).stdout.split(b"\0")  # fmt: skip
    for name in filter(None, (n.decode() for n in listed)):
        source = REPO / name
        if source.is_file():
            (context / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, context / name)
    shutil.copy2(wheel, context / "deploy" / "wheels" / wheel.name)
    return context


def _wait(predicate: Callable[[], Any], timeout_s: float, what: str) -> float:
    started = time.monotonic()
    while not predicate():
        if time.monotonic() - started > timeout_s:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        time.sleep(0.5)
    return time.monotonic() - started


@pytest.fixture(scope="module")
def podman(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Podman]:
    reason = _refusal()
    if reason:
        pytest.skip(reason)
    wheel = _torch_wheel()
    if wheel is None:
        pytest.skip(f"no torch 2.13.0 CPU wheel in {', '.join(map(str, TORCH_WHEEL_DIRS))}")
    engine = Podman(tmp_path_factory.mktemp("podman"))
    try:
        started = time.monotonic()
        code, errors = _run_group(
            ["sh", str(REPO / "deploy" / "build-base-image.sh"), BASE_IMAGE], engine.env, 900
        )
        assert code == 0, errors[-3000:]
        smoke = subprocess.run(
            ["podman", "run", "--rm", BASE_IMAGE, "true"],
            env=engine.env, capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        if smoke.returncode != 0:
            pytest.skip(f"podman cannot start a container here: {smoke.stderr.strip()[-500:]}")
        print(f"\nlocal base image ready in {time.monotonic() - started:.0f} s")
        engine.image = f"localhost/zenrl-test:{engine.project}"
        context = _build_context(engine.workdir, wheel)
        started = time.monotonic()
        engine.run(
            "build", "--build-arg", f"BASE_IMAGE={BASE_IMAGE}",
            "--build-arg", f"NODE_IMAGE={BASE_IMAGE}", "-t", engine.image, str(context),
            timeout=1200,
        )  # fmt: skip
        print(f"zenrl image built in {time.monotonic() - started:.0f} s")
        shutil.rmtree(context, ignore_errors=True)
        engine.start_socket(engine.socket)
        yield engine
    finally:
        engine.close()


def test_the_compose_stack_runs_in_containers(podman: Podman) -> None:
    with contextlib.ExitStack() as stack:
        refusal = netns_refusal()
        host = None if refusal else stack.enter_context(ActorHost())
        if host is None:
            print(f"no second host: {refusal}")
        _run_the_stack(podman, host)


def _run_the_stack(podman: Podman, host: ActorHost | None) -> None:
    api_port, router_port = free_port(), free_port()
    # The router is published where the second host reaches it; this machine reaches it too.
    router_ip = host.head_ip if host is not None else "127.0.0.1"
    env = {
        "ZENRL_IMAGE": podman.image,
        "ZENRL_API_TOKEN": TOKEN,
        "ZENRL_PUBLISH_API": f"127.0.0.1:{api_port}",
        "ZENRL_PUBLISH_ROUTER": f"{router_ip}:{router_port}",
    }
    remote = f"{podman.project}-host2"
    remote_socket = podman.workdir / "host2.sock"
    remote_env = {
        "ZENRL_IMAGE": podman.image,
        "HEAD": router_ip,
        "HEAD_PORT": str(router_port),
        "ZENRL_HOST_LABEL": "host2",
    }

    def compose(*args: str, on_host2: bool = False) -> str:
        if on_host2:
            file, socket, project, extra = ACTORS_FILE, remote_socket, remote, remote_env
        else:
            file, socket, project, extra = "deploy/docker-compose.yml", podman.socket, "", env
        done = podman.compose(*args, extra_env=extra, file=file, socket=socket, project=project)
        assert done.returncode == 0, f"docker-compose {' '.join(args)}:\n{done.stderr[-4000:]}"
        return done.stdout

    def logs() -> str:
        return podman.compose("logs", "--tail", "30", extra_env=env).stdout[-6000:]

    client = ApiClient(f"http://127.0.0.1:{api_port}", TOKEN)
    with HealthcheckDriver(podman, [podman.project, remote]):
        try:
            started = time.monotonic()
            compose("up", "-d", "--no-build", "--scale", "sim_actor=2")

            def all_healthy() -> bool:
                rows = podman.containers()
                return len(rows) == 6 and all(r["health"] == "healthy" for r in rows)

            healthy_s = _wait(all_healthy, 180, "every container healthy") + (
                time.monotonic() - started
            )
            assert sorted(r["service"] for r in podman.containers()) == sorted(
                [*SERVICES, "sim_actor"]
            )
            print(f"compose up --scale sim_actor=2: all 6 healthy after {healthy_s:.0f} s")

            job = client.submit(
                tiny_cartpole_experiment(
                    name="compose_podman",
                    budget={"env_steps": 300_000},  # still running after every step below
                    actors={"count": 5, "batch_size": 64},
                )
            )

            def alive() -> list[str]:
                return list(client.job(job["id"])["actors_alive"])

            _wait(lambda: len(alive()) == 2, 60, "2 actors on the job")
            compose("up", "-d", "--no-build", "--no-recreate", "--scale", "sim_actor=3")
            scale_s = _wait(lambda: len(alive()) == 3, 60, "3 actors on the job")
            print(f"--scale sim_actor=3: 3 alive in the API after {scale_s:.1f} s")

            # A crash, not a stop: the container's init is SIGKILLed from the host. docker's
            # and podman's `stop` count as the user's, which `unless-stopped` respects.
            before = set(alive())
            victim = next(r for r in podman.containers() if r["service"] == "sim_actor")
            os.kill(victim["pid"], signal.SIGKILL)
            gone_s = _wait(lambda: len(alive()) == 2, 5, "the killed actor out of the API")
            back_s = _wait(lambda: len(alive()) == 3, 90, "compose's restart back in the job")
            assert set(alive()) != before  # a fresh instance took the dead one's place
            state = client.job(job["id"])
            assert state["state"] == "running", state  # the job went on through it
            print(f"killed actor: gone from the API in {gone_s:.1f} s, back {back_s:.1f} s later")
            restarted = next(r for r in podman.containers() if r["name"] == victim["name"])
            assert restarted["running"] and restarted["pid"] != victim["pid"]

            if host is not None:  # deploy/docker-compose.actors.yml on a second machine
                podman.start_socket(remote_socket, netns=host.netns)
                started = time.monotonic()
                compose("up", "-d", "--no-build", "--scale", "sim_actor=2", on_host2=True)
                joined_s = _wait(lambda: len(alive()) == 5, 90, "the second host's 2 actors")
                nodes = client.job(job["id"])["actor_nodes"]
                assert sorted(nodes.values()).count("host2") == 2, nodes
                print(f"second host: its 2 actors on the job {joined_s:.1f} s after `up`")
                compose("down", on_host2=True)
                _wait(lambda: len(alive()) == 3, 5, "the second host's actors gone")
                assert client.job(job["id"])["state"] == "running"

            final = client.wait(job["id"], timeout=900)
            assert final["state"] == "done", final
            _check_final_match(final)
            curve = _curve(client, job["id"])
            assert curve["episodes"], "a done job has episodes on its curve"

            compose("down")
            assert not podman.containers()
            compose("up", "-d", "--no-build", "--scale", "sim_actor=1")
            _wait(client.healthy, 120, "the API back after down and up")
            again = client.job(job["id"])
            assert again["state"] == "done", again
            assert again["final_evaluation"] == final["final_evaluation"]
            assert _curve(client, job["id"]) == curve  # the volume kept the store
            print(f"down, up: job {job['id']} and its {len(curve['episodes'])} episodes kept")
        except AssertionError as failure:
            raise AssertionError(f"{failure}\n--- compose logs ---\n{logs()}") from None
        finally:
            client.close()
            if host is not None and remote_socket.exists():
                podman.compose(
                    "down", "--remove-orphans", extra_env=remote_env, file=ACTORS_FILE,
                    socket=remote_socket, project=remote, timeout=180,
                )  # fmt: skip
            podman.compose("down", "--volumes", "--remove-orphans", extra_env=env, timeout=180)


def _curve(client: ApiClient, job_id: str) -> dict[str, Any]:
    response = client._http.get(f"/jobs/{job_id}/curve")  # noqa: SLF001 (no curve method)
    response.raise_for_status()
    return dict(response.json())


def _check_final_match(final: dict[str, Any]) -> None:
    """Every contender played its episodes; the hand-written pole_angle balances; the job's
    policy and the random baseline are there with finite returns."""
    rows = {row["policy"]: row for row in final["final_evaluation"]["rows"]}
    assert {"learned", "pole_angle", "random"} <= set(rows), rows
    assert all(row["episodes"] == 3 for row in rows.values()), rows
    assert rows["pole_angle"]["mean_return"] > rows["random"]["mean_return"], rows
