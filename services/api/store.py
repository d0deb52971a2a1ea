"""The API's SQLite store: jobs, the episodes of their learning curves and their evaluations.

The only module that reads or writes the database (``tables.py`` opens it: its tables and
their migrations). The API process is its sole writer: one connection shared by the HTTP threads
and the bus bridge's worker, serialised by a lock. WAL mode lets other processes (a notebook,
``sqlite3`` on the command line) read while the API writes. A job's record and the rules of its
states are in ``records.py`` (re-exported here).
"""

from __future__ import annotations

import collections
import json
import threading
import time
from pathlib import Path
from typing import Any

from services.api.records import (
    JOB_STATES,
    TERMINAL_STATES,
    JobRecord,
    finite_or_none,
    job_from_row,
    state_after_status,
)
from services.api.tables import connect
from shared.bus.messages import EpisodeSummary, Evaluation, LearnerStatus

__all__ = ["JOB_STATES", "TERMINAL_STATES", "JobRecord", "Store", "state_after_status"]


class Store:
    """Thread-safe access to the API's SQLite database at ``path`` (created if missing)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = connect(self.path)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def journal_mode(self) -> str:
        with self._lock:
            return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    # -- jobs ------------------------------------------------------------------------------
    def create_job(self, job_id: str, name: str, spec: dict[str, Any]) -> JobRecord:
        now = time.time()
        with self._lock:
            self._db.execute(
                "INSERT INTO jobs (id, name, spec, state, created_at, updated_at)"
                " VALUES (?, ?, ?, 'queued', ?, ?)",
                (job_id, name, json.dumps(spec), now, now),
            )
            job = self._get(job_id)
        assert job is not None  # inserted just now
        return job

    def get_job(self, job_id: str) -> JobRecord | None:
        with self._lock:
            return self._get(job_id)

    def list_jobs(self) -> list[JobRecord]:
        """All jobs, newest first."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM jobs ORDER BY created_at DESC, rowid DESC")
            return [job_from_row(row) for row in rows.fetchall()]

    def active_jobs(self) -> list[JobRecord]:
        """Queued and running jobs, oldest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM jobs WHERE state IN ('queued', 'running') ORDER BY created_at, rowid"
            )
            return [job_from_row(row) for row in rows.fetchall()]

    def request_stop(self, job_id: str) -> JobRecord | None:
        """A queued job stops at once, and so does one whose learner is done (its final
        evaluation is abandoned); a training one is marked until its learner confirms, or until
        the API's stop deadline (``overdue_stops``) ends it."""
        now = time.time()
        with self._lock:
            self._db.execute(
                "UPDATE jobs SET state = 'stopped', message = 'stopped before it started',"
                " updated_at = ? WHERE id = ? AND state = 'queued'",
                (now, job_id),
            )
            self._db.execute(
                "UPDATE jobs SET state = 'stopped', message = 'stopped during the final"
                " evaluation', updated_at = ? WHERE id = ? AND state = 'running'"
                " AND learner_state = 'done'",
                (now, job_id),
            )
            self._db.execute(
                "UPDATE jobs SET message = 'stop requested', updated_at = ?,"
                " stop_requested_at = COALESCE(stop_requested_at, ?)"
                " WHERE id = ? AND state = 'running'",
                (now, now, job_id),
            )
            return self._get(job_id)

    def overdue_stops(self, grace_s: float, now: float | None = None) -> list[JobRecord]:
        """Live jobs whose stop was asked for more than ``grace_s`` seconds ago."""
        cutoff = (time.time() if now is None else now) - grace_s
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM jobs WHERE state IN ('queued', 'running')"
                " AND stop_requested_at IS NOT NULL AND stop_requested_at <= ?",
                (cutoff,),
            )
            return [job_from_row(row) for row in rows.fetchall()]

    def awaiting_final(self) -> list[JobRecord]:
        """Running jobs whose learner is done: their final evaluation is due."""
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM jobs WHERE state = 'running' AND learner_state = 'done'"
            )
            return [job_from_row(row) for row in rows.fetchall()]

    def end_job(self, job_id: str, state: str, message: str) -> JobRecord | None:
        """End a live job as ``state`` with ``message`` (the API's own decision: a spec no
        service can read, a stop the learner never confirmed, a final evaluation that never
        came); a job that has already ended keeps its state."""
        if state not in TERMINAL_STATES:
            raise ValueError(f"{state!r} is not a terminal state")
        with self._lock:
            self._db.execute(
                "UPDATE jobs SET state = ?, message = ?, updated_at = ?"
                " WHERE id = ? AND state IN ('queued', 'running')",
                (state, message, time.time(), job_id),
            )
            return self._get(job_id)

    # -- what the bus reports ----------------------------------------------------------------
    def record_status(self, status: LearnerStatus) -> bool:
        """Apply a learner status report; False if the job is unknown."""
        now = time.time()
        with self._lock:
            job = self._get(status.job_id)
            if job is None:
                return False
            self._db.execute(
                "UPDATE jobs SET state = ?, learner_state = ?, env_steps = ?, episodes = ?,"
                " updates = ?, weights_version = ?, metrics = ?, dropped = ?, message = ?,"
                " updated_at = ?, learner_done_at = COALESCE(learner_done_at, ?) WHERE id = ?",
                (
                    state_after_status(job.state, status.state),
                    status.state,
                    status.env_steps,
                    status.episodes,
                    status.updates,
                    status.weights_version,
                    json.dumps(finite_or_none(status.metrics)),
                    json.dumps(status.dropped),
                    status.message or job.message,
                    now,
                    now if status.state == "done" else None,
                    status.job_id,
                ),
            )
            if status.updates > 0 and status.metrics:
                # One row per update: a status repeated before the next update is not a new one.
                self._db.execute(
                    "INSERT OR IGNORE INTO learner_metrics"
                    " (job_id, updates, env_steps, metrics, received_at) VALUES (?, ?, ?, ?, ?)",
                    (
                        status.job_id,
                        status.updates,
                        status.env_steps,
                        json.dumps(finite_or_none(status.metrics)),
                        now,
                    ),
                )
        # The learner is the counting receiver of every channel its status reports.
        self.record_service_stats(
            status.job_id, status.learner_id, "learner", {"learner": status.dropped}, status.dropped
        )
        return True

    def record_episode(self, episode: EpisodeSummary) -> bool:
        """Append an episode to its job's curve; False if the job is unknown or it is a repeat."""
        now = time.time()
        with self._lock:
            cursor = self._db.execute(
                "INSERT OR IGNORE INTO episodes (job_id, actor_id, run_id, episode_id,"
                " episode_return, length, outcome, success, terminated, policy_version,"
                " cum_env_steps, received_at)"
                " SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ?,"
                " ? + (SELECT COALESCE(MAX(cum_env_steps), 0) FROM episodes WHERE job_id = ?), ?"
                " WHERE EXISTS (SELECT 1 FROM jobs WHERE id = ?)",
                (
                    episode.job_id,
                    episode.actor_id,
                    episode.run_id,
                    episode.episode_id,
                    episode.episode_return,
                    episode.length,
                    episode.outcome,
                    int(episode.success),
                    int(episode.terminated),
                    episode.policy_version,
                    episode.length,
                    episode.job_id,
                    now,
                    episode.job_id,
                ),
            )
            return cursor.rowcount == 1

    def record_evaluation(self, evaluation: Evaluation) -> bool:
        """Store an evaluation; a final one ends the job as done. False if the job is unknown."""
        now = time.time()
        rows = [row.to_map() for row in evaluation.rows]
        summary = {
            "phase": evaluation.phase,
            "weights_version": evaluation.weights_version,
            "env_steps": evaluation.env_steps,
            "rows": rows,
            "matches": [row.to_map() for row in evaluation.matches],
        }
        with self._lock:
            job = self._get(evaluation.job_id)
            if job is None:
                return False
            if evaluation.phase == "final" and job.final_evaluation is not None:
                return True  # the same final twice (live and from an evaluator's log): kept once
            self._db.execute("BEGIN")
            try:
                self._insert_evaluation(evaluation, rows, now)
                if evaluation.phase == "final":
                    state = job.state if job.state in ("failed", "stopped") else "done"
                    self._db.execute(
                        "UPDATE jobs SET state = ?, last_evaluation = ?, final_evaluation = ?,"
                        " updated_at = ? WHERE id = ?",
                        (state, json.dumps(summary), json.dumps(summary), now, job.id),
                    )
                else:
                    self._db.execute(
                        "UPDATE jobs SET last_evaluation = ?, updated_at = ? WHERE id = ?",
                        (json.dumps(summary), now, job.id),
                    )
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")
            return True

    def _insert_evaluation(self, evaluation: Evaluation, rows: list[Any], now: float) -> None:
        self._db.execute(
            "INSERT INTO evaluations (job_id, evaluator_id, phase, weights_version,"
            " env_steps, rows, received_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (
                evaluation.job_id,
                evaluation.evaluator_id,
                evaluation.phase,
                evaluation.weights_version,
                evaluation.env_steps,
                json.dumps(rows),
                now,
            ),
        )

    # -- drop counts and per-service stats ---------------------------------------------------
    def add_api_drops(self, counts: dict[str, dict[str, int]]) -> None:
        """Add the API's own drops, job id -> reason -> count (kept across API restarts)."""
        with self._lock:
            self._db.executemany(
                "INSERT INTO api_drops (job_id, reason, n) VALUES (?, ?, ?)"
                " ON CONFLICT (job_id, reason) DO UPDATE SET n = n + excluded.n",
                [
                    (job, reason, n)
                    for job, by_reason in counts.items()
                    for reason, n in by_reason.items()
                ],
            )

    def api_drops(self, job_id: str) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT reason, n FROM api_drops WHERE job_id = ?", (job_id,))
            return {row["reason"]: row["n"] for row in rows.fetchall()}

    def record_service_stats(
        self,
        job_id: str,
        instance_id: str,
        role: str,
        dropped: dict[str, Any],
        counted: dict[str, int],
        episodes_sent: int = 0,
    ) -> None:
        """One service instance's latest counts on a job. ``counted`` is the part of its drops
        that the job's total takes (the channels that role is the counting receiver of)."""
        with self._lock:
            self._db.execute(
                "INSERT INTO service_stats (job_id, instance_id, role, dropped, counted,"
                " episodes_sent, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT (job_id, instance_id) DO UPDATE SET dropped = excluded.dropped,"
                " counted = excluded.counted, episodes_sent = excluded.episodes_sent,"
                " updated_at = excluded.updated_at",
                (
                    job_id,
                    instance_id,
                    role,
                    json.dumps(dropped),
                    json.dumps(counted),
                    episodes_sent,
                    time.time(),
                ),
            )

    def service_stats(self, job_id: str) -> list[dict[str, Any]]:
        """Every instance that reported on the job, by role and id."""
        with self._lock:
            rows = self._db.execute(
                "SELECT instance_id, role, dropped, counted, episodes_sent, updated_at"
                " FROM service_stats WHERE job_id = ? ORDER BY role, instance_id",
                (job_id,),
            )
            return [
                {
                    **dict(row),
                    "dropped": json.loads(row["dropped"]),
                    "counted": json.loads(row["counted"]),
                }
                for row in rows.fetchall()
            ]

    def dropped_total(self, job_id: str) -> dict[str, int]:
        """The job's drops, each message counted once: the API's own, plus what each service
        instance counted on the channels it is the counting receiver of (every learner run
        of the job, and every evaluator, restarts included: each instance counts from zero)."""
        total = collections.Counter(self.api_drops(job_id))
        for stats in self.service_stats(job_id):
            total.update(stats["counted"])
        return {reason: n for reason, n in sorted(total.items()) if n}

    # -- curves ----------------------------------------------------------------------------
    def episodes(self, job_id: str) -> list[dict[str, Any]]:
        """A job's episodes in the order they arrived, with ``cum_env_steps``."""
        with self._lock:
            rows = self._db.execute(
                "SELECT actor_id, run_id, episode_id, episode_return, length, outcome, success,"
                " terminated, policy_version, cum_env_steps, received_at FROM episodes"
                " WHERE job_id = ? ORDER BY cum_env_steps, rowid",
                (job_id,),
            )
            return [
                {
                    **dict(row),
                    "success": bool(row["success"]),
                    "terminated": bool(row["terminated"]),
                }
                for row in rows.fetchall()
            ]

    def evaluations(self, job_id: str) -> list[dict[str, Any]]:
        """A job's evaluations in the order they arrived, ``rows`` decoded."""
        with self._lock:
            rows = self._db.execute(
                "SELECT evaluator_id, phase, weights_version, env_steps, rows, received_at"
                " FROM evaluations WHERE job_id = ? ORDER BY rowid",
                (job_id,),
            )
            return [{**dict(row), "rows": json.loads(row["rows"])} for row in rows.fetchall()]

    def learner_metrics(self, job_id: str) -> list[dict[str, Any]]:
        """The learner's metrics after each reported update, in update order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT updates, env_steps, metrics, received_at FROM learner_metrics"
                " WHERE job_id = ? ORDER BY updates",
                (job_id,),
            )
            return [{**dict(row), "metrics": json.loads(row["metrics"])} for row in rows]

    def _get(self, job_id: str) -> JobRecord | None:
        row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return job_from_row(row) if row is not None else None
