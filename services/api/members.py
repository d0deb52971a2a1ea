"""Who is on each job, as the API sees it: the job membership tokens, and the checks on senders.

A message that decides a job's record (a learner's status, a final evaluation, a service's
counts) is taken only from an instance that holds, or held, the job's token of its role; a log
answered from elsewhere after a restart only from an instance that runs as its role now.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable

from shared.bus import keys
from shared.bus.codec import DecodeError
from shared.bus.interface import Bus, Handle

log = logging.getLogger(__name__)

MEMBERS_KEY = "zenrl/v1/jobs/*/members/**"


class Members:
    """The membership tokens on ``bus``, watched from ``declare`` on; thread-safe."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._members: dict[str, dict[str, set[str]]] = {}  # job -> role -> holding now
        self._watched: set[str] = set()  # member keys the watcher has reported on
        # (job, role) -> instances seen holding the job's token of that role, now or before
        self._seen: dict[tuple[str, str], set[str]] = collections.defaultdict(set)
        self._running: dict[str, set[str]] = collections.defaultdict(set)  # role -> alive ids

    def declare(self) -> Handle:
        """Watch every job's tokens; the handle ends the watch."""
        handle = self.bus.watch_alive(MEMBERS_KEY, self._on_token)
        # Tokens declared before the watcher may not be replayed by every bus: take a snapshot.
        for key in self.bus.alive(MEMBERS_KEY, timeout=0.5):
            with self._lock:
                if key not in self._watched:
                    self._set(key, True)
        return handle

    def of_job(self, job_id: str) -> dict[str, list[str]]:
        """Instance ids holding a membership token for ``job_id``, by role."""
        with self._lock:
            roles = self._members.get(job_id, {})
            return {role: sorted(roles.get(role, ())) for role in keys.ROLES}

    def require_running(self, role: str, instance_id: str) -> None:
        """``DecodeError("sender")`` unless ``instance_id`` runs as ``role`` now (holds its
        ``alive`` token): a log answered from elsewhere must not write into a job's record."""
        self._require_token(
            self._running[role],
            instance_id,
            lambda: keys.alive(role, instance_id),
            f"no {role} {instance_id!r} is running",
        )

    def require_member(self, job_id: str, role: str, instance_id: str) -> None:
        """``DecodeError("sender")`` unless ``instance_id`` holds (or held) the job's token of
        ``role``: seen by the watch, or found by one liveliness query."""
        self._require_token(
            self._seen[(job_id, role)],
            instance_id,
            lambda: keys.job_member(job_id, role, instance_id),
            f"{instance_id!r} holds no {role} token of job {job_id!r}",
        )

    def _require_token(
        self, seen: set[str], instance_id: str, key: Callable[[], str], refusal: str
    ) -> None:
        """Pass if ``instance_id`` is in ``seen`` or its token ``key()`` is held now (then it is
        kept in ``seen``); else ``DecodeError("sender", refusal)``."""
        with self._lock:
            if instance_id in seen:
                return
        try:
            held = bool(self.bus.alive(key(), timeout=0.5))
        except ValueError:  # not an id a key can hold
            held = False
        if not held:
            raise DecodeError("sender", refusal)
        with self._lock:
            seen.add(instance_id)

    def _on_token(self, key: str, alive: bool) -> None:
        with self._lock:
            self._watched.add(key)
            self._set(key, alive)

    def _set(self, key: str, alive: bool) -> None:
        """Lock held."""
        try:
            job_id, role, instance = keys.parse_member(key)
        except ValueError:
            log.debug("ignoring liveliness key %s", key)
            return
        roles = self._members.setdefault(job_id, {})
        if alive:
            roles.setdefault(role, set()).add(instance)
            self._seen[(job_id, role)].add(instance)
        else:
            roles.get(role, set()).discard(instance)
