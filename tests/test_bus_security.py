"""The locked-down bus: a real zenoh router on loopback with deploy/zenoh/router-acl.json5.

The router and every client are opened through the deployment settings the services use
(``ZENRL_ZENOH_CONFIG``, ``ZENRL_AUTH_DICTIONARY``, ``ZENRL_USER``/``ZENRL_PASSWORD``), one
username per role, each test over plain TCP and again over mutual TLS with the certificates of
``deploy/make-test-certs.sh`` (skipped without openssl). A denied put gets no error, only
silence (ZENOH-NOTES pitfall 10), so every "refused" check here runs beside a positive control
on the same subscriber: the allowed message arrives and the forged one, sent first, does not.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from services.common.acl import actor_username
from services.common.settings import Settings
from services.common.zenoh_bus import ZenohBus, open_bus, zenoh_config
from shared.bus import keys, qos
from shared.bus.interface import BusTimeout
from shared.bus.messages import Control, JobSpec, encode_message

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
ACL_CONFIG = ZENOH_DIR / "router-acl.json5"
PASSWORDS = {role: f"{role}-test-password" for role in keys.ROLES}
JOB = "job-1"
WAIT_S = 2.0  # bounded wait for a message that should arrive (loopback: milliseconds)
GRACE_S = 0.5  # after the control message arrived, how long a forged one sent before it may lag


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass(frozen=True)
class Router:
    port: int
    scheme: str  # "tcp", or "tls" for mutual TLS with the deploy/make-test-certs.sh certificates
    certs: Path | None = None

    def endpoint(self) -> str:
        host = "localhost" if self.scheme == "tls" else "127.0.0.1"  # a certificate names a host
        return f"{self.scheme}/{host}:{self.port}"

    def tls(self, name: str) -> dict[str, str]:
        if self.certs is None:
            return {}
        return {
            "tls_root_ca": str(self.certs / "ca.pem"),
            "tls_cert": str(self.certs / f"{name}.pem"),
            "tls_key": str(self.certs / f"{name}-key.pem"),
        }


@pytest.fixture(scope="module", params=["tcp", "tls"])
def router(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Router]:
    """The ACL router on a free loopback port, over plain TCP and over mutual TLS."""
    directory = tmp_path_factory.mktemp(f"acl-{request.param}")
    certs = None
    if request.param == "tls":
        if shutil.which("openssl") is None:
            pytest.skip("openssl makes the test certificates")
        certs = directory / "tls"
        subprocess.run(
            ["sh", str(ROOT / "deploy" / "make-test-certs.sh"), str(certs)],
            check=True,
            capture_output=True,
            timeout=60,
        )
    dictionary = directory / "users.txt"
    dictionary.write_text("".join(f"{user}:{password}\n" for user, password in PASSWORDS.items()))
    spec = Router(_free_port(), request.param, certs)
    settings = Settings(
        mode="router",
        listen=(spec.endpoint(),),
        shm=False,
        zenoh_config=str(ACL_CONFIG),
        auth_dictionary=str(dictionary),
        **spec.tls("router"),
    )
    bus = ZenohBus(settings)
    try:
        yield spec
    finally:
        bus.close()


def _client_settings(router: Router, user: str = "", password: str = "") -> Settings:
    return Settings(
        mode="client",
        connect=(router.endpoint(),),
        shm=False,
        zenoh_config=str(ZENOH_DIR / "client.json5"),
        user=user,
        password=password,
        # A certificate per role; an unknown user presents the actor's.
        **router.tls(user if user in keys.ROLES else "actor"),
    )


@contextmanager
def _client(router: Router, role: str, passwords: dict[str, str] = PASSWORDS) -> Iterator[ZenohBus]:
    bus = ZenohBus(_client_settings(router, role, passwords[role]))
    try:
        yield bus
    finally:
        bus.close()


class _Received:
    """Payloads a subscriber got, with a bounded wait for one of them."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []
        self._changed = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        with self._changed:
            self.payloads.append(payload)
            self._changed.notify_all()

    def wait_for(self, payload: bytes, timeout: float = WAIT_S) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: payload in self.payloads, timeout)


def _put(bus: ZenohBus, key: str, payload: bytes, quality: qos.QoS) -> None:
    """Put as a service does: declare, wait (boundedly) for a subscriber, send."""
    publisher = bus.publisher(key, quality)
    # A denied publisher never sees the subscriber; it sends anyway, and the router drops it.
    publisher.wait_for_subscribers(1.0)
    publisher.put(payload)
    time.sleep(0.05)  # let the put leave before the publisher is undeclared
    publisher.close()


def _only_genuine_arrives(
    subscriber: ZenohBus,
    key: str,
    forge: Callable[[bytes], None],
    send: Callable[[bytes], None],
) -> list[bytes]:
    """Subscribe to ``key``, send the forged payload, then the genuine one; what arrived."""
    received = _Received()
    handle = subscriber.subscribe(key, received)
    try:
        forge(b"forged")
        send(b"genuine")
        assert received.wait_for(b"genuine"), "the positive control did not arrive"
        time.sleep(GRACE_S)
        return list(received.payloads)
    finally:
        handle.close()


def _transitions_arriving(
    learner: ZenohBus, key: str, forger: ZenohBus, actor: ZenohBus
) -> list[bytes]:
    """What the learner gets of a forged and then a genuine transitions put on ``key``."""
    return _only_genuine_arrives(
        learner,
        keys.transitions(JOB),
        lambda payload: _put(forger, key, payload, qos.EXPERIENCE),
        lambda payload: _put(actor, key, payload, qos.EXPERIENCE),
    )


def _query_all(bus: ZenohBus, key: str, expected: bytes) -> list[bytes]:
    """Replies from every queryable on ``key``, retried until ``expected`` is among them (the
    queryables' declarations take a moment to reach the router). Unconsolidated and to all
    targets: by default a query may ask one queryable only, and replies on one key are merged
    into one, either of which could hide a forged reply."""
    deadline = time.monotonic() + WAIT_S
    while True:
        replies = bus.session.get(
            key,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=0.5,
        )
        payloads = [reply.ok.payload.to_bytes() for reply in replies if reply.ok is not None]
        if expected in payloads or time.monotonic() > deadline:
            return payloads
        time.sleep(0.05)


# --- authentication ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("user", "password"),
    [("", ""), ("actor", "wrong-password"), ("intruder", "actor-test-password")],
    ids=["no-credentials", "wrong-password", "unknown-user"],
)
def test_a_client_without_valid_credentials_cannot_open_a_session(
    router: Router, user: str, password: str
) -> None:
    with pytest.raises(BusTimeout):
        bus = open_bus(_client_settings(router, user, password), wait_s=0.0)
        bus.close()  # only reached if the router admitted it
    for role in keys.ROLES:  # the positive control: each role's own credentials get in
        with _client(router, role) as bus:
            assert bus.session.info.zid() is not None


# --- weights -----------------------------------------------------------------------------------


def test_only_the_learner_identity_puts_weights(router: Router) -> None:
    with (
        _client(router, "learner") as learner,
        _client(router, "actor") as forger,
        _client(router, "actor") as actor,
        _client(router, "evaluator") as evaluator,
    ):
        # The subscribers are other sessions: a session delivers its own puts without the router.
        for subscriber in (actor, evaluator):  # the two consumers of weights
            arrived = _only_genuine_arrives(
                subscriber,
                keys.weights(JOB),
                lambda payload: _put(forger, keys.weights(JOB), payload, qos.WEIGHTS),
                lambda payload: _put(learner, keys.weights(JOB), payload, qos.WEIGHTS),
            )
            assert arrived == [b"genuine"]


def test_only_the_learner_identity_serves_latest_weights(router: Router) -> None:
    with (
        _client(router, "learner") as learner,
        _client(router, "actor") as forger,
        _client(router, "actor") as actor,
    ):
        key = keys.weights_latest(JOB)
        served = [
            forger.serve(key, lambda _: [(key, b"forged")]),
            learner.serve(key, lambda _: [(key, b"genuine")]),
        ]
        try:
            assert _query_all(actor, key, b"genuine") == [b"genuine"]
        finally:
            for handle in served:
                handle.close()


# --- experience --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "subscriber_role"),
    [
        (keys.transitions(JOB, "actor-1"), "learner"),
        (keys.episodes(JOB, "actor-1"), "api"),
    ],
    ids=["transitions", "episodes"],
)
def test_the_actor_identity_publishes_experience(
    router: Router, key: str, subscriber_role: str
) -> None:
    with _client(router, "actor") as actor, _client(router, subscriber_role) as subscriber:
        received = _Received()
        handle = subscriber.subscribe(key.rsplit("/", 1)[0] + "/*", received)
        try:
            _put(actor, key, b"experience", qos.EXPERIENCE)
            assert received.wait_for(b"experience")
        finally:
            handle.close()


def test_only_the_actor_identity_publishes_transitions(router: Router) -> None:
    key = keys.transitions(JOB, "actor-1")
    with (
        _client(router, "learner") as learner,
        _client(router, "actor") as actor,
        _client(router, "evaluator") as evaluator,
    ):
        assert _transitions_arriving(learner, key, evaluator, actor) == [b"genuine"]


# --- job control and job specs -----------------------------------------------------------------


@pytest.mark.parametrize("subscriber_role", ["learner", "actor"])
def test_only_the_api_identity_puts_job_control(router: Router, subscriber_role: str) -> None:
    stop = Control(job_id=JOB, command="stop", reason="forged")
    with (
        _client(router, "api") as api,
        _client(router, "actor") as forger,
        _client(router, subscriber_role) as subscriber,
    ):
        arrived = _only_genuine_arrives(
            subscriber,
            keys.control("*"),
            lambda _: _put(forger, keys.control(JOB), encode_message(stop), qos.CONTROL),
            lambda payload: _put(api, keys.control(JOB), payload, qos.CONTROL),
        )
        assert arrived == [b"genuine"]


def test_only_the_api_identity_serves_job_specs(router: Router) -> None:
    key = keys.jobs_active()
    genuine = encode_message(JobSpec(job_id=JOB, experiment={"name": "genuine"}))
    forged = encode_message(JobSpec(job_id="job-0", experiment={"name": "forged"}))
    with (
        _client(router, "api") as api,
        _client(router, "actor") as forger,
        _client(router, "learner") as learner,
    ):
        served = [
            forger.serve(key, lambda _: [(key, forged)]),
            api.serve(key, lambda _: [(key, genuine)]),
        ]
        try:
            assert _query_all(learner, key, genuine) == [genuine]
        finally:
            for handle in served:
                handle.close()


# --- liveliness --------------------------------------------------------------------------------


def test_membership_tokens_reach_the_api_only_under_the_holders_role(router: Router) -> None:
    with (
        _client(router, "api") as api,
        _client(router, "actor") as actor,
        _client(router, "learner") as learner,
    ):
        real = actor.declare_alive(keys.job_member(JOB, "actor", "actor-1"))
        impostor = actor.declare_alive(keys.job_member(JOB, "learner", "fake-learner"))
        genuine = learner.declare_alive(keys.job_member(JOB, "learner", "learner-1"))
        try:
            deadline = time.monotonic() + WAIT_S
            members: list[str] = []
            while time.monotonic() < deadline and len(members) < 2:
                members = api.alive(keys.job_member(JOB), 0.5)
            time.sleep(GRACE_S)
            members = api.alive(keys.job_member(JOB), 0.5)
            assert members == sorted(
                [
                    keys.job_member(JOB, "actor", "actor-1"),
                    keys.job_member(JOB, "learner", "learner-1"),
                ]
            )
        finally:
            for handle in (real, impostor, genuine):
                handle.close()


@pytest.mark.parametrize("role", ["learner", "evaluator"])
def test_a_worker_sees_whether_a_job_has_one_of_its_kind_already(router: Router, role: str):
    """The claim check of services/{learner,evaluator}/service.py: one learner and one
    evaluator per job, so a second one takes another job."""
    with _client(router, role) as first, _client(router, role) as second:
        token = first.declare_alive(keys.job_member(JOB, role, f"{role}-1"))
        try:
            deadline = time.monotonic() + WAIT_S
            seen: list[str] = []
            while time.monotonic() < deadline and not seen:
                seen = second.alive(keys.job_member(JOB, role, "*"), 0.5)
            assert seen == [keys.job_member(JOB, role, f"{role}-1")]
        finally:
            token.close()


def test_an_actor_watches_its_peers_on_a_job_and_nothing_else(router: Router) -> None:
    """The actors' JobPeers watch: pushed joins of other actors arrive; a learner's token, under
    a key the actor role may not watch, does not."""
    with (
        _client(router, "actor") as watcher,
        _client(router, "actor") as peer,
        _client(router, "learner") as learner,
    ):
        seen = _Received()
        watches = [
            watcher.watch_alive(
                keys.job_member(JOB, "actor", "*"), lambda key, alive: seen(key, key.encode())
            ),
            watcher.watch_alive(
                keys.job_member(JOB, "learner", "*"), lambda key, alive: seen(key, key.encode())
            ),
        ]
        tokens = [learner.declare_alive(keys.job_member(JOB, "learner", "learner-1"))]
        try:
            time.sleep(GRACE_S)  # the learner's token, if it could reach the watcher, has
            tokens.append(peer.declare_alive(keys.job_member(JOB, "actor", "actor-2")))
            assert seen.wait_for(keys.job_member(JOB, "actor", "actor-2").encode())
            time.sleep(GRACE_S)
            assert seen.payloads == [keys.job_member(JOB, "actor", "actor-2").encode()]
        finally:
            for handle in (*tokens, *watches):
                handle.close()


# --- one identity per actor host (ZENRL_ACL_ACTOR_HOSTS) ---------------------------------------

HOSTS = ("a1", "a2")
HOST_PASSWORDS = {**PASSWORDS, **{actor_username(h): f"{h}-test-password" for h in HOSTS}}


@pytest.fixture(scope="module")
def host_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    """The ACL router with a username per actor host (plain TCP: the TLS path is the same)."""
    dictionary = tmp_path_factory.mktemp("acl-hosts") / "users.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in HOST_PASSWORDS.items()))
    spec = Router(_free_port(), "tcp")
    settings = Settings(
        mode="router",
        listen=(spec.endpoint(),),
        shm=False,
        zenoh_config=str(ACL_CONFIG),
        auth_dictionary=str(dictionary),
        acl_actor_hosts=HOSTS,
    )
    bus = ZenohBus(settings)
    try:
        yield spec
    finally:
        bus.close()


def _host_client(router: Router, user: str) -> AbstractContextManager[ZenohBus]:
    return _client(router, user, HOST_PASSWORDS)


@pytest.mark.parametrize("kind", ["transitions", "episodes"])
def test_an_actor_host_publishes_only_under_its_own_actor_ids(host_router: Router, kind: str):
    key = {"transitions": keys.transitions, "episodes": keys.episodes}[kind](JOB, "actor-a2-0001")
    with (
        _host_client(host_router, "actor-a1") as a1,
        _host_client(host_router, "actor-a2") as a2,
        _host_client(host_router, "api" if kind == "episodes" else "learner") as subscriber,
    ):
        arrived = _only_genuine_arrives(
            subscriber,
            key.rsplit("/", 1)[0] + "/*",
            lambda payload: _put(a1, key, payload, qos.EXPERIENCE),  # a1 posing as a2's actor
            lambda payload: _put(a2, key, payload, qos.EXPERIENCE),
        )
        assert arrived == [b"genuine"]


def test_an_actor_host_holds_membership_only_under_its_own_ids(host_router: Router) -> None:
    with (
        _host_client(host_router, "api") as api,
        _host_client(host_router, "actor-a1") as a1,
    ):
        own = a1.declare_alive(keys.job_member(JOB, "actor", "actor-a1-0001"))
        impostor = a1.declare_alive(keys.job_member(JOB, "actor", "actor-a2-0001"))
        try:
            deadline = time.monotonic() + WAIT_S
            members: list[str] = []
            while time.monotonic() < deadline and not members:
                members = api.alive(keys.job_member(JOB), 0.5)
            time.sleep(GRACE_S)
            assert api.alive(keys.job_member(JOB), 0.5) == [
                keys.job_member(JOB, "actor", "actor-a1-0001")
            ]
        finally:
            for handle in (own, impostor):
                handle.close()


def test_with_host_identities_the_shared_actor_username_publishes_nothing(
    host_router: Router,
) -> None:
    key = keys.transitions(JOB, "actor-a1-0001")
    with (
        _host_client(host_router, "actor") as shared,
        _host_client(host_router, "actor-a1") as a1,
        _host_client(host_router, "learner") as learner,
    ):
        assert _transitions_arriving(learner, key, shared, a1) == [b"genuine"]


def test_host_identities_need_an_access_controlled_router() -> None:
    with pytest.raises(ValueError, match="access_control enabled"):
        zenoh_config(
            Settings(
                mode="router", zenoh_config=str(ZENOH_DIR / "router.json5"), acl_actor_hosts=("a1",)
            )
        )
    with pytest.raises(ValueError, match="access_control enabled"):
        zenoh_config(Settings(mode="client", zenoh_config=str(ACL_CONFIG), acl_actor_hosts=("a1",)))
    with pytest.raises(ValueError, match="actor host 'a-1'"):
        zenoh_config(
            Settings(mode="router", zenoh_config=str(ACL_CONFIG), acl_actor_hosts=("a-1",))
        )


# --- the shipped file --------------------------------------------------------------------------


def test_acl_router_config_matches_the_plain_router_config() -> None:
    acl = zenoh.Config.from_file(str(ACL_CONFIG))
    plain = zenoh.Config.from_file(str(ZENOH_DIR / "router.json5"))
    for path in (
        "mode",
        "listen/endpoints",
        "scouting/multicast/enabled",
        "transport/link/tx/lease",
        "transport/shared_memory/enabled",
    ):
        assert json.loads(acl.get_json(path)) == json.loads(plain.get_json(path)), path
    assert json.loads(acl.get_json("access_control/enabled")) is True
    assert json.loads(acl.get_json("access_control/default_permission")) == "deny"


@pytest.mark.parametrize("role", ["actor", "evaluator"])
def test_a_follower_can_ask_whether_a_learner_holds_the_jobs_token(router: Router, role: str):
    """Actors and the evaluator take status and weights only from a learner holding the job's
    token (services/common/jobs.py, MemberCheck): the rules must let them ask."""
    with _client(router, role) as follower, _client(router, "learner") as learner:
        token = learner.declare_alive(keys.job_member(JOB, "learner", "learner-1"))
        try:
            deadline = time.monotonic() + 5.0
            found: list[str] = []
            while not found and time.monotonic() < deadline:
                found = follower.alive(keys.job_member(JOB, "learner", "learner-1"), 1.0)
            assert found == [keys.job_member(JOB, "learner", "learner-1")]
        finally:
            token.close()
