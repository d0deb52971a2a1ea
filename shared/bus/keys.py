"""Key-expression builders. Every key starts with ``zenrl/v1`` so that a new protocol version can
run beside the old one on one router. Ids are restricted to ``[A-Za-z0-9_.-]`` so that no id can
inject zenoh wildcards (``*``, ``$*``) or separators into a key."""

from __future__ import annotations

import re

PREFIX = "zenrl/v1"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

ROLES = ("actor", "learner", "evaluator", "api")


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a safe key segment, else raise ``ValueError``."""
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r} must match [A-Za-z0-9_.-]{{1,64}}")
    return value


def transitions(job_id: str, actor_id: str = "*") -> str:
    return f"{PREFIX}/jobs/{check_id(job_id, 'job id')}/transitions/{_seg(actor_id)}"


def episodes(job_id: str = "*", actor_id: str = "*") -> str:
    return f"{PREFIX}/jobs/{_seg(job_id)}/episodes/{_seg(actor_id)}"


def episode_log(job_id: str = "*", actor_id: str = "*") -> str:
    """An actor's queryable: the episode summaries it sent on a job (the API backfills its
    curve from it after a restart)."""
    return f"{PREFIX}/jobs/{_seg(job_id)}/episode_log/{_seg(actor_id)}"


def evaluation_log(job_id: str = "*", evaluator_id: str = "*") -> str:
    """An evaluator's queryable: the final evaluations it published (the API takes one it
    missed, e.g. while it restarted, from here)."""
    return f"{PREFIX}/jobs/{_seg(job_id)}/evaluation_log/{_seg(evaluator_id)}"


def weights(job_id: str) -> str:
    """Where each new weights version is published."""
    return f"{PREFIX}/jobs/{check_id(job_id, 'job id')}/weights"


def weights_latest(job_id: str) -> str:
    """The learner's queryable that answers with the latest weights version."""
    return f"{PREFIX}/jobs/{check_id(job_id, 'job id')}/weights/latest"


def status(job_id: str = "*") -> str:
    return f"{PREFIX}/jobs/{_seg(job_id)}/status"


def evaluations(job_id: str = "*") -> str:
    return f"{PREFIX}/jobs/{_seg(job_id)}/evaluations"


def stats(job_id: str = "*", role: str = "*", instance_id: str = "*") -> str:
    """Where an actor or evaluator instance reports what it counted on a job."""
    if role != "*" and role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    return f"{PREFIX}/jobs/{_seg(job_id)}/stats/{role}/{_seg(instance_id)}"


def control(job_id: str = "*") -> str:
    return f"{PREFIX}/control/{_seg(job_id)}"


def jobs_active() -> str:
    """The API's queryable: answers with one JobSpec per job that is queued or running."""
    return f"{PREFIX}/jobs/active"


def alive(role: str = "*", instance_id: str = "*") -> str:
    """Liveliness token of one running service instance."""
    if role != "*" and role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    return f"{PREFIX}/alive/{role}/{_seg(instance_id)}"


def job_member(job_id: str, role: str = "*", instance_id: str = "*") -> str:
    """Liveliness token a service holds while it works on one job (the API counts actors by it)."""
    if role != "*" and role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    return f"{PREFIX}/jobs/{_seg(job_id)}/members/{role}/{_seg(instance_id)}"


def parse_member(key: str) -> tuple[str, str, str]:
    """Inverse of :func:`job_member`: ``(job_id, role, instance_id)``."""
    parts = key.split("/")
    if len(parts) != 7 or parts[2] != "jobs" or parts[4] != "members":
        raise ValueError(f"not a membership key: {key!r}")
    return parts[3], parts[5], parts[6]


def parse_alive(key: str) -> tuple[str, str]:
    """Inverse of :func:`alive`: ``(role, instance_id)``."""
    parts = key.split("/")
    if len(parts) != 5 or "/".join(parts[:3]) != f"{PREFIX}/alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[3], parts[4]


def job_of(key: str) -> str:
    """The job id in a ``zenrl/v1/jobs/<job>/...`` key."""
    parts = key.split("/")
    if len(parts) < 4 or parts[2] != "jobs":
        raise ValueError(f"not a job key: {key!r}")
    return parts[3]


def job_in_query(selector: str) -> str:
    """The job a query on a per-job queryable names, or ``*`` when it names none (``*``,
    ``**`` or a key outside ``zenrl/v1/jobs``)."""
    try:
        return job_of(selector)
    except ValueError:
        return "*"


def _seg(value: str) -> str:
    return value if value == "*" else check_id(value)
