"""The evaluator service: evaluates a job's weights every K updates and plays the final match.

Periodic evaluations give the evaluation curve and the learner's stop signal. When the learner
reports the job done, the final match plays the final weights against the experiment's
hand-crafted baselines on the same seeded episodes (and, for a two-player task with
``evaluation.final_matches``, full matches against each of them); its table closes the job.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym

from services.common.jobs import DropCounter, JobEvents, serve_jobs
from services.common.weights import WeightsFollower
from services.evaluator.contenders import PolicyNotFound, resolve_policy
from shared.bus import keys, qos
from shared.bus.codec import DecodeError
from shared.bus.interface import Bus
from shared.bus.messages import (
    Evaluation,
    EvaluationRow,
    JobSpec,
    LearnerStatus,
    MatchRow,
    ServiceStats,
    Weights,
    decode_message,
    encode_message,
)
from shared.evaluation import evaluate, matches_against
from shared.experiment import Experiment, parse_experiment
from shared.policies.loading import acting_policy, learned_controller_factory
from shared.tasks import Controller, get_task

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluatorOptions:
    evaluator_id: str
    idle_poll_s: float = 1.0
    final_weights_timeout_s: float = 30.0
    # Leave a job whose learner has sent no status for this long and holds no token for it:
    # without a learner no final evaluation can come, and waiting on would hold this evaluator
    # from the next job (the API closes such a job, docs/protocol.md "Job life cycle").
    learner_silence_s: float = 30.0
    stats_period_s: float = 2.0  # how often it reports its counts on the job (``stats``)
    token_after_final_s: float = 1.0  # its job token held this long after the final evaluation


FINALS_KEPT = 256  # final evaluations kept for the API to ask for again (a few KB each)


class EvaluatorService:
    def __init__(self, bus: Bus, options: EvaluatorOptions) -> None:
        keys.check_id(options.evaluator_id, "evaluator id")
        self.bus = bus
        self.options = options
        # job id -> the encoded final evaluation this instance published: an API that was down
        # when it went out takes it from here (``keys.evaluation_log``), so no job's final table
        # is lost to an API restart.
        self.finals: collections.OrderedDict[str, bytes] = collections.OrderedDict()
        self._finals_lock = threading.Lock()

    def run(self, stop: threading.Event, max_jobs: int | None = None) -> None:
        log_handle = self.bus.serve(
            keys.evaluation_log("*", self.options.evaluator_id), self._answer_finals
        )
        try:
            serve_jobs(
                self.bus,
                "evaluator",
                self.options.evaluator_id,
                stop,
                lambda spec: JobEvaluator(self.bus, self.options, spec, self._keep_final).run(stop),
                max_jobs=max_jobs,
                idle_poll_s=self.options.idle_poll_s,
                accept=self._unclaimed,
            )
        finally:
            log_handle.close()

    def _keep_final(self, job_id: str, payload: bytes) -> None:
        with self._finals_lock:
            self.finals[job_id] = payload
            while len(self.finals) > FINALS_KEPT:
                self.finals.popitem(last=False)

    def _answer_finals(self, selector: str) -> list[tuple[str, bytes]]:
        wanted = keys.job_in_query(selector)
        with self._finals_lock:
            kept = list(self.finals.items())
        return [
            (keys.evaluation_log(job_id, self.options.evaluator_id), payload)
            for job_id, payload in kept
            if wanted in ("*", job_id)
        ]

    def _unclaimed(self, spec: JobSpec) -> bool:
        """One evaluator per job, as one learner: with several jobs at once, a second
        evaluator takes the next job instead of playing the same matches twice."""
        return not self.bus.alive(keys.job_member(spec.job_id, "evaluator", "*"), 0.5)


class JobEvaluator:
    def __init__(
        self,
        bus: Bus,
        options: EvaluatorOptions,
        spec: JobSpec,
        keep_final: Callable[[str, bytes], None] | None = None,
    ) -> None:
        self.bus, self.options, self.job_id = bus, options, spec.job_id
        self.keep_final = keep_final
        self.experiment: Experiment = parse_experiment(spec.experiment)
        self.task = get_task(self.experiment.task)
        env = self.task.make_env(**self.experiment.evaluation_task_args)
        self.observation_space = env.observation_space
        env.close()
        self.drops = DropCounter()
        self.seq = self.stats_seq = 0
        self.last_evaluated = -1
        self.last_block = 0
        # The learner's last status seen, and when it changed (``_learner_gone``).
        self._last_status: LearnerStatus | None = None
        self._heard_at = time.monotonic()

    def _publish(
        self,
        phase: str,
        weights: Weights,
        rows: list[EvaluationRow],
        matches: list[MatchRow] | None = None,
    ) -> None:
        evaluation = Evaluation(
            job_id=self.job_id,
            evaluator_id=self.options.evaluator_id,
            seq=self.seq,
            phase=phase,
            weights_version=weights.version,
            env_steps=int(weights.meta.get("env_steps", 0)),
            rows=tuple(rows),
            matches=tuple(matches or ()),
        )
        self.seq += 1
        payload = encode_message(evaluation)
        self.publisher.put(payload)
        if phase == "final" and self.keep_final is not None:
            self.keep_final(self.job_id, payload)

    def _due(self, weights: Weights) -> bool:
        """Due once per ``every_updates`` block: a version skipped while busy is not lost."""
        updates = int(weights.meta.get("updates", weights.version))
        block = updates // self.experiment.evaluation.every_updates
        return weights.version != self.last_evaluated and block > self.last_block

    def _periodic(self, weights: Weights) -> None:
        section = self.experiment.evaluation
        row = evaluate(
            self.task,
            "learned",
            learned_controller_factory(weights),
            section.episodes,
            section.seed,
            self.experiment.evaluation_task_args,
        )
        self.last_evaluated = weights.version
        updates = int(weights.meta.get("updates", weights.version))
        self.last_block = updates // section.every_updates
        log.info(
            "job %s v%d: mean return %.1f ± %.1f",
            self.job_id,
            weights.version,
            row.mean_return,
            row.ci95_return,
        )
        self._publish("periodic", weights, [row])

    def _final(self, follower: WeightsFollower, events: JobEvents) -> None:
        status = events.last_status
        final_version = int(status.metrics.get("final/weights_version", -1)) if status else -1
        # The learner serves the final weights on its queryable once it is done.
        deadline = time.monotonic() + self.options.final_weights_timeout_s
        final: Weights | None = None
        while time.monotonic() < deadline:
            for _, payload in self.bus.query(keys.weights_latest(self.job_id), 1.0):
                try:
                    candidate = decode_message(payload, expected=Weights)
                    acting_policy(candidate, self.observation_space)
                except DecodeError as exc:
                    self.drops.add(exc.reason, channel="weights", detail=str(exc))
                    continue
                except ValueError as exc:
                    self.drops.add("unusable", channel="weights", detail=str(exc))
                    continue
                if final_version < 0 or candidate.version == final_version:
                    final = candidate
            if final is not None:
                break
        if final is None:
            final = follower.current
        if final is None:
            log.error("job %s: no final weights to evaluate", self.job_id)
            return
        section = self.experiment.evaluation
        contenders: dict[str, Callable[[gym.Env], Controller]] = {
            "learned": learned_controller_factory(final)
        }
        for name in section.baselines:
            try:
                contenders[name] = resolve_policy(self.task, name)
            except PolicyNotFound as exc:
                log.error("job %s: baseline skipped: %s", self.job_id, exc)
        rows = [
            evaluate(
                self.task,
                name,
                factory,
                section.final_episodes,
                section.seed,
                self.experiment.evaluation_task_args,
            )
            for name, factory in contenders.items()
        ]
        matches: list[MatchRow] = []
        if section.final_matches:
            learned = contenders.pop("learned")
            try:
                matches = matches_against(
                    self.task,
                    ("learned", learned),
                    contenders,
                    section.final_matches,
                    section.seed,
                    self.experiment.evaluation_task_args,
                )
            except ValueError as exc:  # the job still closes, with its episode table
                log.error("job %s: final matches not played: %s", self.job_id, exc)
        self._publish("final", final, rows, matches)

    def _report_stats(self) -> None:
        self.next_stats = time.monotonic() + self.options.stats_period_s
        report = ServiceStats(
            job_id=self.job_id,
            role="evaluator",
            instance_id=self.options.evaluator_id,
            seq=self.stats_seq,
            dropped=self.drops.by_channel(),
        )
        self.stats_publisher.put(encode_message(report))
        self.stats_seq += 1

    def _learner_gone(self, events: JobEvents) -> bool:
        """No status for ``learner_silence_s`` and no learner token on the job."""
        if events.last_status is not self._last_status:
            self._last_status, self._heard_at = events.last_status, time.monotonic()
            return False
        if time.monotonic() - self._heard_at < self.options.learner_silence_s:
            return False
        self._heard_at = time.monotonic()  # ask the bus at most once per silence period
        return not self.bus.alive(keys.job_member(self.job_id, "learner", "*"), 1.0)

    def run(self, stop: threading.Event) -> None:
        job = self.job_id
        member = self.bus.declare_alive(
            keys.job_member(job, "evaluator", self.options.evaluator_id)
        )
        self.publisher = self.bus.publisher(keys.evaluations(job), qos.REPORTS)
        self.stats_publisher = self.bus.publisher(
            keys.stats(job, "evaluator", self.options.evaluator_id), qos.REPORTS
        )
        events = JobEvents(self.bus, job, self.drops)
        space = self.observation_space
        follower = WeightsFollower(
            self.bus,
            job,
            self.drops,
            capacity=64,
            check=lambda weights: acting_policy(weights, space),
        )
        self._last_status, self._heard_at, self.next_stats = None, time.monotonic(), 0.0
        try:
            follower.fetch(1.0)
            while not stop.is_set():
                events.poll()
                if time.monotonic() >= self.next_stats:
                    self._report_stats()
                if events.stop_requested.is_set() or events.learner_state in ("failed", "stopped"):
                    return
                if events.learner_state == "done":
                    self._final(follower, events)
                    # The token a moment longer: receivers check that a final evaluation comes
                    # from an evaluator of the job, and may ask only once it has arrived.
                    stop.wait(self.options.token_after_final_s)
                    return
                if self._learner_gone(events):
                    log.warning(
                        "job %s: no learner for %.0f s, leaving it",
                        job,
                        self.options.learner_silence_s,
                    )
                    return
                follower.poll()
                if follower.current is not None and self._due(follower.current):
                    self._periodic(follower.current)
                else:
                    follower.wait_newer(0.2)
                    if follower.current is not None and self._due(follower.current):
                        self._periodic(follower.current)
        finally:
            self._report_stats()
            for handle in (follower, events, self.publisher, self.stats_publisher, member):
                handle.close()
