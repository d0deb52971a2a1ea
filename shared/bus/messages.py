"""Message types that travel on the bus, with their encoding and validation.

Every message is a msgpack map with ``"v"`` (schema version) and ``"kind"`` (a transition batch
also travels as a frame, :mod:`shared.bus.frame`, which is how actors send it); the remaining
fields are the fields of its dataclass below, declared once: :mod:`shared.bus.schema` derives
both the encoding and the receiver's checks from the declarations (``docs/protocol.md`` lists
them for clients in other languages). ``decode_message`` never raises anything but ``DecodeError``,
whose ``reason`` is the drop counter the receiver files it under.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, get_args

import numpy as np

from shared.bus.codec import DecodeError, arrays_digest, pack, unpack
from shared.bus.frame import (
    Layout,
    LayoutCache,
    encode_frame,
    is_frame,
    read_columns,
    split_frame,
)

# Defined with the schema's value checks; the API's request schema takes its limits from here.
from shared.bus.schema import INT64_MAX as INT64_MAX
from shared.bus.schema import INT64_MIN as INT64_MIN
from shared.bus.schema import MAX_DEPTH as MAX_DEPTH
from shared.bus.schema import MAX_SPEC_ITEMS as MAX_SPEC_ITEMS
from shared.bus.schema import MAX_SPEC_STRING as MAX_SPEC_STRING
from shared.bus.schema import (
    MAY_BE_ABSENT,
    Check,
    OneOf,
    Record,
    SentAs,
    all_finite,
    fields_of_type,
    first_nonfinite,
    spec_problem,
    wire_fields,
)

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
    "stale",  # on-policy data from an older policy version (or one never published)
    "lagged",  # asynchronous-learner data more than max_policy_lag versions old
    "foreign",  # message for another job
    "sender",  # actor id in the payload is not the one in the key it came on
    "unusable",  # decodes, but its receiver cannot use it (weights no actor can act with)
    "delta",  # a weights delta that does not fit the weights held
    "internal",  # the receiver failed on it (a bug); the message is dropped, the loop goes on
)


@dataclass(frozen=True)
class TransitionBatch(Record):
    """A batch of step transitions (s, a, r, s') from one actor, columnar."""

    kind: ClassVar[str] = "transitions"
    ARRAYS: ClassVar[tuple[str, ...]]  # the columns (every np.ndarray field), set below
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

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def extras_named_like_columns(self) -> list[str]:
        """Extras that share a declared column's name (neither form can carry them)."""
        return sorted(_ARRAY_NAMES.intersection(self.extras))

    def columns(self) -> list[tuple[str, np.ndarray]]:
        """Every column, the declared ones in order, then the extras."""
        return [*((name, getattr(self, name)) for name in self.ARRAYS), *self.extras.items()]

    def check(self) -> None:
        """The columns' shapes and dtypes (:func:`check_transition_columns`); the float columns
        are finite. (This runs for every batch a learner takes in the map form: one pass over
        the columns, one finiteness scope for all of them.)"""
        clash = self.extras_named_like_columns()
        if clash:
            raise DecodeError("schema", f"extras named like a column: {clash}")
        check_transition_columns({name: (arr.dtype, arr.shape) for name, arr in self.columns()})
        floats = [("obs", self.obs), ("next_obs", self.next_obs), ("reward", self.reward)]
        bad = first_nonfinite([*floats, ("action", self.action)])  # a float action: checked too
        if bad is not None:
            raise DecodeError("nonfinite", f"{bad} holds NaN or inf")


def check_transition_columns(columns: dict[str, tuple[np.dtype[Any], tuple[int, ...]]]) -> None:
    """A transition batch's rules on its columns' dtypes and shapes (rows first), for both
    forms: the map's arrays, and the frame's layout (checked once per layout). Every declared
    column is there, every column has the rows of ``reward``, and each has its dtype."""
    for name in TransitionBatch.ARRAYS:
        if name not in columns:
            raise DecodeError("schema", f"missing field {name!r}")
    if len(columns["reward"][1]) != 1:
        raise DecodeError("shape", "reward must be one-dimensional")
    n = columns["reward"][1][0]
    for name, (_, shape) in columns.items():
        if len(shape) == 0 or shape[0] != n:
            raise DecodeError("shape", f"{name} has {shape}, expected {n} rows")
    if columns["obs"][1] != columns["next_obs"][1]:
        raise DecodeError("shape", "obs and next_obs differ in shape")
    for name in ("terminated", "truncated"):
        dtype, shape = columns[name]
        if dtype != np.bool_ or len(shape) != 1:
            raise DecodeError("schema", f"{name} must be bool [n]")
    for name in ("episode_id", "step_index", "policy_version"):
        dtype, shape = columns[name]
        if dtype.kind not in "iu" or len(shape) != 1:
            raise DecodeError("schema", f"{name} must be int [n]")
    for name in ("obs", "next_obs", "reward"):
        if columns[name][0].kind != "f":
            raise DecodeError("schema", f"{name} must be float")


TransitionBatch.ARRAYS = fields_of_type(TransitionBatch, np.ndarray)
_ARRAY_NAMES = frozenset(TransitionBatch.ARRAYS)


@dataclass(frozen=True)
class EpisodeSummary(Record):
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


def _params_digest(weights: Weights | WeightsDelta) -> str:
    return arrays_digest(weights.params)


def _check_params(params: dict[str, np.ndarray], sha256: str) -> None:
    if arrays_digest(params) != sha256:
        raise DecodeError("checksum", "weights sha256 does not match the arrays")
    for name, arr in params.items():
        if arr.dtype.kind == "f" and not all_finite(arr):
            raise DecodeError("nonfinite", f"param {name} holds NaN or inf")


@dataclass(frozen=True)
class Weights(Record):
    """A policy's parameters at one version, with a checksum over the arrays."""

    kind: ClassVar[str] = "weights"
    job_id: str
    learner_id: str
    seq: int
    version: int  # strictly increasing per job, across learner restarts
    params: dict[str, np.ndarray]
    meta: dict[str, Any]  # JSON-like: policy family, spaces, architecture
    sha256: Annotated[str, SentAs(_params_digest)] = ""  # left empty, the sender computes it

    def check(self) -> None:
        _check_params(self.params, self.sha256)


@dataclass(frozen=True)
class WeightsDelta(Record):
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
    sha256: Annotated[str, SentAs(_params_digest)] = ""

    def check(self) -> None:
        _check_params(self.params, self.sha256)
        if self.base_version >= self.version:
            raise DecodeError(
                "schema", f"base_version {self.base_version} is not before {self.version}"
            )


@dataclass(frozen=True)
class JobSpec(Record):
    """A job as the API hands it to the services: id plus the validated experiment map."""

    kind: ClassVar[str] = "job"
    job_id: str
    # The experiment TOML as validated JSON-like data.
    experiment: Annotated[dict[str, Any], Check(spec_problem)]


CONTROL_COMMANDS = ("start", "stop")


@dataclass(frozen=True)
class Control(Record):
    """Start or stop a job. ``start`` carries the spec so that a service can join from it."""

    kind: ClassVar[str] = "control"
    job_id: str
    command: Annotated[str, OneOf(CONTROL_COMMANDS, "command")]
    reason: str = ""
    spec: Annotated[JobSpec | None, MAY_BE_ABSENT] = None


LEARNER_STATES = ("starting", "running", "done", "failed", "stopped")


@dataclass(frozen=True)
class LearnerStatus(Record):
    """The learner's periodic report on a job: progress, counters and last metrics."""

    kind: ClassVar[str] = "status"
    job_id: str
    learner_id: str
    seq: int
    state: Annotated[str, OneOf(LEARNER_STATES, "learner state")]
    env_steps: int
    episodes: int
    updates: int
    weights_version: int
    dropped: dict[str, int]  # drop reason -> count, at the learner
    metrics: dict[str, float]  # namespaced, e.g. "losses/value"
    message: str = ""  # why a job failed or stopped


@dataclass(frozen=True)
class EvaluationRow(Record):
    """One policy's result over a set of seeded evaluation episodes."""

    policy: str
    episodes: int
    mean_return: float
    ci95_return: float  # half-width of the 95% confidence interval of the mean
    mean_length: float
    success_rate: float
    outcomes: dict[str, int]


@dataclass(frozen=True)
class MatchRow(Record):
    """One side of full matches between two players (a two-player task's final match)."""

    policy: str
    opponent: str
    matches: int
    matches_won: int
    score: int  # the task's match score over all matches (tetherball: the rope's windings)
    hit_rate: float  # the side's turns that it played well (tetherball: hits), 0..1
    turns: int

    def check(self) -> None:
        if not 0 <= self.matches_won <= self.matches or self.turns < 0 or self.score < 0:
            raise DecodeError("schema", f"match row {self} counts are inconsistent")
        if not 0.0 <= self.hit_rate <= 1.0:
            raise DecodeError("schema", f"match row hit_rate {self.hit_rate} is not in [0, 1]")


STATS_ROLES = ("actor", "evaluator")


@dataclass(frozen=True)
class ServiceStats(Record):
    """What one actor or evaluator instance counted on one job: its drops, and for an actor
    the episode summaries it sent (so the API can tell whether its curve is complete)."""

    kind: ClassVar[str] = "stats"
    job_id: str
    role: Annotated[str, OneOf(STATS_ROLES, "stats role")]  # the learner reports in its status
    instance_id: str
    seq: int
    dropped: dict[str, dict[str, int]]  # channel (the key's kind) -> reason -> count
    episodes_sent: int = 0  # actor: episode summaries sent on this job by this instance

    def check(self) -> None:
        if self.episodes_sent < 0:
            raise DecodeError("schema", "episodes_sent is negative")


EVALUATION_PHASES = ("periodic", "final")


@dataclass(frozen=True)
class Evaluation(Record):
    """Evaluator result: ``periodic`` for the current weights, ``final`` for the closing match."""

    kind: ClassVar[str] = "evaluation"
    job_id: str
    evaluator_id: str
    seq: int
    phase: Annotated[str, OneOf(EVALUATION_PHASES, "evaluation phase")]
    weights_version: int
    env_steps: int  # learner env steps when the evaluated weights were published
    rows: tuple[EvaluationRow, ...]
    # Final phase of a two-player task with evaluation.final_matches: full matches of the
    # learned policy against each baseline, a row per side. Absent from older senders' maps.
    matches: Annotated[tuple[MatchRow, ...], MAY_BE_ABSENT] = ()


Message = (
    TransitionBatch
    | EpisodeSummary
    | Weights
    | WeightsDelta
    | JobSpec
    | Control
    | LearnerStatus
    | Evaluation
    | ServiceStats
)

MESSAGE_TYPES: dict[str, Any] = {cls.kind: cls for cls in get_args(Message)}
for _cls in MESSAGE_TYPES.values():
    wire_fields(_cls)  # a field declared with no wire form fails here, on import

# Who sent a message, where its map says so: a receiver counts the sequence number of a
# refused message as used (see DecodeError.header).
_HEADER_FIELDS = ("job_id", "actor_id", "run_id", "seq")


def encode_message(message: Message) -> bytes:
    """Encode a message with its schema version and kind: a transition batch as a frame
    (:mod:`shared.bus.frame`), every other message as a msgpack map."""
    if isinstance(message, TransitionBatch):
        return _encode_transition_frame(message)
    return encode_message_map(message)


def encode_message_map(message: Message) -> bytes:
    """A message as a msgpack map (a transition batch too: receivers take both forms)."""
    return pack({"v": SCHEMA_VERSION, "kind": message.kind, **message.to_map()})


_FRAME_IDENTITY = frozenset(["v", "kind", *_HEADER_FIELDS])


def _encode_transition_frame(batch: TransitionBatch) -> bytes:
    clash = batch.extras_named_like_columns()
    if clash:
        raise ValueError(f"extras named like a column: {clash}")
    identity = {"v": SCHEMA_VERSION, "kind": batch.kind}
    identity.update((name, getattr(batch, name)) for name in _HEADER_FIELDS)
    return encode_frame(identity, batch.columns())


def transition_layouts(capacity: int = 64) -> LayoutCache:
    """A receiver's cache of the transition frame layouts it has checked (pass it to
    :func:`decode_message`): a known layout is not checked again."""
    return LayoutCache(check_transition_columns, capacity)


def _decode_transition_frame(
    payload: bytes, layouts: LayoutCache | None
) -> tuple[TransitionBatch, Layout]:
    identity, layout, data_at = split_frame(payload)
    version = identity.get("v")
    if version != SCHEMA_VERSION:
        raise DecodeError("version", f"schema version {version!r}, this build speaks 1")
    try:
        if identity.keys() != _FRAME_IDENTITY or identity["kind"] != TransitionBatch.kind:
            raise DecodeError(
                "schema", f"a frame's identity must be the map {sorted(_FRAME_IDENTITY)}"
            )
        job_id, actor_id, run_id, seq = (identity[k] for k in _HEADER_FIELDS)
        if type(job_id) is not str or type(actor_id) is not str or type(run_id) is not str:
            raise DecodeError("schema", "job_id, actor_id and run_id must be str")
        if type(seq) is not int:
            raise DecodeError("schema", "seq must be int")
        cache = layouts if layouts is not None else transition_layouts(1)
        checked = cache.get(layout)
        columns = read_columns(payload, checked, data_at)
    except DecodeError as exc:
        exc.header = {k: identity[k] for k in _HEADER_FIELDS if k in identity}
        raise
    extras = {name: column for name, column in columns.items() if name not in _ARRAY_NAMES}
    batch = TransitionBatch(  # positional, in field order: a third of the cost of keywords
        job_id,
        actor_id,
        run_id,
        seq,
        columns["obs"],
        columns["action"],
        columns["reward"],
        columns["next_obs"],
        columns["terminated"],
        columns["truncated"],
        columns["episode_id"],
        columns["step_index"],
        columns["policy_version"],
        extras,
    )
    return batch, checked


def decode_transitions(
    payload: bytes, layouts: LayoutCache, max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
) -> tuple[TransitionBatch, Layout | None]:
    """A transition batch in either form, as :func:`decode_message` decodes it, and for a
    frame the layout it was read with: a receiver may keep its own notes on each layout (the
    learner checks its job's schema once per layout)."""
    if not is_frame(payload):
        return decode_message(payload, TransitionBatch, max_bytes), None
    if len(payload) > max_bytes:
        raise DecodeError("too_large", f"{len(payload)} bytes > limit {max_bytes}")
    return _decode_frame(payload, layouts)


def _decode_frame(payload: bytes, layouts: LayoutCache | None) -> tuple[TransitionBatch, Layout]:
    try:
        return _decode_transition_frame(payload, layouts)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError("schema", f"transitions frame: {exc}") from None


def decode_message(
    payload: bytes,
    expected: type[Message] | tuple[type[Message], ...] | None = None,
    max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    layouts: LayoutCache | None = None,
) -> Any:
    """Decode and validate a payload; raises ``DecodeError`` (never anything else) on bad input.

    The version is checked before anything else: a message of another schema version is
    ``version`` whatever its fields, not ``schema``. A transition frame's layout is looked up
    in ``layouts`` (:func:`transition_layouts`), checked and kept there when new.
    """
    allowed = expected if isinstance(expected, tuple) else (expected,)
    if is_frame(payload):
        if len(payload) > max_bytes:
            raise DecodeError("too_large", f"{len(payload)} bytes > limit {max_bytes}")
        if expected is not None and TransitionBatch not in allowed:
            raise DecodeError("schema", "kind 'transitions' (a frame) not expected here")
        return _decode_frame(payload, layouts)[0]
    obj = unpack(payload, max_bytes)
    version = obj.get("v")
    if version != SCHEMA_VERSION:
        raise DecodeError("version", f"schema version {version!r}, this build speaks 1")
    kind = obj.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError("schema", f"unknown kind {kind!r}")
    if expected is not None:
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
