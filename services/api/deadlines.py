"""The API's deadlines on the services: a job that waits past one is ended by the API itself.

A stop that no learner confirmed, and a final evaluation that no evaluator is there to play or
that never came: each such job is closed with a message that says why, and a ``control stop``
tells the services, repeated for a while for one that was cut off when it first went out.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from services.api.store import Store
from shared.bus.messages import Control

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Deadlines:
    """How long the API waits on the services before it ends a job itself (``Bridge.watch``)."""

    stop_grace_s: float = 5.0  # POST /stop: the learner's confirmation, then stopped anyway
    orphan_s: float = 30.0  # learner done and no evaluator on the job this long: done, missing
    final_timeout_s: float = 3600.0  # learner done, an evaluator on it, still no final table
    repeat_stop_for_s: float = 120.0  # after the API ends a job itself, it repeats the stop...
    repeat_stop_every_s: float = 5.0  # ... this often, for a service that was cut off
    check_every_s: float = 1.0


class DeadlineWatch:
    """Checks the live jobs in ``store`` against ``deadlines`` at each ``watch``.

    ``evaluators(job_id)`` lists the evaluators on a job now, ``send_control(control, wait_s)``
    publishes a control message, and ``backfill_final(job_id, timeout)`` takes a final
    evaluation from the evaluators' logs (True if one was recorded)."""

    def __init__(
        self,
        store: Store,
        deadlines: Deadlines,
        evaluators: Callable[[str], list[str]],
        send_control: Callable[[Control, float | None], bool],
        backfill_final: Callable[[str, float], bool],
    ) -> None:
        self.store = store
        self.deadlines = deadlines
        self._evaluators = evaluators
        self._send_control = send_control
        self._backfill_final = backfill_final
        self._no_evaluator_since: dict[str, float] = {}
        self._stops_to_repeat: dict[str, tuple[float, float, Control]] = {}  # (until, last, stop)

    def watch(self, now: float | None = None) -> None:
        """End the jobs that wait past a deadline; ``now`` (for tests) stands for both the wall
        clock and the monotonic one."""
        wall = time.time() if now is None else now
        clock = time.monotonic() if now is None else now
        self._repeat_stops(clock)
        grace_s = self.deadlines.stop_grace_s
        for job in self.store.overdue_stops(grace_s, wall):
            why = f"stopped by the API: the learner did not confirm within {grace_s:.0f} s"
            self._close(job.id, "stopped", why, clock)
        self._watch_finals(wall, clock)

    def _watch_finals(self, wall: float, clock: float) -> None:
        """Close the jobs whose final evaluation has no evaluator to play it, or never came."""
        awaiting = self.store.awaiting_final()
        for job_id in set(self._no_evaluator_since) - {job.id for job in awaiting}:
            del self._no_evaluator_since[job_id]  # it ended some other way
        for job in awaiting:
            if self._evaluators(job.id):
                self._no_evaluator_since.pop(job.id, None)
            else:
                self._no_evaluator_since.setdefault(job.id, clock)
            orphaned = clock - self._no_evaluator_since.get(job.id, clock)
            waited = wall - (job.learner_done_at or wall)
            if orphaned >= self.deadlines.orphan_s and self._backfill_final(job.id, 1.0):
                continue  # it was played, and went out while this API was away
            version = int(job.metrics.get("final/weights_version") or job.weights_version)
            if orphaned >= self.deadlines.orphan_s:
                why = f"no evaluator took the job within {self.deadlines.orphan_s:.0f} s"
            elif waited >= self.deadlines.final_timeout_s:
                why = f"none came within {self.deadlines.final_timeout_s:.0f} s"
            else:
                continue
            message = (
                f"final evaluation missing: {why}; the final weights (version {version}) are in"
                " the learner's checkpoints"
            )
            self._close(job.id, "done", message, clock)
            self._no_evaluator_since.pop(job.id, None)

    def _close(self, job_id: str, state: str, message: str, clock: float) -> None:
        log.warning("job %s: %s", job_id, message)
        self.store.end_job(job_id, state, message)
        stop = Control(job_id=job_id, command="stop", reason=message)
        self._send_control(stop, None)
        # A service cut off just now (hung, or its link down) would miss that one stop and work
        # on a job that is over, holding back the next: say it again for a while.
        self._stops_to_repeat[job_id] = (clock + self.deadlines.repeat_stop_for_s, clock, stop)

    def _repeat_stops(self, clock: float) -> None:
        for job_id, (until, last, stop) in list(self._stops_to_repeat.items()):
            if clock >= until:
                del self._stops_to_repeat[job_id]
            elif clock - last >= self.deadlines.repeat_stop_every_s:
                self._stops_to_repeat[job_id] = (until, clock, stop)
                self._send_control(stop, 0.1)
