"""The job the ingest bench feeds (:mod:`bench.ingest`): a real ``JobLearner`` on the CartPole PPO
experiment whose learner only counts rows, the batches the publishers send, and the learner's
ingest cost alone, without a bus."""

from __future__ import annotations

import shutil
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from shared.algorithms.base import LearnerSpec
from shared.bus import keys

ROOT = Path(__file__).resolve().parents[1]
JOB_ID = "bench-ingest"
OBS_DIM = 4  # CartPole's: the job's batch check refuses any other shape


class CountingAlgorithm:
    """A stand-in for the job's learner: on-policy like PPO (it needs ``logp``), it only counts
    what it is given."""

    spec = LearnerSpec(name="counting", on_policy=True, extras=("logp",))

    def __init__(self) -> None:
        self.rows = 0
        self.batches = 0

    def observe(self, batch: Any) -> int:
        n = len(batch)
        self.rows += n
        self.batches += 1
        return n

    def ready(self) -> bool:
        return False

    def update(self) -> dict[str, float]:
        raise AssertionError("the counting learner is never ready")

    def variables(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return {}, {"family": "counting"}

    def delta(self) -> None:
        return None

    def save(self) -> dict[str, Any]:
        return {}

    def restore(self, state: Any) -> None:
        pass


def make_batch_arrays(rows: int, seed: int) -> dict[str, Any]:
    """Finite columns of ``rows`` CartPole-shaped float32 transitions, like an actor's batch."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((rows, OBS_DIM)).astype(np.float32)
    step_index = np.arange(rows, dtype=np.int64) % 200
    return {
        "obs": obs,
        "action": rng.integers(0, 2, rows).astype(np.int64),
        "reward": np.ones(rows, np.float32),
        "next_obs": np.roll(obs, -1, axis=0),
        "terminated": step_index == 199,
        "truncated": np.zeros(rows, np.bool_),
        "episode_id": np.arange(rows, dtype=np.int64) // 200,
        "step_index": step_index,
        "policy_version": np.zeros(rows, np.int64),  # the learner's version 0: none is stale
        "extras": {"logp": np.full(rows, -0.69, np.float32)},
    }


def encoded_batch(actor_id: str, run_id: str, seq: int, arrays: dict[str, Any]) -> bytes:
    from shared.bus.messages import TransitionBatch, encode_message

    return encode_message(
        TransitionBatch(job_id=JOB_ID, actor_id=actor_id, run_id=run_id, seq=seq, **arrays)
    )


def make_job_learner(bus: Any, checkpoint_root: Path) -> Any:
    """A real ``JobLearner`` on the CartPole PPO experiment, with a counting algorithm."""
    from services.learner.service import JobLearner, LearnerOptions
    from shared.bus.messages import JobSpec

    with open(ROOT / "experiments" / "cartpole" / "ppo.toml", "rb") as handle:
        experiment = tomllib.load(handle)
    options = LearnerOptions(learner_id="bench-learner", checkpoint_root=checkpoint_root)
    spec = JobSpec(job_id=JOB_ID, experiment=experiment)
    return JobLearner(bus, options, spec, build=lambda experiment, obs, act: CountingAlgorithm())


def ingest_cpu_cost(rows: int = 1000, messages: int = 2000) -> dict[str, float]:
    """``JobLearner.ingest`` alone, one thread, no bus: microseconds per batch (a ceiling)."""
    checkpoint_root = Path(tempfile.mkdtemp(prefix="zenrl-bench-ingest-"))
    try:
        learner = make_job_learner(None, checkpoint_root)
        arrays = make_batch_arrays(rows, seed=0)
        payloads = [encoded_batch("actor-0", "run0", seq, arrays) for seq in range(messages)]
        key = keys.transitions(JOB_ID, "actor-0")
        started = time.perf_counter()
        for payload in payloads:
            learner.ingest(key, payload)
        seconds = time.perf_counter() - started
        assert learner.algorithm.rows == rows * messages, "the learner refused bench batches"
        encode_started = time.perf_counter()
        for seq in range(messages):
            encoded_batch("actor-0", "run0", seq, arrays)
        encode_seconds = time.perf_counter() - encode_started
    finally:
        shutil.rmtree(checkpoint_root, ignore_errors=True)
    return {
        "ingest_us_per_batch": seconds / messages * 1e6,
        "ingest_rows_per_s_ceiling": rows * messages / seconds,
        "encode_us_per_batch": encode_seconds / messages * 1e6,
    }
