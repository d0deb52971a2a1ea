"""The learner service: hosts one algorithm per job behind the bus.

It ingests experience, updates when the algorithm's batch is ready, publishes each weights
version (and serves the latest on a queryable for late joiners), checkpoints, and reports
status. It stops a job when the budget is spent, when a periodic evaluation reaches the stop
target, or on a stop control message; a learner restarted on a job resumes from its checkpoint.
"""

from __future__ import annotations

import logging
import threading

from services.common.jobs import serve_jobs
from services.learner.job import OWNED_CHANNELS, JobLearner, LearnerOptions
from shared.bus import keys, qos
from shared.bus.interface import Bus
from shared.bus.messages import JobSpec, LearnerStatus, encode_message

__all__ = ["OWNED_CHANNELS", "JobLearner", "LearnerOptions", "LearnerService"]

log = logging.getLogger(__name__)


class LearnerService:
    def __init__(self, bus: Bus, options: LearnerOptions) -> None:
        keys.check_id(options.learner_id, "learner id")
        self.bus = bus
        self.options = options

    def run(self, stop: threading.Event, max_jobs: int | None = None) -> None:
        serve_jobs(
            self.bus,
            "learner",
            self.options.learner_id,
            stop,
            lambda spec: self._run_job(spec, stop),
            max_jobs=max_jobs,
            idle_poll_s=self.options.idle_poll_s,
            accept=self._unclaimed,
        )

    def _run_job(self, spec: JobSpec, stop: threading.Event) -> None:
        try:
            job = JobLearner(self.bus, self.options, spec)
        except Exception as exc:
            # A job no learner can start (an env or algorithm that refuses its settings) must
            # end as failed with the reason, not sit queued for ever.
            log.exception("job %s: the learner cannot start it", spec.job_id)
            self._report_start_failure(spec.job_id, f"{type(exc).__name__}: {exc}")
            return
        job.run(stop)

    def _report_start_failure(self, job_id: str, reason: str) -> None:
        status = LearnerStatus(
            job_id=job_id,
            learner_id=self.options.learner_id,
            seq=0,
            state="failed",
            env_steps=0,
            episodes=0,
            updates=0,
            weights_version=0,
            dropped={},
            metrics={},
            message=f"the learner could not start the job: {reason}"[:2000],
        )
        # The token first, as for any job: receivers accept a status from a job's learner only.
        member = self.bus.declare_alive(keys.job_member(job_id, "learner", self.options.learner_id))
        publisher = self.bus.publisher(keys.status(job_id), qos.REPORTS)
        try:
            publisher.wait_for_subscribers(2.0)
            publisher.put(encode_message(status))
        finally:
            publisher.close()
            member.close()

    def _unclaimed(self, spec: JobSpec) -> bool:
        """One learner per job: skip a job whose learner is alive."""
        return not self.bus.alive(keys.job_member(spec.job_id, "learner", "*"), 0.5)
