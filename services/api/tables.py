"""The API database's tables, and opening a database file with them (migrating an older one).

The schema is created if missing; columns added after the first release are added with
ALTER TABLE to a database made before them, so an API upgrade keeps its jobs.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    learner_state TEXT NOT NULL DEFAULT '',
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    env_steps INTEGER NOT NULL DEFAULT 0,
    episodes INTEGER NOT NULL DEFAULT 0,
    updates INTEGER NOT NULL DEFAULT 0,
    weights_version INTEGER NOT NULL DEFAULT 0,
    metrics TEXT NOT NULL DEFAULT '{}',
    dropped TEXT NOT NULL DEFAULT '{}',
    message TEXT NOT NULL DEFAULT '',
    last_evaluation TEXT,
    final_evaluation TEXT
);
CREATE TABLE IF NOT EXISTS episodes (
    job_id TEXT NOT NULL REFERENCES jobs (id),
    actor_id TEXT NOT NULL,
    run_id TEXT NOT NULL,
    episode_id INTEGER NOT NULL,
    episode_return REAL NOT NULL,
    length INTEGER NOT NULL,
    outcome TEXT NOT NULL,
    success INTEGER NOT NULL,
    terminated INTEGER NOT NULL,
    policy_version INTEGER NOT NULL,
    cum_env_steps INTEGER NOT NULL,
    received_at REAL NOT NULL,
    PRIMARY KEY (job_id, run_id, episode_id)
);
CREATE INDEX IF NOT EXISTS episodes_by_steps ON episodes (job_id, cum_env_steps);
CREATE TABLE IF NOT EXISTS evaluations (
    job_id TEXT NOT NULL REFERENCES jobs (id),
    evaluator_id TEXT NOT NULL,
    phase TEXT NOT NULL,
    weights_version INTEGER NOT NULL,
    env_steps INTEGER NOT NULL,
    rows TEXT NOT NULL,
    received_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS evaluations_by_job ON evaluations (job_id);
-- The learner's metrics after each update it reported (its status carries the latest only).
CREATE TABLE IF NOT EXISTS learner_metrics (
    job_id TEXT NOT NULL REFERENCES jobs (id),
    updates INTEGER NOT NULL,
    env_steps INTEGER NOT NULL,
    metrics TEXT NOT NULL,
    received_at REAL NOT NULL,
    PRIMARY KEY (job_id, updates)
);
CREATE TABLE IF NOT EXISTS api_drops (
    job_id TEXT NOT NULL,
    reason TEXT NOT NULL,
    n INTEGER NOT NULL,
    PRIMARY KEY (job_id, reason)
);
CREATE TABLE IF NOT EXISTS service_stats (
    job_id TEXT NOT NULL,
    instance_id TEXT NOT NULL,
    role TEXT NOT NULL,
    dropped TEXT NOT NULL,
    counted TEXT NOT NULL,
    episodes_sent INTEGER NOT NULL,
    updated_at REAL NOT NULL,
    PRIMARY KEY (job_id, instance_id)
);
"""
# Columns added after the first release: ALTER TABLE for databases made before them.
ADDED_COLUMNS = {
    "jobs": (
        ("stop_requested_at", "REAL"),  # when POST /stop came (the stop deadline runs from it)
        ("learner_done_at", "REAL"),  # when the learner first said done (final evaluation due)
    ),
}


def connect(path: Path) -> sqlite3.Connection:
    """Open (or create) the database at ``path``, its tables up to date; one connection for
    every thread (the caller serialises its use), in autocommit mode."""
    db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
    db.row_factory = sqlite3.Row
    db.execute("PRAGMA journal_mode=WAL")
    # In WAL mode NORMAL survives a process crash; only an OS crash can lose the last commits.
    db.execute("PRAGMA synchronous=NORMAL")
    db.execute("PRAGMA busy_timeout=5000")
    db.executescript(SCHEMA)
    for table, columns in ADDED_COLUMNS.items():
        have = {row["name"] for row in db.execute(f"PRAGMA table_info({table})")}
        for name, sql_type in columns:
            if name not in have:
                db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {sql_type}")
    return db
