"""The API over the in-memory bus: auth, validation, job states from bus messages, drop counting,
membership tokens, the jobs/active queryable, control messages, the dashboard and the server."""

from __future__ import annotations

import csv
import io
import math
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel, ConfigDict

from services.api.app import create_app
from services.api.bridge import Bridge
from services.api.main import ApiServer
from services.api.routes.dashboard import STATIC_DIR
from services.api.store import Store
from services.common.api_client import ApiClient
from services.common.settings import Settings, load_settings
from services.launcher import BusSecurity
from shared.bus import keys, qos
from shared.bus.codec import pack
from shared.bus.memory import InMemoryBus
from shared.bus.messages import (
    Control,
    EpisodeSummary,
    Evaluation,
    EvaluationRow,
    JobSpec,
    LearnerStatus,
    MatchRow,
    Message,
    ServiceStats,
    decode_message,
    encode_message,
)

TOKEN = "test-token-1234"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EXPERIMENT_FILE = Path(__file__).resolve().parents[1] / "experiments" / "cartpole" / "ppo.toml"


@dataclass
class Api:
    client: TestClient
    bus: InMemoryBus
    bridge: Bridge
    controls: list[Control]

    def submit(self, **overrides: Any) -> dict[str, Any]:
        response = self.client.post(
            "/jobs", json={"experiment": experiment(), **overrides}, headers=AUTH
        )
        assert response.status_code == 201, response.text
        return response.json()

    def publish(self, key: str, payload: Message | bytes) -> None:
        # The API takes a job's status, evaluations and stats only from an instance that holds
        # the job's token of its role.
        sender = {
            LearnerStatus: lambda m: ("learner", m.learner_id),
            Evaluation: lambda m: ("evaluator", m.evaluator_id),
            ServiceStats: lambda m: (m.role, m.instance_id),
        }.get(type(payload))
        if sender is not None:
            token = keys.job_member(payload.job_id, *sender(payload))
            if not self.bus.alive(token, 0.0):
                self.bus.declare_alive(token)
        data = payload if isinstance(payload, bytes) else encode_message(payload)
        self.bus.publisher(key, qos.REPORTS).put(data)
        assert self.bridge.flush(timeout=5.0)

    def job(self, job_id: str) -> dict[str, Any]:
        response = self.client.get(f"/jobs/{job_id}")
        assert response.status_code == 200, response.text
        return response.json()


class _GammaCheck(BaseModel):
    """Stands in for the learner's algorithm registry."""

    model_config = ConfigDict(extra="forbid")
    gamma: float = 0.99
    n_steps: int = 2048
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gae_lambda: float = 0.95


def check_algorithm(name: str, config: dict[str, Any]) -> None:
    if name != "ppo":
        raise KeyError(f"unknown algorithm {name!r}")
    _GammaCheck.model_validate(config)


def experiment() -> dict[str, Any]:
    with open(EXPERIMENT_FILE, "rb") as handle:
        return tomllib.load(handle)


@pytest.fixture
def api(tmp_path: Path) -> Iterator[Api]:
    bus = InMemoryBus()
    controls: list[Control] = []
    bus.subscribe(keys.control("*"), lambda key, data: controls.append(decode_message(data)))
    settings = Settings(api_token=TOKEN, var_dir=str(tmp_path))
    store = Store(settings.store_path)
    app = create_app(settings, bus, store, algorithm_check=check_algorithm)
    with TestClient(app) as client:
        yield Api(client, bus, app.state.bridge, controls)
    store.close()


# -- message builders -------------------------------------------------------------------------
def status(job_id: str, state: str, seq: int, **changes: Any) -> LearnerStatus:
    fields: dict[str, Any] = dict(
        job_id=job_id,
        learner_id="learner-1",
        seq=seq,
        state=state,
        env_steps=0,
        episodes=0,
        updates=0,
        weights_version=0,
        dropped={},
        metrics={},
        message="",
    )
    return LearnerStatus(**{**fields, **changes})


def episode(
    job_id: str, seq: int, episode_return: float = 20.0, length: int = 20, actor_id: str = "a1"
) -> EpisodeSummary:
    return EpisodeSummary(
        job_id=job_id,
        actor_id=actor_id,
        run_id=f"run-{actor_id}",
        seq=seq,
        episode_id=seq,
        episode_return=episode_return,
        length=length,
        outcome="pole_fell",
        success=False,
        terminated=True,
        policy_version=1,
        env_steps=(seq + 1) * length,
    )


def evaluation(job_id: str, phase: str, seq: int, env_steps: int) -> Evaluation:
    rows = [EvaluationRow("ppo", 10, 450.0, 12.5, 450.0, 0.9, {"timeout": 9, "pole_fell": 1})]
    matches: tuple[MatchRow, ...] = ()
    if phase == "final":
        rows.append(EvaluationRow("random", 10, 22.0, 3.0, 22.0, 0.0, {"pole_fell": 10}))
        matches = (
            MatchRow("random", "ppo", 5, 1, 2, 0.5, 20),
            MatchRow("ppo", "random", 5, 4, 9, 0.8, 20),
        )
    return Evaluation(job_id, "eval-1", seq, phase, 7, env_steps, tuple(rows), matches)


# -- auth and validation ------------------------------------------------------------------------
def test_submit_needs_the_token(api: Api) -> None:
    body = {"experiment": experiment()}
    assert api.client.post("/jobs", json=body).status_code == 401
    wrong = {"Authorization": "Bearer not-the-token"}
    assert api.client.post("/jobs", json=body, headers=wrong).status_code == 401
    basic = {"Authorization": f"Basic {TOKEN}"}
    assert api.client.post("/jobs", json=body, headers=basic).status_code == 401
    assert api.client.get("/jobs").json() == []

    response = api.client.post("/jobs", json=body, headers=AUTH)
    assert response.status_code == 201
    job = response.json()
    assert re.fullmatch(r"cartpole_ppo-[0-9a-f]{8}", job["id"])
    assert (job["state"], job["task"], job["algorithm"], job["progress"]) == (
        "queued",
        "cartpole",
        "ppo",
        0.0,
    )
    assert [j["id"] for j in api.client.get("/jobs").json()] == [job["id"]]


def test_overrides_apply(api: Api) -> None:
    job = api.submit(seed=7, actors=3)
    assert job["experiment"]["seed"] == 7
    assert job["experiment"]["actors"]["count"] == 3
    assert job["experiment"]["actors"]["batch_size"] == 256  # the rest of the table is kept


def _with(path: str, value: Any) -> dict[str, Any]:
    data = experiment()
    *parents, leaf = path.split(".")
    table = data
    for name in parents:
        table = table[name]
    if value is _DELETE:
        del table[leaf]
    else:
        table[leaf] = value
    return data


_DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        ("bogus", 1, "bogus: extra inputs are not permitted"),
        ("budget.env_steps", "many", "budget.env_steps: "),
        ("task", "chess", "task: value error, unknown task 'chess'"),
        ("budget", _DELETE, "budget: field required"),
        ("actors.count", 0, "actors.count: "),
        ("algorithm.config.gamma", "high", "algorithm.config.gamma: "),
        ("algorithm.config.gama", 0.9, "algorithm.config.gama: extra inputs"),
        ("algorithm.name", "dqn", "algorithm: unknown algorithm 'dqn'"),
    ],
)
def test_bad_spec_names_the_field(api: Api, path: str, value: Any, expected: str) -> None:
    response = api.client.post("/jobs", json={"experiment": _with(path, value)}, headers=AUTH)
    assert response.status_code == 422
    assert expected in response.json()["detail"].lower()
    assert api.client.get("/jobs").json() == []


def test_refuses_to_start_without_a_token(tmp_path: Path) -> None:
    store = Store(tmp_path / "db")
    try:
        with pytest.raises(ValueError, match="api_token"):
            create_app(Settings(api_token=""), InMemoryBus(), store)
    finally:
        store.close()
    with pytest.raises(ValueError, match="api_token"):
        ApiServer(Settings(api_token="", var_dir=str(tmp_path)), InMemoryBus())


def test_unknown_job_is_404(api: Api) -> None:
    assert api.client.get("/jobs/nope").status_code == 404
    assert api.client.get("/jobs/nope/curve").status_code == 404
    assert api.client.post("/jobs/nope/stop", headers=AUTH).status_code == 404
    assert api.client.post("/jobs/nope/stop").status_code == 401  # auth first, no leak


# -- job life from bus messages -----------------------------------------------------------------
def test_queued_running_done_with_curve(api: Api) -> None:
    job_id = api.submit()["id"]
    start = api.controls[-1]
    assert (start.command, start.job_id, start.spec.job_id) == ("start", job_id, job_id)
    assert start.spec.experiment["budget"]["env_steps"] == 300_000

    api.publish(keys.status(job_id), status(job_id, "starting", 0))
    assert (api.job(job_id)["state"], api.job(job_id)["phase"]) == ("queued", "starting")
    api.publish(keys.status(job_id), status(job_id, "running", 1))
    assert api.job(job_id)["state"] == "running"

    for seq in range(3):
        api.publish(keys.episodes(job_id, "a1"), episode(job_id, seq, 10.0 + seq, 10 + seq))
    api.publish(keys.evaluations(job_id), evaluation(job_id, "periodic", 0, env_steps=30))
    metrics = {"losses/value": 0.25, "charts/episode_return": 11.0}
    api.publish(
        keys.status(job_id),
        status(job_id, "done", 2, env_steps=150_000, episodes=3, updates=4, metrics=metrics),
    )
    job = api.job(job_id)
    assert (job["state"], job["phase"], job["progress"]) == ("running", "final_evaluation", 0.5)
    assert (job["episodes"], job["updates"], job["metrics"]) == (3, 4, metrics)
    assert job["last_evaluation"]["rows"][0]["mean_return"] == 450.0

    api.publish(keys.evaluations(job_id), evaluation(job_id, "final", 1, env_steps=150_000))
    job = api.job(job_id)
    assert (job["state"], job["phase"]) == ("done", None)
    assert [row["policy"] for row in job["final_evaluation"]["rows"]] == ["ppo", "random"]
    assert [
        (m["policy"], m["opponent"], m["matches_won"]) for m in job["final_evaluation"]["matches"]
    ] == [("random", "ppo", 1), ("ppo", "random", 4)]
    assert job["last_evaluation"]["matches"] == job["final_evaluation"]["matches"]
    assert job["dropped"] == {}

    curve = api.client.get(f"/jobs/{job_id}/curve").json()
    assert [p["env_steps"] for p in curve["episodes"]] == [10, 21, 33]
    assert [p["episode_return"] for p in curve["episodes"]] == [10.0, 11.0, 12.0]
    assert [(e["phase"], e["policy"]) for e in curve["evaluations"]] == [
        ("periodic", "ppo"),
        ("final", "ppo"),
        ("final", "random"),
    ]

    response = api.client.get(f"/jobs/{job_id}/curve", params={"format": "csv"})
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert list(rows[0]) == [
        "series",
        "env_steps",
        "value",
        "ci95",
        "weights_version",
        "actor_id",
        "policy",
    ]
    assert [r["series"] for r in rows] == ["episode"] * 3 + ["evaluation"] * 3
    assert float(rows[2]["value"]) == 12.0 and rows[2]["actor_id"] == "a1"
    assert (float(rows[3]["ci95"]), rows[3]["policy"]) == (12.5, "ppo")


def test_learner_failure_is_kept_with_its_message(api: Api) -> None:
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "running", 0))
    api.publish(keys.status(job_id), status(job_id, "failed", 1, message="loss became NaN"))
    job = api.job(job_id)
    assert (job["state"], job["message"]) == ("failed", "loss became NaN")


def test_bad_messages_are_counted_and_do_not_break_later_ones(api: Api) -> None:
    job_id = api.submit()["id"]
    key = keys.episodes(job_id, "a1")
    api.publish(key, b"\xc1 definitely not msgpack")
    api.publish(key, pack({"v": 99, "kind": "episode", **episode(job_id, 0).to_map()}))
    api.publish(key, episode(job_id, 1, episode_return=math.nan))
    api.publish(key, episode(job_id, 2))
    other = api.submit()["id"]
    api.publish(key, episode(other, 3))  # a message for another job on this job's key
    api.publish(keys.episodes(job_id, "a2"), episode(job_id, 4))  # a1's summary on a2's key
    learner_dropped = {"stale": 4, "garbage": 1}
    api.publish(keys.status(job_id), status(job_id, "running", 0, dropped=learner_dropped))

    job = api.job(job_id)
    assert job["state"] == "running"
    assert job["dropped"] == {
        "garbage": 2,
        "version": 1,
        "nonfinite": 1,
        "foreign": 1,
        "sender": 1,
        "stale": 4,
    }
    curve = api.client.get(f"/jobs/{job_id}/curve").json()
    assert [p["episode_return"] for p in curve["episodes"]] == [20.0]
    assert api.client.get("/healthz").json()["status"] == "ok"


def test_sequence_gaps_and_duplicates_are_counted(api: Api) -> None:
    job_id = api.submit()["id"]
    key = keys.episodes(job_id, "a1")
    for seq in (0, 1, 1, 4):
        api.publish(key, episode(job_id, seq))
    job = api.job(job_id)
    assert job["dropped"] == {"gap": 2, "duplicate": 1}
    assert len(api.client.get(f"/jobs/{job_id}/curve").json()["episodes"]) == 3


# -- liveliness, queryable, control ---------------------------------------------------------------
def test_membership_tokens_show_as_alive(api: Api) -> None:
    job_id = api.submit()["id"]
    actor = api.bus.declare_alive(keys.job_member(job_id, "actor", "a1"))
    learner = api.bus.declare_alive(keys.job_member(job_id, "learner", "l1"))
    job = api.job(job_id)
    assert (job["actors_alive"], job["learners_alive"], job["evaluators_alive"]) == (
        ["a1"],
        ["l1"],
        [],
    )
    actor.close()
    assert api.job(job_id)["actors_alive"] == []
    assert api.job(job_id)["learners_alive"] == ["l1"]
    learner.close()


def test_tokens_declared_before_start_are_seen(tmp_path: Path) -> None:
    bus = InMemoryBus()
    token = bus.declare_alive(keys.job_member("j1", "actor", "early"))
    store = Store(tmp_path / "db")
    bridge = Bridge(bus, store)
    bridge.start()
    try:
        assert bridge.members("j1")["actor"] == ["early"]
    finally:
        bridge.stop()
        token.close()
        store.close()


def test_jobs_active_queryable_returns_the_spec(api: Api) -> None:
    first = api.submit()
    second = api.submit(seed=3)
    replies = api.bus.query(keys.jobs_active(), timeout=1.0)
    assert {key for key, _ in replies} == {keys.jobs_active()}
    specs = [decode_message(payload, JobSpec) for _, payload in replies]
    assert [s.job_id for s in specs] == [first["id"], second["id"]]  # oldest first
    assert specs[1].experiment == second["experiment"]

    api.client.post(f"/jobs/{first['id']}/stop", headers=AUTH)
    replies = api.bus.query(keys.jobs_active(), timeout=1.0)
    assert [decode_message(p, JobSpec).job_id for _, p in replies] == [second["id"]]


def test_stop_publishes_control(api: Api) -> None:
    queued = api.submit()["id"]
    assert api.client.post(f"/jobs/{queued}/stop").status_code == 401
    response = api.client.post(f"/jobs/{queued}/stop", headers=AUTH)
    assert response.status_code == 200
    assert response.json()["state"] == "stopped"  # a queued job stops at once
    assert (api.controls[-1].command, api.controls[-1].job_id) == ("stop", queued)
    assert api.client.post(f"/jobs/{queued}/stop", headers=AUTH).status_code == 409

    running = api.submit()["id"]
    api.publish(keys.status(running), status(running, "running", 0))
    job = api.client.post(f"/jobs/{running}/stop", headers=AUTH).json()
    assert (job["state"], job["message"]) == ("running", "stop requested")
    assert (api.controls[-1].command, api.controls[-1].job_id) == ("stop", running)
    api.publish(keys.status(running), status(running, "stopped", 1, message="stopped on request"))
    assert api.job(running)["state"] == "stopped"


# -- health, dashboard, server -------------------------------------------------------------------
def test_health(api: Api, tmp_path: Path) -> None:
    response = api.client.get("/healthz")
    assert response.status_code == 200 and response.json()["status"] == "ok"
    # Without its lifespan the bridge never starts: not ready.
    store = Store(tmp_path / "idle.db")
    try:
        idle = TestClient(create_app(Settings(api_token=TOKEN), InMemoryBus(), store))
        assert idle.get("/healthz").status_code == 503
    finally:
        store.close()


def test_dashboard_is_served(api: Api) -> None:
    page = api.client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "/static/vendor/uPlot.iife.min.js" in page.text
    assert "/static/dashboard.js" in page.text
    assert "http" not in page.text.replace("http-equiv", "")  # nothing from a CDN
    for asset in ("dashboard.js", "dashboard.css"):
        assert api.client.get(f"/static/{asset}").status_code == 200


@pytest.mark.skipif(
    not (STATIC_DIR / "vendor" / "uPlot.iife.min.js").exists(),
    reason="uPlot is not vendored: run `make vendor` (needs npm)",
)
def test_vendored_chart_library_is_served(api: Api) -> None:
    assert api.client.get("/static/vendor/uPlot.iife.min.js").status_code == 200
    assert api.client.get("/static/vendor/uPlot.min.css").status_code == 200


def test_server_starts_and_stops(tmp_path: Path) -> None:
    settings = Settings(api_token=TOKEN, var_dir=str(tmp_path), api_port=0)
    server = ApiServer(settings, InMemoryBus()).start()
    url = server.url
    try:
        assert httpx.get(f"{url}/healthz", timeout=5).json()["status"] == "ok"
        body = {"experiment": experiment()}
        created = httpx.post(f"{url}/jobs", json=body, headers=AUTH, timeout=5)
        assert created.status_code == 201
    finally:
        server.stop()
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{url}/healthz", timeout=1)
    reopened = Store(settings.store_path)  # the server closed its store; the job is on disk
    try:
        assert [job.id for job in reopened.list_jobs()] == [created.json()["id"]]
    finally:
        reopened.close()


def test_the_api_serves_https_with_its_certificate(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl makes the test certificates")
    certs = BusSecurity.generate(tmp_path / "secrets", tls=True).certs
    assert certs is not None
    settings = Settings(
        api_token=TOKEN,
        var_dir=str(tmp_path),
        api_port=0,
        api_tls_cert=str(certs / "router.pem"),
        api_tls_key=str(certs / "router-key.pem"),
    )
    server = ApiServer(settings, InMemoryBus()).start()
    url = server.url
    assert url.startswith("https://127.0.0.1:")
    client = ApiClient(url, TOKEN, verify=str(certs / "ca.pem"))
    try:
        assert client.healthy()
        assert client.submit(experiment())["state"] == "queued"
        with pytest.raises(httpx.ConnectError):  # a client that does not trust the CA
            httpx.get(f"{url}/healthz", timeout=5)
        with pytest.raises(httpx.TransportError):  # plain http is not served
            httpx.get(url.replace("https://", "http://") + "/healthz", timeout=5)
    finally:
        client.close()
        server.stop()


def test_half_an_api_certificate_is_refused() -> None:
    with pytest.raises(ValueError, match="ZENRL_API_TLS_CERT and ZENRL_API_TLS_KEY"):
        load_settings({"ZENRL_API_TLS_CERT": "/etc/zenrl/api.pem"})


_SERVE_UNTIL_SIGTERM = """
import os, signal, sys, threading, time
from services.api.main import ApiServer
from services.common.settings import Settings
from shared.bus.memory import InMemoryBus

server = ApiServer(Settings(api_token="t", var_dir=sys.argv[1], api_port=0), InMemoryBus())

def terminate():
    while not server.started:
        time.sleep(0.05)
    os.kill(os.getpid(), signal.SIGTERM)

threading.Thread(target=terminate, daemon=True).start()
server.serve()
print("serve returned", flush=True)
"""


def test_sigterm_ends_serve_cleanly(tmp_path: Path) -> None:
    """``zenrl api`` under SIGTERM: graceful shutdown, then ``serve`` returns (exit code 0)."""
    done = subprocess.run(
        [sys.executable, "-c", _SERVE_UNTIL_SIGTERM, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode == 0, done.stderr
    assert "serve returned" in done.stdout


def test_an_actors_node_is_the_host_label_its_id_names() -> None:
    from services.api.routes.jobs import node_of

    assert node_of("actor-10-214-9-2-1a2b3c4d") == "10-214-9-2"
    assert node_of("actor-gpu3-1a2b3c4d") == "gpu3"
    assert node_of("actor-1a2b3c4d") == ""
    assert node_of("actor-custom") == ""  # `zenrl actor --id` names no machine
