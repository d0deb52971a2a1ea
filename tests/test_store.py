"""The API's SQLite store: WAL mode, episode dedupe, job states, surviving a reopen."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.api.store import Store, state_after_status
from shared.bus.messages import EpisodeSummary, Evaluation, EvaluationRow, LearnerStatus

SPEC = {"name": "exp", "task": "cartpole", "budget": {"env_steps": 1000}}


def episode(job_id: str, episode_id: int, length: int = 10, run_id: str = "r1") -> EpisodeSummary:
    return EpisodeSummary(
        job_id=job_id,
        actor_id="a1",
        run_id=run_id,
        seq=episode_id,
        episode_id=episode_id,
        episode_return=float(length),
        length=length,
        outcome="timeout",
        success=False,
        terminated=False,
        policy_version=1,
        env_steps=0,
    )


def status(job_id: str, state: str, **changes: object) -> LearnerStatus:
    fields: dict[str, object] = dict(
        job_id=job_id,
        learner_id="l1",
        seq=0,
        state=state,
        env_steps=100,
        episodes=5,
        updates=2,
        weights_version=3,
        dropped={},
        metrics={"losses/value": 0.5},
        message="",
    )
    fields.update(changes)
    return LearnerStatus(**fields)  # type: ignore[arg-type]


def evaluation(job_id: str, phase: str) -> Evaluation:
    row = EvaluationRow("ppo", 10, 200.0, 5.0, 200.0, 1.0, {"timeout": 10})
    return Evaluation(job_id, "e1", 0, phase, 3, 100, (row,))


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    store = Store(tmp_path / "sub" / "zenrl.db")
    yield store
    store.close()


def test_wal_mode_is_on(store: Store) -> None:
    assert store.journal_mode() == "wal"
    # WAL is a property of the file: another connection sees it too.
    other = sqlite3.connect(store.path)
    try:
        assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        other.close()


def test_episodes_are_deduplicated_and_summed(store: Store) -> None:
    store.create_job("j1", "exp", SPEC)
    assert store.record_episode(episode("j1", 0, length=10))
    assert not store.record_episode(episode("j1", 0, length=10))  # a repeat
    assert store.record_episode(episode("j1", 1, length=25))
    assert store.record_episode(episode("j1", 0, length=5, run_id="r2"))  # another actor run
    curve = store.episodes("j1")
    assert [e["cum_env_steps"] for e in curve] == [10, 35, 40]
    assert curve[0]["success"] is False


def test_unknown_job_is_not_recorded(store: Store) -> None:
    assert not store.record_episode(episode("nope", 0))
    assert not store.record_status(status("nope", "running"))
    assert not store.record_evaluation(evaluation("nope", "final"))
    assert store.episodes("nope") == []


def test_job_states(store: Store) -> None:
    store.create_job("j1", "exp", SPEC)
    assert store.get_job("j1").state == "queued"
    store.record_status(status("j1", "starting"))
    assert store.get_job("j1").phase == "starting"
    store.record_status(status("j1", "running"))
    job = store.get_job("j1")
    assert (job.state, job.phase, job.env_steps, job.weights_version) == (
        "running",
        "training",
        100,
        3,
    )
    store.record_evaluation(evaluation("j1", "periodic"))
    assert store.get_job("j1").last_evaluation["phase"] == "periodic"
    store.record_status(status("j1", "done"))
    assert (store.get_job("j1").state, store.get_job("j1").phase) == ("running", "final_evaluation")
    store.record_evaluation(evaluation("j1", "final"))
    job = store.get_job("j1")
    assert job.state == "done" and job.phase is None
    assert job.final_evaluation["rows"][0]["mean_return"] == 200.0
    store.record_status(status("j1", "running"))  # a late report does not revive it
    assert store.get_job("j1").state == "done"
    assert [e["phase"] for e in store.evaluations("j1")] == ["periodic", "final"]


def test_state_machine_table() -> None:
    assert state_after_status("queued", "starting") == "queued"
    assert state_after_status("queued", "done") == "running"
    assert state_after_status("running", "failed") == "failed"
    assert state_after_status("running", "stopped") == "stopped"
    for terminal in ("done", "failed", "stopped"):
        assert state_after_status(terminal, "running") == terminal


def test_failure_message_kept_and_final_evaluation_does_not_revive(store: Store) -> None:
    store.create_job("j1", "exp", SPEC)
    store.record_status(status("j1", "failed", message="loss is NaN"))
    store.record_evaluation(evaluation("j1", "final"))
    job = store.get_job("j1")
    assert (job.state, job.message) == ("failed", "loss is NaN")


def test_request_stop(store: Store) -> None:
    store.create_job("j1", "exp", SPEC)
    store.create_job("j2", "exp", SPEC)
    store.record_status(status("j2", "running"))
    assert store.request_stop("j1").state == "stopped"  # queued: at once
    job = store.request_stop("j2")
    assert (job.state, job.message) == ("running", "stop requested")
    assert store.request_stop("nope") is None
    assert [job.id for job in store.active_jobs()] == ["j2"]
    store.record_status(status("j2", "stopped", message="stopped by control"))
    assert store.get_job("j2").message == "stopped by control"


def test_non_finite_metrics_become_null(store: Store) -> None:
    store.create_job("j1", "exp", SPEC)
    store.record_status(status("j1", "running", metrics={"losses/value": float("nan")}))
    assert store.get_job("j1").metrics == {"losses/value": None}


def test_reopening_keeps_jobs(tmp_path: Path) -> None:
    path = tmp_path / "zenrl.db"
    first = Store(path)
    first.create_job("j1", "exp", SPEC)
    first.create_job("j2", "exp", SPEC)
    first.record_status(status("j1", "running"))
    first.record_episode(episode("j1", 0))
    first.close()
    second = Store(path)
    try:
        assert [job.id for job in second.list_jobs()] == ["j2", "j1"]  # newest first
        assert [job.id for job in second.active_jobs()] == ["j1", "j2"]  # oldest first
        assert second.get_job("j1").state == "running"
        assert second.get_job("j1").spec == SPEC
        assert len(second.episodes("j1")) == 1
        assert not second.record_episode(episode("j1", 0))  # dedupe survives too
    finally:
        second.close()


def test_concurrent_writers(store: Store) -> None:
    store.create_job("j1", "exp", SPEC)

    def write(run_id: str) -> None:
        for i in range(100):
            store.record_episode(episode("j1", i, length=3, run_id=run_id))

    threads = [threading.Thread(target=write, args=(f"r{n}",)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    curve = store.episodes("j1")
    assert len(curve) == 400
    assert [e["cum_env_steps"] for e in curve] == list(range(3, 1201, 3))
