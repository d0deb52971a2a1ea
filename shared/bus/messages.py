"""Message types that travel on the bus, with their encoding and validation.

Every message is a msgpack map with ``"v"`` (schema version) and ``"kind"``; the remaining fields
are listed in ``docs/protocol.md``. ``decode_message`` never raises anything but ``DecodeError``,
whose ``reason`` is the drop counter the receiver files it under.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from shared.bus.codec import DecodeError, arrays_digest, decode_array, encode_array, pack, unpack

SCHEMA_VERSION = 1

# Receivers refuse payloads above this size before unpacking (weights of a large MLP are a few MiB).
DEFAULT_MAX_PAYLOAD_BYTES = 64 * 1024 * 1024

# Drop-counter names used throughout the system; the API shows them per job.
DROP_REASONS = (
    "garbage",  # not msgpack, or not a map
    "version",  # schema version this build does not speak
    "schema",  # missing/extra field, wrong type, unknown kind
    "shape",  # array bytes or row counts inconsistent
    "nonfinite",  # NaN or inf in reward/observation/return
    "too_large",  # payload above the size limit
    "checksum",  # weights whose sha256 does not match
    "overflow",  # a receive queue was full
    "stale",  # on-policy data from an older policy version
    "foreign",  # message for another job
    "sender",  # actor id in the payload is not the one in the key it came on
    "unusable",  # decodes, but its receiver cannot use it (weights no actor can act with)
    "delta",  # a weights delta that does not fit the weights held
    "internal",  # the receiver failed on it (a bug); the message is dropped, the loop goes on
)


def _require(obj: Mapping[str, Any], name: str, types: type | tuple[type, ...]) -> Any:
    if name not in obj:
        raise DecodeError("schema", f"missing field {name!r}")
    value = obj[name]
    # bool is an int subclass: a bool where an int is expected is a schema error, not a value.
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise DecodeError("schema", f"field {name!r} has type bool")
    if not isinstance(value, types):
        raise DecodeError("schema", f"field {name!r} has type {type(value).__name__}")
    return value


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise DecodeError("nonfinite", f"{name} is {value}")
    return float(value)


def all_finite(arr: np.ndarray) -> bool:
    """No NaN or inf in a float array. The sum of finite values is finite unless it overflows,
    so one reduction settles the common case; the exact (slower) test runs only after that."""
    with np.errstate(over="ignore", invalid="ignore"):
        if math.isfinite(float(arr.sum(dtype=np.float64))):
            return True
    return bool(np.isfinite(arr).all())


MAX_DEPTH = 8  # levels of nesting in a meta, metrics or experiment map
# What a job spec may hold beyond being JSON-like: every client must be able to carry it in
# msgpack and decode it into fixed-width numbers (a seed of 2**64 cannot be packed at all, so one
# such job once made every jobs/active answer fail). Generous for any real experiment file.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
MAX_SPEC_STRING = 4096  # characters in one string of a job spec
MAX_SPEC_ITEMS = 4096  # entries in one list or map of a job spec


def _check_json_like(value: Any, where: str, depth: int = 0) -> None:
    """Meta/metrics maps hold only JSON-like values so that any client can read them."""
    if depth > MAX_DEPTH:
        raise DecodeError("schema", f"{where}: nested too deep")
    if value is None or isinstance(value, (str, int, float, bool)):
        return
    if isinstance(value, list):
        for item in value:
            _check_json_like(item, where, depth + 1)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise DecodeError("schema", f"{where}: non-string key")
            _check_json_like(item, where, depth + 1)
        return
    raise DecodeError("schema", f"{where}: value of type {type(value).__name__}")


def spec_problem(value: Any, path: str = "", depth: int = 0) -> str | None:
    """Why ``value`` (a job spec, or part of one) cannot travel in a ``job`` message, or None.

    Stricter than :func:`_check_json_like`: integers within int64, finite floats, bounded
    strings and lists. The API refuses such a spec with 422, and a receiver drops a ``job``
    message that holds one (``schema``), so no job that some service cannot decode is listed.
    """
    where = path or "(top)"
    if depth > MAX_DEPTH:
        return f"{where}: nested deeper than {MAX_DEPTH} levels"
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, int):
        if not INT64_MIN <= value <= INT64_MAX:
            return f"{where}: integer {value} is outside int64"
        return None
    if isinstance(value, float):
        return None if math.isfinite(value) else f"{where}: {value} is not a finite number"
    if isinstance(value, str):
        if len(value) > MAX_SPEC_STRING:
            return f"{where}: string of {len(value)} characters, over {MAX_SPEC_STRING}"
        return None
    if isinstance(value, (list, dict)) and len(value) > MAX_SPEC_ITEMS:
        return f"{where}: {len(value)} entries, over {MAX_SPEC_ITEMS}"
    if isinstance(value, list):
        for i, item in enumerate(value):
            problem = spec_problem(item, f"{path}[{i}]", depth + 1)
            if problem:
                return problem
        return None
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                return f"{where}: key {key!r} is not a string"
            if len(key) > MAX_SPEC_STRING:
                return f"{where}: a key of {len(key)} characters, over {MAX_SPEC_STRING}"
            problem = spec_problem(item, f"{path}.{key}" if path else key, depth + 1)
            if problem:
                return problem
        return None
    return f"{where}: value of type {type(value).__name__}"


_SENDER_FIELDS = ("job_id", "actor_id", "run_id")


def _columns_to_map(batch: Any) -> dict[str, Any]:
    """Sender fields, the batch's named columns and its extras, as one message map."""
    body: dict[str, Any] = {name: getattr(batch, name) for name in _SENDER_FIELDS}
    body["seq"] = batch.seq
    for name in batch.ARRAYS:
        body[name] = encode_array(getattr(batch, name))
    body["extras"] = {k: encode_array(v) for k, v in batch.extras.items()}
    return body


def _columns_from_map(
    obj: Mapping[str, Any], names: tuple[str, ...], rows_from: str
) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Decode sender fields, columns and extras; all columns must have ``rows_from``'s rows."""
    header: dict[str, Any] = {k: _require(obj, k, str) for k in _SENDER_FIELDS}
    header["seq"] = _require(obj, "seq", int)
    arrays = {name: decode_array(_require(obj, name, dict), name) for name in names}
    extras = {
        str(k): decode_array(v, f"extras.{k}") for k, v in _require(obj, "extras", dict).items()
    }
    if arrays[rows_from].ndim != 1:
        raise DecodeError("shape", f"{rows_from} must be one-dimensional")
    n = arrays[rows_from].shape[0]
    for name, arr in [*arrays.items(), *extras.items()]:
        if arr.ndim == 0 or arr.shape[0] != n:
            raise DecodeError("shape", f"{name} has {arr.shape}, expected {n} rows")
    return header, arrays, extras


@dataclass(frozen=True)
class TransitionBatch:
    """A batch of step transitions (s, a, r, s') from one actor, columnar."""

    kind: ClassVar[str] = "transitions"
    job_id: str
    actor_id: str
    run_id: str  # fresh per actor process start
    seq: int  # per (sender, key) sequence number, starts at 0
    obs: np.ndarray  # float32 [n, *obs_shape]
    action: np.ndarray  # int64 [n] (discrete) or float32 [n, *act_shape]
    reward: np.ndarray  # float32 [n]
    next_obs: np.ndarray  # float32 [n, *obs_shape]
    terminated: np.ndarray  # bool [n]
    truncated: np.ndarray  # bool [n]
    episode_id: np.ndarray  # int64 [n], unique within run_id
    step_index: np.ndarray  # int64 [n], 0 for the first step of an episode
    policy_version: np.ndarray  # int64 [n], weights version that chose the action
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. "logp": float32 [n]

    ARRAYS: ClassVar[tuple[str, ...]] = (
        "obs",
        "action",
        "reward",
        "next_obs",
        "terminated",
        "truncated",
        "episode_id",
        "step_index",
        "policy_version",
    )

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def to_map(self) -> dict[str, Any]:
        return _columns_to_map(self)

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> TransitionBatch:
        header, arrays, extras = _columns_from_map(obj, cls.ARRAYS, rows_from="reward")
        if arrays["obs"].shape != arrays["next_obs"].shape:
            raise DecodeError("shape", "obs and next_obs differ in shape")
        for name in ("terminated", "truncated"):
            if arrays[name].dtype != np.bool_ or arrays[name].ndim != 1:
                raise DecodeError("schema", f"{name} must be bool [n]")
        for name in ("episode_id", "step_index", "policy_version"):
            if arrays[name].dtype.kind not in "iu" or arrays[name].ndim != 1:
                raise DecodeError("schema", f"{name} must be int [n]")
        for name in ("obs", "next_obs", "reward"):
            if arrays[name].dtype.kind != "f":
                raise DecodeError("schema", f"{name} must be float")
            if not all_finite(arrays[name]):
                raise DecodeError("nonfinite", f"{name} holds NaN or inf")
        if arrays["action"].dtype.kind == "f" and not all_finite(arrays["action"]):
            raise DecodeError("nonfinite", "action holds NaN or inf")
        return cls(**header, extras=extras, **arrays)  # type: ignore[arg-type]


@dataclass(frozen=True)
class RolloutBatch:
    """Whole-episode results for episodic learners (REPS): one row per episode."""

    kind: ClassVar[str] = "rollouts"
    job_id: str
    actor_id: str
    run_id: str
    seq: int
    context: np.ndarray  # float32 [n, context_dim] (context_dim may be 0)
    params: np.ndarray  # float32 [n, param_dim], the upper-level policy's sample
    returns: np.ndarray  # float32 [n]
    policy_version: np.ndarray  # int64 [n]
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    ARRAYS: ClassVar[tuple[str, ...]] = ("context", "params", "returns", "policy_version")

    def __len__(self) -> int:
        return int(self.returns.shape[0])

    def to_map(self) -> dict[str, Any]:
        return _columns_to_map(self)

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> RolloutBatch:
        header, arrays, extras = _columns_from_map(obj, cls.ARRAYS, rows_from="returns")
        for name in ("context", "params"):
            if arrays[name].ndim != 2 or arrays[name].dtype.kind != "f":
                raise DecodeError("shape", f"{name} must be float [n, d]")
        for name in ("context", "params", "returns"):
            if not all_finite(arrays[name]):
                raise DecodeError("nonfinite", f"{name} holds NaN or inf")
        return cls(**header, extras=extras, **arrays)  # type: ignore[arg-type]


@dataclass(frozen=True)
class EpisodeSummary:
    """One finished episode as seen by an actor; feeds the learning curve."""

    kind: ClassVar[str] = "episode"
    job_id: str
    actor_id: str
    run_id: str
    seq: int
    episode_id: int
    episode_return: float
    length: int  # env steps
    outcome: str  # task-specific label, e.g. "goal", "timeout", "collision"
    success: bool
    terminated: bool  # False when the episode ended by truncation
    policy_version: int
    env_steps: int  # this actor run's total env steps when the episode ended

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "actor_id": self.actor_id,
            "run_id": self.run_id,
            "seq": self.seq,
            "episode_id": self.episode_id,
            "episode_return": self.episode_return,
            "length": self.length,
            "outcome": self.outcome,
            "success": self.success,
            "terminated": self.terminated,
            "policy_version": self.policy_version,
            "env_steps": self.env_steps,
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> EpisodeSummary:
        return cls(
            job_id=_require(obj, "job_id", str),
            actor_id=_require(obj, "actor_id", str),
            run_id=_require(obj, "run_id", str),
            seq=_require(obj, "seq", int),
            episode_id=_require(obj, "episode_id", int),
            episode_return=_finite("episode_return", _require(obj, "episode_return", (int, float))),
            length=_require(obj, "length", int),
            outcome=_require(obj, "outcome", str),
            success=_require(obj, "success", bool),
            terminated=_require(obj, "terminated", bool),
            policy_version=_require(obj, "policy_version", int),
            env_steps=_require(obj, "env_steps", int),
        )


@dataclass(frozen=True)
class Weights:
    """A policy's parameters at one version, with a checksum over the arrays."""

    kind: ClassVar[str] = "weights"
    job_id: str
    learner_id: str
    seq: int
    version: int  # strictly increasing per job, across learner restarts
    params: dict[str, np.ndarray]
    meta: dict[str, Any]  # JSON-like: policy family, spaces, architecture
    sha256: str = ""

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "learner_id": self.learner_id,
            "seq": self.seq,
            "version": self.version,
            **_params_to_map(self.params, self.meta, self.sha256),
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Weights:
        params, meta, sha = _params_from_map(obj)
        return cls(
            job_id=_require(obj, "job_id", str),
            learner_id=_require(obj, "learner_id", str),
            seq=_require(obj, "seq", int),
            version=_require(obj, "version", int),
            params=params,
            meta=meta,
            sha256=sha,
        )


@dataclass(frozen=True)
class WeightsDelta:
    """What changed from ``base_version`` to ``version``: the rows of a large table that moved.

    Sent on the same key as :class:`Weights`, in order. A follower holding exactly
    ``base_version`` applies it (the policy family says how); any other follower has missed a
    version and queries the full :class:`Weights` of the latest version instead.
    """

    kind: ClassVar[str] = "weights_delta"
    job_id: str
    learner_id: str
    seq: int
    version: int
    base_version: int
    params: dict[str, np.ndarray]
    meta: dict[str, Any]  # the full meta of ``version`` (small); params are the delta only
    sha256: str = ""

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "learner_id": self.learner_id,
            "seq": self.seq,
            "version": self.version,
            "base_version": self.base_version,
            **_params_to_map(self.params, self.meta, self.sha256),
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> WeightsDelta:
        params, meta, sha = _params_from_map(obj)
        version = _require(obj, "version", int)
        base_version = _require(obj, "base_version", int)
        if base_version >= version:
            raise DecodeError("schema", f"base_version {base_version} is not before {version}")
        return cls(
            job_id=_require(obj, "job_id", str),
            learner_id=_require(obj, "learner_id", str),
            seq=_require(obj, "seq", int),
            version=version,
            base_version=base_version,
            params=params,
            meta=meta,
            sha256=sha,
        )


def _params_to_map(params: dict[str, np.ndarray], meta: dict[str, Any], sha: str) -> dict:
    return {
        "params": {k: encode_array(v) for k, v in params.items()},
        "meta": meta,
        "sha256": sha or arrays_digest(params),
    }


def _params_from_map(obj: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], dict, str]:
    params = {
        str(k): decode_array(v, f"params.{k}") for k, v in _require(obj, "params", dict).items()
    }
    meta = _require(obj, "meta", dict)
    _check_json_like(meta, "meta")
    sha = _require(obj, "sha256", str)
    if arrays_digest(params) != sha:
        raise DecodeError("checksum", "weights sha256 does not match the arrays")
    for name, arr in params.items():
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise DecodeError("nonfinite", f"param {name} holds NaN or inf")
    return params, meta, sha


@dataclass(frozen=True)
class JobSpec:
    """A job as the API hands it to the services: id plus the validated experiment map."""

    kind: ClassVar[str] = "job"
    job_id: str
    experiment: dict[str, Any]  # the experiment TOML as validated JSON-like data

    def to_map(self) -> dict[str, Any]:
        return {"job_id": self.job_id, "experiment": self.experiment}

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> JobSpec:
        experiment = _require(obj, "experiment", dict)
        problem = spec_problem(experiment, "experiment")
        if problem:
            raise DecodeError("schema", problem)
        return cls(job_id=_require(obj, "job_id", str), experiment=experiment)


CONTROL_COMMANDS = ("start", "stop")


@dataclass(frozen=True)
class Control:
    """Start or stop a job. ``start`` carries the spec so that a service can join from it."""

    kind: ClassVar[str] = "control"
    job_id: str
    command: str
    reason: str = ""
    spec: JobSpec | None = None

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "command": self.command,
            "reason": self.reason,
            "spec": self.spec.to_map() if self.spec else None,
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Control:
        command = _require(obj, "command", str)
        if command not in CONTROL_COMMANDS:
            raise DecodeError("schema", f"unknown command {command!r}")
        spec_raw = obj.get("spec")
        if spec_raw is not None and not isinstance(spec_raw, dict):
            raise DecodeError("schema", "spec must be a map or nil")
        return cls(
            job_id=_require(obj, "job_id", str),
            command=command,
            reason=_require(obj, "reason", str),
            spec=JobSpec.from_map(spec_raw) if spec_raw is not None else None,
        )


LEARNER_STATES = ("starting", "running", "done", "failed", "stopped")


@dataclass(frozen=True)
class LearnerStatus:
    """The learner's periodic report on a job: progress, counters and last metrics."""

    kind: ClassVar[str] = "status"
    job_id: str
    learner_id: str
    seq: int
    state: str
    env_steps: int
    episodes: int
    updates: int
    weights_version: int
    dropped: dict[str, int]  # drop reason -> count, at the learner
    metrics: dict[str, float]  # namespaced, e.g. "losses/value"
    message: str = ""  # why a job failed or stopped

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "learner_id": self.learner_id,
            "seq": self.seq,
            "state": self.state,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "updates": self.updates,
            "weights_version": self.weights_version,
            "dropped": self.dropped,
            "metrics": self.metrics,
            "message": self.message,
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> LearnerStatus:
        state = _require(obj, "state", str)
        if state not in LEARNER_STATES:
            raise DecodeError("schema", f"unknown learner state {state!r}")
        dropped = _require(obj, "dropped", dict)
        metrics = _require(obj, "metrics", dict)
        if not all(isinstance(k, str) and isinstance(v, int) for k, v in dropped.items()):
            raise DecodeError("schema", "dropped must map str to int")
        if not all(isinstance(k, str) and isinstance(v, (int, float)) for k, v in metrics.items()):
            raise DecodeError("schema", "metrics must map str to number")
        return cls(
            job_id=_require(obj, "job_id", str),
            learner_id=_require(obj, "learner_id", str),
            seq=_require(obj, "seq", int),
            state=state,
            env_steps=_require(obj, "env_steps", int),
            episodes=_require(obj, "episodes", int),
            updates=_require(obj, "updates", int),
            weights_version=_require(obj, "weights_version", int),
            dropped=dict(dropped),
            metrics={k: float(v) for k, v in metrics.items()},
            message=_require(obj, "message", str),
        )


@dataclass(frozen=True)
class EvaluationRow:
    """One policy's result over a set of seeded evaluation episodes."""

    policy: str
    episodes: int
    mean_return: float
    ci95_return: float  # half-width of the 95% confidence interval of the mean
    mean_length: float
    success_rate: float
    outcomes: dict[str, int]

    def to_map(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "episodes": self.episodes,
            "mean_return": self.mean_return,
            "ci95_return": self.ci95_return,
            "mean_length": self.mean_length,
            "success_rate": self.success_rate,
            "outcomes": self.outcomes,
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> EvaluationRow:
        outcomes = _require(obj, "outcomes", dict)
        if not all(isinstance(k, str) and isinstance(v, int) for k, v in outcomes.items()):
            raise DecodeError("schema", "outcomes must map str to int")
        return cls(
            policy=_require(obj, "policy", str),
            episodes=_require(obj, "episodes", int),
            mean_return=_finite("mean_return", _require(obj, "mean_return", (int, float))),
            ci95_return=_finite("ci95_return", _require(obj, "ci95_return", (int, float))),
            mean_length=_finite("mean_length", _require(obj, "mean_length", (int, float))),
            success_rate=_finite("success_rate", _require(obj, "success_rate", (int, float))),
            outcomes=dict(outcomes),
        )


@dataclass(frozen=True)
class MatchRow:
    """One side of full matches between two players (a two-player task's final match)."""

    policy: str
    opponent: str
    matches: int
    matches_won: int
    score: int  # the task's match score over all matches (tetherball: the rope's windings)
    hit_rate: float  # the side's turns that it played well (tetherball: hits), 0..1
    turns: int

    def to_map(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "opponent": self.opponent,
            "matches": self.matches,
            "matches_won": self.matches_won,
            "score": self.score,
            "hit_rate": self.hit_rate,
            "turns": self.turns,
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> MatchRow:
        row = cls(
            policy=_require(obj, "policy", str),
            opponent=_require(obj, "opponent", str),
            matches=_require(obj, "matches", int),
            matches_won=_require(obj, "matches_won", int),
            score=_require(obj, "score", int),
            hit_rate=_finite("hit_rate", _require(obj, "hit_rate", (int, float))),
            turns=_require(obj, "turns", int),
        )
        if not 0 <= row.matches_won <= row.matches or row.turns < 0 or row.score < 0:
            raise DecodeError("schema", f"match row {obj} counts are inconsistent")
        if not 0.0 <= row.hit_rate <= 1.0:
            raise DecodeError("schema", f"match row hit_rate {row.hit_rate} is not in [0, 1]")
        return row


STATS_ROLES = ("actor", "evaluator")


@dataclass(frozen=True)
class ServiceStats:
    """What one actor or evaluator instance counted on one job: its drops, and for an actor
    the episode summaries it sent (so the API can tell whether its curve is complete)."""

    kind: ClassVar[str] = "stats"
    job_id: str
    role: str  # "actor" or "evaluator" (the learner reports in its status)
    instance_id: str
    seq: int
    dropped: dict[str, dict[str, int]]  # channel (the key's kind) -> reason -> count
    episodes_sent: int = 0  # actor: episode summaries sent on this job by this instance

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "role": self.role,
            "instance_id": self.instance_id,
            "seq": self.seq,
            "dropped": self.dropped,
            "episodes_sent": self.episodes_sent,
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> ServiceStats:
        role = _require(obj, "role", str)
        if role not in STATS_ROLES:
            raise DecodeError("schema", f"stats from role {role!r}")
        dropped = _require(obj, "dropped", dict)
        for channel, reasons in dropped.items():
            if not isinstance(channel, str) or not isinstance(reasons, dict):
                raise DecodeError("schema", "dropped must map channel to a map")
            for reason, n in reasons.items():
                if not isinstance(reason, str) or type(n) is not int or n < 0:
                    raise DecodeError("schema", "dropped counts must map str to int >= 0")
        episodes_sent = _require(obj, "episodes_sent", int)
        if episodes_sent < 0:
            raise DecodeError("schema", "episodes_sent is negative")
        return cls(
            job_id=_require(obj, "job_id", str),
            role=role,
            instance_id=_require(obj, "instance_id", str),
            seq=_require(obj, "seq", int),
            dropped={c: dict(r) for c, r in dropped.items()},
            episodes_sent=episodes_sent,
        )


EVALUATION_PHASES = ("periodic", "final")


@dataclass(frozen=True)
class Evaluation:
    """Evaluator result: ``periodic`` for the current weights, ``final`` for the closing match."""

    kind: ClassVar[str] = "evaluation"
    job_id: str
    evaluator_id: str
    seq: int
    phase: str
    weights_version: int
    env_steps: int  # learner env steps when the evaluated weights were published
    rows: tuple[EvaluationRow, ...]
    # Final phase of a two-player task with evaluation.final_matches: full matches of the
    # learned policy against each baseline, a row per side. Optional on the wire (absent: none).
    matches: tuple[MatchRow, ...] = ()

    def to_map(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "evaluator_id": self.evaluator_id,
            "seq": self.seq,
            "phase": self.phase,
            "weights_version": self.weights_version,
            "env_steps": self.env_steps,
            "rows": [row.to_map() for row in self.rows],
            "matches": [row.to_map() for row in self.matches],
        }

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Evaluation:
        phase = _require(obj, "phase", str)
        if phase not in EVALUATION_PHASES:
            raise DecodeError("schema", f"unknown evaluation phase {phase!r}")
        rows_raw = _require(obj, "rows", list)
        matches_raw = obj.get("matches", [])
        for name, raw in (("rows", rows_raw), ("matches", matches_raw)):
            if not isinstance(raw, list) or not all(isinstance(r, dict) for r in raw):
                raise DecodeError("schema", f"{name} must be a list of maps")
        return cls(
            job_id=_require(obj, "job_id", str),
            evaluator_id=_require(obj, "evaluator_id", str),
            seq=_require(obj, "seq", int),
            phase=phase,
            weights_version=_require(obj, "weights_version", int),
            env_steps=_require(obj, "env_steps", int),
            rows=tuple(EvaluationRow.from_map(r) for r in rows_raw),
            matches=tuple(MatchRow.from_map(r) for r in matches_raw),
        )


Message = (
    TransitionBatch
    | RolloutBatch
    | EpisodeSummary
    | Weights
    | WeightsDelta
    | JobSpec
    | Control
    | LearnerStatus
    | Evaluation
    | ServiceStats
)

MESSAGE_TYPES: dict[str, Any] = {
    cls.kind: cls
    for cls in (
        TransitionBatch,
        RolloutBatch,
        EpisodeSummary,
        Weights,
        WeightsDelta,
        JobSpec,
        Control,
        LearnerStatus,
        Evaluation,
        ServiceStats,
    )
}


def encode_message(message: Message) -> bytes:
    """Encode a message with its schema version and kind."""
    return pack({"v": SCHEMA_VERSION, "kind": message.kind, **message.to_map()})


def decode_message(
    payload: bytes,
    expected: type[Message] | tuple[type[Message], ...] | None = None,
    max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
) -> Any:
    """Decode and validate a payload; raises ``DecodeError`` (never anything else) on bad input."""
    obj = unpack(payload, max_bytes)
    version = obj.get("v")
    if version != SCHEMA_VERSION:
        raise DecodeError("version", f"schema version {version!r}, this build speaks 1")
    kind = obj.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError("schema", f"unknown kind {kind!r}")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            raise DecodeError("schema", f"kind {kind!r} not expected here")
    body = {k: v for k, v in obj.items() if k not in ("v", "kind")}
    try:
        return cls.from_map(body)
    except DecodeError as exc:
        exc.header = {k: body[k] for k in _HEADER_FIELDS if k in body}
        raise
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        error = DecodeError("schema", f"{kind}: {exc}")
        error.header = {k: body[k] for k in _HEADER_FIELDS if k in body}
        raise error from None


_HEADER_FIELDS = ("job_id", "actor_id", "run_id", "seq")
