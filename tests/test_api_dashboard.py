"""The API routes behind the dashboard's comparison and job views, over the in-memory bus: wall
time on curve points, a job's actors table, its policy file, and several jobs' curves with their
mean and bootstrap band. The store's clock is a fake one, so every time and rate is exact."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

import services.api.store as store_module
from services.api.app import create_app
from services.api.policies import policy_file
from services.api.routes.actors import steps_per_s
from services.api.store import Store
from services.common.settings import Settings
from services.learner.checkpoints import CheckpointDir
from shared.bus import keys
from shared.bus.memory import InMemoryBus
from shared.bus.messages import ServiceStats, Weights, decode_message
from tests.test_api import AUTH, TOKEN, Api, check_algorithm, episode, evaluation, experiment

START = 1_000_000.0


class Clock:
    """Stands in for the ``time`` module in the store: every record is stamped ``now``."""

    def __init__(self) -> None:
        self.now = START

    def time(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    fake = Clock()
    monkeypatch.setattr(store_module, "time", fake)
    return fake


@pytest.fixture
def api(tmp_path: Path, clock: Clock) -> Iterator[Api]:
    bus = InMemoryBus()
    bus.subscribe(keys.control("*"), lambda key, data: None)
    settings = Settings(api_token=TOKEN, var_dir=str(tmp_path))
    store = Store(settings.store_path)
    app = create_app(settings, bus, store, algorithm_check=check_algorithm)
    with TestClient(app) as client:
        yield Api(client, bus, app.state.bridge, [])
    store.close()


def send_episode(api: Api, job_id: str, actor_id: str, seq: int, ret: float, length: int) -> None:
    summary = episode(job_id, seq, ret, length, actor_id)
    api.publish(keys.episodes(job_id, actor_id), summary)


def get(api: Api, url: str, expected: int = 200, **params: Any) -> Any:
    response = api.client.get(url, params=params)
    assert response.status_code == expected, response.text
    return response.json()


# -- wall time ------------------------------------------------------------------------------------
def test_curve_points_carry_the_seconds_since_the_first_result(api: Api, clock: Clock) -> None:
    job_id = api.submit()["id"]
    clock.now = START + 2.5  # however long it waited in the queue, it starts at 0
    send_episode(api, job_id, "a1", 0, 10.0, 10)
    clock.now = START + 4.0
    send_episode(api, job_id, "a1", 1, 12.0, 12)
    api.publish(keys.evaluations(job_id), evaluation(job_id, "periodic", 0, env_steps=22))
    curve = get(api, f"/jobs/{job_id}/curve")
    assert [(p["env_steps"], p["wall_time_s"]) for p in curve["episodes"]] == [(10, 0.0), (22, 1.5)]
    assert [p["wall_time_s"] for p in curve["evaluations"]] == [1.5]


# -- actors ---------------------------------------------------------------------------------------
def test_the_actors_table_has_each_actors_host_rate_and_last_report(api: Api, clock: Clock) -> None:
    job_id = api.submit()["id"]
    working = "actor-gpu3-1a2b3c4d"
    token = api.bus.declare_alive(keys.job_member(job_id, "actor", working))
    for seq, at in enumerate((10.0, 11.0, 12.0)):
        clock.now = START + at
        send_episode(api, job_id, working, seq, 20.0, 20 + seq)
    clock.now = START + 13.0  # counts from an actor that left before sending an episode
    left = "actor-lab-0badcafe"
    left_token = api.bus.declare_alive(keys.job_member(job_id, "actor", left))
    api.publish(keys.stats(job_id, "actor", left), ServiceStats(job_id, "actor", left, 0, {}))
    left_token.close()
    late = api.bus.declare_alive(keys.job_member(job_id, "actor", "actor-custom"))

    rows = get(api, f"/jobs/{job_id}/actors")
    assert [row["actor_id"] for row in rows] == ["actor-custom", working, left]
    custom, busy, gone = rows
    # The last two episodes' 21 + 22 steps over the 2 s since the first one arrived.
    assert busy == {
        "actor_id": working,
        "node": "gpu3",
        "alive": True,
        "episodes": 3,
        "env_steps": 63,
        "steps_per_s": 21.5,
        "last_seen": "1970-01-12T13:46:52Z",  # START + 12 s
    }
    assert (gone["node"], gone["alive"], gone["episodes"], gone["steps_per_s"]) == (
        "lab",
        False,
        0,
        None,
    )
    assert gone["last_seen"] == "1970-01-12T13:46:53Z"
    assert (custom["node"], custom["alive"], custom["last_seen"]) == ("", True, None)
    token.close()
    late.close()
    assert not any(row["alive"] for row in get(api, f"/jobs/{job_id}/actors"))
    assert get(api, "/jobs/nope/actors", 404) == {"detail": "no job 'nope'"}


def test_steps_per_s_is_over_the_last_window_and_at_least_two_episodes() -> None:
    assert steps_per_s([], 30.0) is None
    assert steps_per_s([(5.0, 100)], 30.0) is None
    assert steps_per_s([(5.0, 100), (5.0, 100)], 30.0) is None  # arrived together
    # In any order. The 45 s before the last (100 s) hold 60, 70 and 100 s: the steps of the
    # last two over the 40 s since the first.
    received = [(0.0, 1), (40.0, 2), (70.0, 3), (100.0, 4), (60.0, 9)]
    assert steps_per_s(received, 45.0) == pytest.approx((3 + 4) / 40.0)
    assert steps_per_s([(0.0, 1), (100.0, 4)], 30.0) == pytest.approx(4 / 100.0)


# -- the policy file ------------------------------------------------------------------------------
def weights(job_id: str, version: int) -> Weights:
    params = {"w": np.arange(4, dtype=np.float32) * version}
    return Weights(job_id, "learner-1", version, version, params, {"family": "test"})


def test_the_policy_file_is_the_final_one_else_the_newest_checkpoint(
    api: Api, tmp_path: Path
) -> None:
    job_id = api.submit()["id"]
    missing = get(api, f"/jobs/{job_id}/policy", 404)["detail"]
    assert missing.startswith(f"job '{job_id}' has no policy file yet")
    assert api.job(job_id)["policy_file"] is None

    checkpoints = CheckpointDir(tmp_path / "checkpoints", job_id)  # as the learner writes them
    for version in (9, 12):  # 12 is newer, though "policy-v12" < "policy-v9" as text
        (checkpoints.path / f"policy-v{version}.msgpack").write_bytes(b"")
    checkpoints.write_policy(weights(job_id, 100))
    (checkpoints.path / "policy-v00000200.msgpack.tmp").write_bytes(b"half written")
    response = api.client.get(f"/jobs/{job_id}/policy")
    assert response.status_code == 200
    assert decode_message(response.content, Weights).version == 100
    assert response.headers["content-type"] == "application/octet-stream"
    disposition = response.headers["content-disposition"]
    assert f'filename="{job_id}-policy-v00000100.msgpack"' in disposition
    assert api.job(job_id)["policy_file"] == {
        "name": "policy-v00000100.msgpack",
        "final": False,
        "size_bytes": len(response.content),
    }

    final = checkpoints.write_policy(weights(job_id, 101), final=True)
    response = api.client.get(f"/jobs/{job_id}/policy")
    assert response.content == final.read_bytes()
    assert decode_message(response.content, Weights).version == 101
    assert [job["policy_file"]["final"] for job in get(api, "/jobs")] == [True]
    assert get(api, "/jobs/nope/policy", 404) == {"detail": "no job 'nope'"}


def test_a_policy_file_is_looked_for_only_inside_the_checkpoint_root(tmp_path: Path) -> None:
    root = tmp_path / "checkpoints"
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "policy-final.msgpack").write_bytes(b"secret")
    assert policy_file(root, "../elsewhere") is None
    assert policy_file(root, "never-ran") is None


# -- several jobs ---------------------------------------------------------------------------------
def test_the_aggregate_of_two_jobs_is_their_mean_with_a_bootstrap_band(
    api: Api, clock: Clock
) -> None:
    first, second = api.submit()["id"], api.submit(seed=2)["id"]
    for seq, (ret, length) in enumerate([(10.0, 10), (30.0, 10), (50.0, 10)]):
        clock.now = START + 1.0 + seq
        send_episode(api, first, "a1", seq, ret, length)
    for seq, (ret, length) in enumerate([(20.0, 15), (40.0, 15)]):
        clock.now = START + 2.0 + seq
        send_episode(api, second, "a2", seq, ret, length)

    url = "/curves/aggregate"
    result = get(api, url, job=[first, second, first], points=3, window=1)
    # Both cover env steps 15 to 30: first has 10, 30, 50 at 10, 20, 30; second 20, 40 at 15, 30
    assert (result["x_axis"], result["window"], result["resamples"]) == ("env_steps", 1, 1000)
    assert result["x"] == [15.0, 22.5, 30.0]
    assert result["runs"] == [
        {"job_id": first, "values": [10.0, 30.0, 50.0]},
        {"job_id": second, "values": [20.0, 20.0, 40.0]},
    ]
    assert result["mean"] == [15.0, 25.0, 45.0]
    # Two runs: the band is the two runs (tests/test_curves.py works it out).
    assert result["ci95_low"] == [10.0, 20.0, 40.0]
    assert result["ci95_high"] == [20.0, 30.0, 50.0]
    assert get(api, url, job=[first, second], points=3, window=1) == result  # the same band

    wall = get(api, url, job=[first, second], x="wall_time_s", points=2, window=2)
    # first's episodes came at 1, 2, 3 s, second's at 2, 3 s: each from its own first, 0 s
    assert wall["x"] == [0.0, 1.0]
    assert [run["values"] for run in wall["runs"]] == [[10.0, 20.0], [20.0, 30.0]]
    assert wall["mean"] == [15.0, 25.0]

    third = api.submit(seed=3)["id"]  # no episodes yet: no x that every job covers
    empty = get(api, url, job=[first, third])
    assert empty["x"] == empty["mean"] == empty["ci95_low"] == [] and len(empty["runs"]) == 2


@pytest.mark.parametrize(
    ("params", "status", "detail"),
    [
        ({}, 422, "query.job: Field required"),
        ({"job": ["nope"]}, 404, "no job 'nope'"),
        ({"job": [f"j{i}" for i in range(33)]}, 422, "query.job: List should have at most 32"),
        ({"job": ["nope"], "x": "episodes"}, 422, "query.x: Input should be 'env_steps' or"),
        ({"job": ["nope"], "points": 1}, 422, "query.points: Input should be greater than"),
        ({"job": ["nope"], "window": "a"}, 422, "query.window: Input should be a valid integer"),
    ],
)
def test_bad_aggregate_queries_name_the_problem(
    api: Api, params: dict[str, Any], status: int, detail: str
) -> None:
    assert get(api, "/curves/aggregate", status, **params)["detail"].startswith(detail)


def test_the_curve_and_submit_routes_still_work_with_the_file_lookup(api: Api) -> None:
    """A job whose checkpoint directory is missing altogether (the learner never ran here)."""
    created = api.client.post("/jobs", json={"experiment": experiment()}, headers=AUTH).json()
    assert created["policy_file"] is None
    assert get(api, f"/jobs/{created['id']}/curve") == {"episodes": [], "evaluations": []}
