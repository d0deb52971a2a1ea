"""One job's learner: the algorithm behind the bus.

It ingests experience (one batch check, episodes assembled for a learner that takes them:
:class:`shared.algorithms.feed.LearnerFeed`), updates when the algorithm is ready, publishes
each weights version (and serves the latest on a queryable for late joiners), checkpoints and
reports status, until the budget is spent, a periodic evaluation reaches the stop target, or a
stop comes; restarted on a job, it resumes from its checkpoint.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from services.common.jobs import DropCounter, MemberCheck
from services.learner.checkpoints import CheckpointDir
from shared.algorithms.base import Learner
from shared.algorithms.feed import LearnerFeed
from shared.algorithms.policy_lag import LagHistogram, split_by_lag
from shared.algorithms.registry import build_algorithm
from shared.bus import keys, qos
from shared.bus.codec import DecodeError
from shared.bus.frame import Layout
from shared.bus.inbox import Inbox, SequenceTracker
from shared.bus.interface import Bus, BusTimeout
from shared.bus.messages import (
    Control,
    Evaluation,
    JobSpec,
    LearnerStatus,
    TransitionBatch,
    Weights,
    WeightsDelta,
    decode_message,
    decode_transitions,
    encode_message,
    transition_layouts,
)
from shared.experience import select_rows
from shared.experiment import Experiment, parse_experiment
from shared.policies.loading import TASK_ARGS_META
from shared.tasks import get_task

log = logging.getLogger(__name__)

# Builds a job's learner from its experiment and spaces (the registry's; bench passes its own).
Build = Callable[[Experiment, gym.Space, gym.Space], Learner]

# The channels whose drops the learner's status reports: it is their only receiver. Bad
# evaluations reach the API too, which counts them, so one message is never counted twice.
OWNED_CHANNELS = ("transitions", "control")


@dataclass(frozen=True)
class LearnerOptions:
    learner_id: str
    checkpoint_root: Path
    status_period_s: float = 1.0
    inbox_capacity: int = 1024  # transition batches waiting to be ingested
    # After training: keep serving the final weights until the final evaluation comes or the
    # job ends (a stop; the API ends a job whose evaluation never comes). Long, so that an
    # evaluator restarted meanwhile can still take the job over; bounded all the same.
    linger_s: float = 1800.0
    idle_poll_s: float = 1.0
    weights_ring: int = 64  # recent versions kept, so the evaluated version can be final


class JobLearner:
    """One algorithm learning one job."""

    def __init__(
        self, bus: Bus, options: LearnerOptions, spec: JobSpec, build: Build = build_algorithm
    ) -> None:
        self.bus, self.options, self.job_id = bus, options, spec.job_id
        self.experiment: Experiment = parse_experiment(spec.experiment)
        task = get_task(self.experiment.task)
        env = task.make_env(**self.experiment.task_args)
        self.algorithm = build(self.experiment, env.observation_space, env.action_space)
        self.spec = self.algorithm.spec
        # One check per batch, bound to the job's spaces, and the episodes for a learner that
        # takes them whole: the algorithm's observe keeps only its own logic.
        self.feed = LearnerFeed(self.algorithm, env.observation_space, env.action_space)
        env.close()
        self.checkpoints = CheckpointDir(options.checkpoint_root, self.job_id)
        self.drops = DropCounter()
        self.sequences = SequenceTracker()
        self.transition_layouts = transition_layouts()  # frame layouts checked once each
        # The layouts that passed the job's schema too (by id, the layout kept with its id so
        # that the id cannot be reused), at most as many as the cache holds.
        self.job_layouts: collections.OrderedDict[int, Layout] = collections.OrderedDict()
        self.env_steps = self.episodes = self.updates = 0
        self.version = 0
        self.metrics: dict[str, float] = {}
        self.started = time.monotonic()
        self.elapsed_before = 0.0  # wall time of earlier learner runs on this job
        self.status_seq = self.weights_seq = 0
        self.run_ids: dict[str, str] = {}  # actor id -> run id seen last
        self.recent: collections.OrderedDict[int, Weights] = collections.OrderedDict()
        self.stop_reason = ""
        self.final_version: int | None = None
        self.final_evaluated = False  # the evaluator's final match for this job has arrived
        self.pushed_version: int | None = None  # last version pushed (a delta's base)
        self.lags = LagHistogram()  # an asynchronous learner's row lags (spec.max_policy_lag)
        self.time_split = {"ingest": 0.0, "update": 0.0, "publish": 0.0}  # this run's seconds
        self._restore()
        self.data = Inbox(options.inbox_capacity)
        self.side = Inbox(256)  # control and evaluations: never behind bulk data
        self._is_evaluator = MemberCheck(bus, self.job_id, "evaluator")

    # -- checkpoints ------------------------------------------------------------------------
    def _restore(self) -> None:
        state = self.checkpoints.load_latest_state()
        if state is None:
            return
        self.algorithm.restore(state["algorithm"])
        self.env_steps, self.episodes = state["env_steps"], state["episodes"]
        self.updates = state["updates"]
        self.elapsed_before = state.get("elapsed_s", 0.0)
        # Keep counting up past every version published before the restart.
        self.version = max(state["version"], self.checkpoints.last_version()) + 1
        log.info(
            "job %s: resumed at %d updates, %d env steps, weights version %d",
            self.job_id,
            self.updates,
            self.env_steps,
            self.version,
        )

    def _checkpoint(self) -> None:
        state = {
            "algorithm": self.algorithm.save(),
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "updates": self.updates,
            "version": self.version,
            "elapsed_s": self._elapsed(),
        }
        self.checkpoints.save_state(state, self.updates)
        self.checkpoints.write_policy(self.recent[self.version])

    def _elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self.started

    # -- publishing -------------------------------------------------------------------------
    def _make_weights(self) -> Weights:
        params, meta = self.algorithm.variables()
        meta = dict(meta, updates=self.updates, env_steps=self.env_steps)
        # What the job's own evaluations play on, so that `zenrl eval --policy checkpoint:FILE`
        # does too without the user retyping the experiment's task args.
        meta[TASK_ARGS_META] = self.experiment.evaluation_task_args
        # How much the actors play per version, as the learner's spec declares it.
        meta.update(self.spec.pacing_meta())
        weights = Weights(
            job_id=self.job_id,
            learner_id=self.options.learner_id,
            seq=self.weights_seq,
            version=self.version,
            params=params,
            meta=meta,
        )
        self.weights_seq += 1
        return weights

    def _publish_weights(self) -> None:
        weights = self._make_weights()
        self.recent[weights.version] = weights
        while len(self.recent) > self.options.weights_ring:
            self.recent.popitem(last=False)
        self.latest_payload = encode_message(weights)  # the queryable always serves it whole
        self.checkpoints.record_version(self.version)
        self.weights_pub.put(self._push_payload(weights))

    def _push_payload(self, weights: Weights) -> bytes:
        """Whole weights, or for a learner whose spec has ``deltas`` (a large table) only the
        rows that changed since the version pushed before; the first push is always whole."""
        if not self.spec.deltas:
            return self.latest_payload
        delta_params = self.algorithm.delta()
        base, self.pushed_version = self.pushed_version, weights.version
        if base is None or delta_params is None:
            return self.latest_payload
        delta = WeightsDelta(
            job_id=weights.job_id,
            learner_id=weights.learner_id,
            seq=weights.seq,
            version=weights.version,
            base_version=base,
            params=delta_params,
            meta=weights.meta,
        )
        return encode_message(delta)

    def _publish_status(self, state: str, message: str = "") -> None:
        # Only the channels the learner owns the count of: the API counts bad evaluations itself.
        dropped = self.drops.as_dict(OWNED_CHANNELS)
        if self.sequences.gaps:
            dropped["gap"] = self.sequences.gaps
        if self.sequences.duplicates:
            dropped["duplicate"] = self.sequences.duplicates
        metrics = dict(self.metrics)
        metrics.update(self.lags.metrics())
        metrics["time/elapsed_s"] = self._elapsed()
        # Where this run's time went: decoding and feeding batches, the algorithm's updates,
        # publishing (weights, checkpoints, status); the rest is waiting for data and the loop.
        metrics.update({f"time/{name}_s": seconds for name, seconds in self.time_split.items()})
        if self.final_version is not None:
            metrics["final/weights_version"] = float(self.final_version)
        status = LearnerStatus(
            job_id=self.job_id,
            learner_id=self.options.learner_id,
            seq=self.status_seq,
            state=state,
            env_steps=self.env_steps,
            episodes=self.episodes,
            updates=self.updates,
            weights_version=self.version,
            dropped=dropped,
            metrics=metrics,
            message=message,
        )
        self.status_seq += 1
        self.status_pub.put(encode_message(status))
        self.last_status_at = time.monotonic()

    # -- ingesting --------------------------------------------------------------------------
    def ingest(self, key: str, payload: bytes) -> None:
        """Take one transition batch off the bus: decode, vet the sender, count, feed."""
        started = time.perf_counter()
        try:
            self._ingest(key, payload)
        finally:
            self.time_split["ingest"] += time.perf_counter() - started

    def _ingest(self, key: str, payload: bytes) -> None:
        channel = "transitions"
        try:
            batch, layout = decode_transitions(payload, self.transition_layouts)
        except DecodeError as exc:
            self.drops.add(exc.reason, channel=channel, detail=str(exc))
            self._skip_sequence(key, exc)
            return
        if batch.job_id != self.job_id:
            self.drops.add("foreign", channel=channel)
            return
        if key.rsplit("/", 1)[-1] != batch.actor_id:
            # The router vouches for the key (one identity per actor host); the payload must
            # name the same actor, or one host could feed batches as another's.
            self.drops.add("sender", channel=channel)
            return
        stream = f"{batch.actor_id}/{batch.run_id}"
        if not self.sequences.observe(stream, batch.seq):
            return  # a duplicate: counted by the sequence tracker
        previous_run = self.run_ids.get(batch.actor_id)
        if previous_run is not None and previous_run != batch.run_id:
            log.info(
                "actor %s restarted (run %s -> %s)", batch.actor_id, previous_run, batch.run_id
            )
            self.sequences.forget(f"{batch.actor_id}/{previous_run}")
        self.run_ids[batch.actor_id] = batch.run_id
        try:
            # The job's schema and the data's ranges, before the batch counts: a refused batch
            # spends none of the budget. For a frame the schema is checked once per layout,
            # and its decode found every float column finite.
            if layout is None:
                self.feed.check_batch(batch)
            else:
                self._check_layout(layout)
                self.feed.check_batch(batch, layout_checked=True)
        except ValueError as exc:
            self._refuse(batch, exc)
            return
        rows = len(batch)
        self.env_steps += rows
        self.episodes += int(np.count_nonzero(batch.terminated | batch.truncated))
        if self.spec.on_policy:
            # On-policy: rows from any other version are dropped and counted (docs/protocol.md).
            stale = int(np.count_nonzero(batch.policy_version != self.version))
            if stale:
                self.drops.add("stale", stale, channel=channel)
                if stale == rows:
                    return
                batch = select_rows(batch, batch.policy_version == self.version)
        elif self.spec.max_policy_lag is not None:
            kept = self._within_lag(batch, channel, self.spec.max_policy_lag)
            if kept is None:
                return
            batch = kept
        try:
            self.feed(batch, checked=True)
        except ValueError as exc:  # data the algorithm itself refuses (docs/protocol.md)
            self._refuse(batch, exc)

    def _check_layout(self, layout: Layout) -> None:
        """The job's schema on a frame layout, once per layout; a refused one is checked again
        each time (it is kept nowhere)."""
        if self.job_layouts.get(id(layout)) is layout:
            return
        self.feed.check.check_columns(
            {name: (dtype, shape) for name, dtype, shape in layout.shapes}
        )
        self.job_layouts[id(layout)] = layout
        while len(self.job_layouts) > self.transition_layouts.capacity:
            self.job_layouts.popitem(last=False)

    def _refuse(self, batch: TransitionBatch, exc: ValueError) -> None:
        # A DecodeError names its reason (a missing column is `schema`); any other refusal of
        # the data is `shape`.
        reason = exc.reason if isinstance(exc, DecodeError) else "shape"
        self.drops.add(reason, channel="transitions", detail=f"from {batch.actor_id}: {exc}")

    def _within_lag(
        self, batch: TransitionBatch, channel: str, max_lag: int
    ) -> TransitionBatch | None:
        """An asynchronous learner's rows within ``max_lag`` versions of this one: older rows
        are dropped as ``lagged``, rows claiming a version not yet published as ``stale``; every
        row's lag goes into the histogram. None when no row is left."""
        lags, keep, future = split_by_lag(batch.policy_version, self.version, max_lag)
        lagged = int(np.count_nonzero(~keep & ~future))
        self.lags.add(lags[~future], lagged)
        if lagged:
            self.drops.add("lagged", lagged, channel=channel)
        if future.any():
            self.drops.add("stale", int(np.count_nonzero(future)), channel=channel)
        if keep.all():
            return batch
        return select_rows(batch, keep) if keep.any() else None

    def ingest_pending(self, timeout_s: float) -> None:
        """Ingest what the inbox holds (up to 65 batches; all of it for an asynchronous learner,
        whose next update takes every row that came, so that no backlog ages in the inbox),
        waiting up to ``timeout_s`` for the first; count the inbox's overflow."""
        item = self.data.take(timeout_s)
        if item is not None:
            self.ingest(*item)
            limit = None if self.spec.max_policy_lag is not None else 64
            for key, payload in self.data.drain(limit):
                self.ingest(key, payload)
        if self.data.overflow:
            self.drops.add("overflow", self.data.overflow, channel="transitions")
            self.data.overflow = 0

    def _skip_sequence(self, key: str, exc: DecodeError) -> None:
        """A batch dropped as invalid still used up its sequence number, if it names its
        sender and that number is the next one: else the next good batch counts as a gap."""
        sender = exc.header or {}
        actor_id, run_id, seq = sender.get("actor_id"), sender.get("run_id"), sender.get("seq")
        if key.rsplit("/", 1)[-1] == actor_id and isinstance(run_id, str) and type(seq) is int:
            self.sequences.skip(f"{actor_id}/{run_id}", seq)

    def _handle_side(self, key: str, payload: bytes) -> None:
        channel = "evaluations" if key.endswith("/evaluations") else "control"
        try:
            message = decode_message(payload, expected=(Control, Evaluation))
        except DecodeError as exc:
            self.drops.add(exc.reason, channel=channel, detail=str(exc))
            return
        if message.job_id != self.job_id:
            self.drops.add("foreign", channel=channel)
        elif isinstance(message, Control) and message.command == "stop":
            self.stop_reason = self.stop_reason or "stopped"
        elif isinstance(message, Evaluation) and not self._is_evaluator(message.evaluator_id):
            # An evaluation can stop training (its target) or end the linger: only from the
            # job's evaluator. Not in this learner's counts: the API counts evaluations.
            self.drops.add("sender", channel=channel, detail=message.evaluator_id)
        elif isinstance(message, Evaluation) and message.phase == "periodic":
            target = self.experiment.stop.eval_mean_return
            learned = [row for row in message.rows if row.policy == "learned"]
            if target is not None and learned and learned[0].mean_return >= target:
                if self.final_version is None:
                    self.final_version = message.weights_version
                    self.stop_reason = self.stop_reason or "target"
        elif isinstance(message, Evaluation) and message.phase == "final":
            self.final_evaluated = True

    # -- the loop ---------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        job = self.job_id
        member = self.bus.declare_alive(keys.job_member(job, "learner", self.options.learner_id))
        self.weights_pub = self.bus.publisher(keys.weights(job), qos.WEIGHTS)
        self.status_pub = self.bus.publisher(keys.status(job), qos.REPORTS)
        handles = [
            self.bus.subscribe_inbox(keys.transitions(job), self.data),
            self.bus.subscribe(keys.control(job), self._offer_side),
            self.bus.subscribe(keys.evaluations(job), self._offer_side),
        ]
        self._publish_weights()
        handles.append(self.bus.serve(keys.weights_latest(job), self._serve_latest))
        handles.extend([self.weights_pub, self.status_pub, member])
        try:
            self._publish_status("running")
            state, message = self._train(stop)
            self._finish(state, message, stop)
        except BusTimeout as exc:
            self._publish_status("failed", str(exc))
        except Exception as exc:
            log.exception("job %s failed", job)
            self._publish_status("failed", f"{type(exc).__name__}: {exc}")
            raise
        finally:
            for handle in handles:
                handle.close()

    def _offer_side(self, key: str, payload: bytes) -> None:
        self.side.offer(key, payload)  # a full queue counts its overflow: see _take_side

    def _take_side(self) -> None:
        for key, payload in self.side.drain():
            self._handle_side(key, payload)
        if self.side.overflow:  # control and evaluations share the queue; control is counted
            self.drops.add("overflow", self.side.overflow, channel="control")
            self.side.overflow = 0

    def _serve_latest(self, selector: str) -> list[tuple[str, bytes]]:
        return [(keys.weights_latest(self.job_id), self.latest_payload)]

    def _train(self, stop: threading.Event) -> tuple[str, str]:
        budget = self.experiment.budget
        while True:
            self._take_side()
            if stop.is_set():
                return "stopped", "learner shut down"
            if self.stop_reason == "stopped":
                return "stopped", "stop requested"
            if self.stop_reason == "target":
                return "done", f"evaluation reached {self.experiment.stop.eval_mean_return}"
            if self.env_steps >= budget.env_steps:
                return "done", f"budget of {budget.env_steps} env steps spent"
            if self._elapsed() >= budget.wall_seconds:
                return "done", f"wall-clock budget of {budget.wall_seconds:.0f} s spent"
            self.ingest_pending(0.05)
            if self.algorithm.ready():
                started = time.perf_counter()
                self.metrics = self.algorithm.update()
                updated = time.perf_counter()
                self.updates += 1
                self.version += 1
                self._publish_weights()
                if self.updates % self.experiment.checkpoint.every_updates == 0:
                    self._checkpoint()
                self._publish_status("running")
                self.time_split["update"] += updated - started
                self.time_split["publish"] += time.perf_counter() - updated
            elif time.monotonic() - self.last_status_at >= self.options.status_period_s:
                self._publish_status("running")

    def _finish(self, state: str, message: str, stop: threading.Event) -> None:
        if self.final_version is None or self.final_version not in self.recent:
            self.final_version = self.version
        final = self.recent[self.final_version]
        self._checkpoint()
        self.checkpoints.write_policy(final, final=True)
        # From now on the queryable serves the final policy: that is what the final match plays.
        self.latest_payload = encode_message(final)
        log.info(
            "job %s %s: %s (final weights version %d)",
            self.job_id,
            state,
            message,
            self.final_version,
        )
        self._publish_status(state, message)
        if state != "done":
            return
        deadline = time.monotonic() + self.options.linger_s
        while not stop.is_set() and not self.final_evaluated and time.monotonic() < deadline:
            self._take_side()
            if self.stop_reason == "stopped":
                break
            self.data.drain()  # late experience is no longer needed
            if time.monotonic() - self.last_status_at >= self.options.status_period_s:
                self._publish_status(state, message)
            time.sleep(0.05)
