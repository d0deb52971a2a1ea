"""``zenrl export --tensorboard``: the learner's metrics history in the API, and the event files
written from it and the curve, read back record by record (the TFRecord framing and tensorboardX's
own Event protobuf: an independent reader of what SummaryWriter wrote)."""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import pytest

from services.cli import main
from services.export_tensorboard import write_job
from services.launcher import free_port
from shared.bus import keys
from tests.test_api import Api, episode, evaluation, status
from tests.test_api import api as api  # noqa: F401 - the fixture, used by name

event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")


def _records(path: Path) -> list[Any]:
    """Every Event in a TensorBoard event file: u64 length, u32 crc, data, u32 crc."""
    events, data = [], path.read_bytes()
    offset = 0
    while offset < len(data):
        (length,) = struct.unpack_from("<Q", data, offset)
        start = offset + 12
        event = event_pb2.Event()
        event.ParseFromString(data[start : start + length])
        events.append(event)
        offset = start + length + 4
    return events


def _scalars(run: Path) -> dict[str, list[tuple[int, float, float]]]:
    """tag -> [(step, value, wall time)] over the run's event files."""
    found: dict[str, list[tuple[int, float, float]]] = {}
    for file in sorted(run.glob("events.out.tfevents.*")):
        for event in _records(file):
            for value in event.summary.value:
                if value.HasField("simple_value"):
                    found.setdefault(value.tag, []).append(
                        (event.step, value.simple_value, event.wall_time)
                    )
    return found


def _trained_job(api: Api) -> str:
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "running", 0))
    for seq in range(5):
        api.publish(keys.episodes(job_id, "a1"), episode(job_id, seq, 10.0 + seq, 10 + seq))
    reports = [  # (seq, updates, env_steps, metrics): update 2 is reported twice
        (1, 1, 20, {"losses/value": 4.0, "losses/policy": -0.5}),
        (2, 2, 40, {"losses/value": 2.0, "losses/policy": -0.25}),
        (3, 2, 45, {"losses/value": 2.0, "losses/policy": -0.25}),
        (4, 3, 60, {"losses/value": math.nan, "losses/policy": -0.125}),
    ]
    for seq, updates, env_steps, metrics in reports:
        api.publish(
            keys.status(job_id),
            status(job_id, "running", seq, updates=updates, env_steps=env_steps, metrics=metrics),
        )
    api.publish(keys.evaluations(job_id), evaluation(job_id, "periodic", 0, env_steps=30))
    api.publish(keys.evaluations(job_id), evaluation(job_id, "final", 1, env_steps=60))
    return job_id


def test_the_api_keeps_the_learner_metrics_update_by_update(api: Api) -> None:
    job_id = _trained_job(api)
    points = api.client.get(f"/jobs/{job_id}/metrics").json()
    assert [(p["updates"], p["env_steps"]) for p in points] == [(1, 20), (2, 40), (3, 60)]
    assert points[0]["metrics"] == {"losses/value": 4.0, "losses/policy": -0.5}
    assert points[2]["metrics"]["losses/value"] is None  # NaN: reported, not a number
    assert all(p["wall_time_s"] >= 0 for p in points)
    assert api.client.get("/jobs/nope/metrics").status_code == 404


def test_the_event_files_hold_the_curve_and_the_metrics(api: Api, tmp_path: Path) -> None:
    job_id = _trained_job(api)
    job = api.client.get(f"/jobs/{job_id}").json()
    curve = api.client.get(f"/jobs/{job_id}/curve").json()
    metrics = api.client.get(f"/jobs/{job_id}/metrics").json()
    written = write_job(job, curve, metrics, tmp_path)
    assert written == {"episode": 15, "evaluation": 2, "final": 4, "learner": 5}

    scalars = _scalars(tmp_path / job_id)
    returns = [(step, value) for step, value, _ in scalars["episode/return"]]
    assert returns == [(e["env_steps"], e["episode_return"]) for e in curve["episodes"]]
    lengths = [value for _, value, _ in scalars["episode/length"]]
    assert lengths == [10.0, 11.0, 12.0, 13.0, 14.0]
    assert [(s, v) for s, v, _ in scalars["evaluation/ppo/mean_return"]] == [(30, 450.0)]
    assert [(s, v) for s, v, _ in scalars["final/random/mean_return"]] == [(60, 22.0)]
    assert [(s, v) for s, v, _ in scalars["learner/losses/value"]] == [(20, 4.0), (40, 2.0)]
    assert [(s, v) for s, v, _ in scalars["learner/losses/policy"]] == [
        (20, -0.5),
        (40, -0.25),
        (60, -0.125),
    ]
    walls = [wall for _, _, wall in scalars["episode/return"]]
    assert walls == sorted(walls) and walls[0] > 1e9  # seconds since the epoch, in order


def test_export_without_an_api_says_where_it_looked(capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{free_port()}"
    with pytest.raises(SystemExit) as stopped:
        main(["export", "--tensorboard", "some-job", "out", "--api", url])
    assert f"no API at {url}" in str(stopped.value)


def test_wall_time_counts_from_the_first_result_even_a_learner_update(api: Api) -> None:
    # The learner's first update reaches the API before any episode: the wall time of every
    # series counts from it, so none is negative and the metrics start at 0.
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "running", 0, updates=1, metrics={"a": 1.0}))
    api.publish(keys.episodes(job_id, "a1"), episode(job_id, 0))
    metrics = api.client.get(f"/jobs/{job_id}/metrics").json()
    curve = api.client.get(f"/jobs/{job_id}/curve").json()
    assert metrics[0]["wall_time_s"] == 0.0
    assert curve["episodes"][0]["wall_time_s"] >= 0.0
