"""Request and response bodies: ``JobCreate`` in, ``JobPublic`` and ``CurvePublic`` out, and
``ErrorPublic`` for every error, with the route declarations that document them."""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    Strict,
    TypeAdapter,
    ValidationError,
    WithJsonSchema,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, PydanticCustomError
from typing_extensions import TypeAliasType

from shared.bus.messages import (
    INT64_MAX,
    INT64_MIN,
    MAX_DEPTH,
    MAX_SPEC_ITEMS,
    MAX_SPEC_STRING,
    spec_problem,
)
from shared.experiment import Experiment

JobState = Literal["queued", "running", "done", "failed", "stopped"]


class ErrorPublic(BaseModel):
    """Every error the API answers, whatever its status: one line that says what is wrong."""

    detail: str = Field(description="what is wrong; a 422 names each bad field: `seed: ...`")


_ERROR_DESCRIPTIONS = {
    400: "the body is not text (UTF-8) that could be JSON",
    401: "missing or wrong bearer token",
    404: "no such job",
    409: "the job has already finished",
    413: "the request body is over the API's limit (ZENRL_API_MAX_BODY_BYTES)",
    422: "a bad body or query parameter; the detail names the field",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route that answers ``codes`` with an ``ErrorPublic``."""
    return {
        code: {"model": ErrorPublic, "description": _ERROR_DESCRIPTIONS[code]} for code in codes
    }


# A value in a free-form table of the experiment (task_args, algorithm.config) as the bus carries
# it: the limits of ``spec_problem``. A whole number is an int64; any other is finite in JSON.
# FastAPI's document holds bounds as floats, in which 2**63 - 1 is 2**63: the bound is that,
# exclusive (the app writes it back as an integer, exactly).
_Int64 = Annotated[int, Field(ge=INT64_MIN, lt=INT64_MAX + 1)]
_INT64_RANGE = {"minimum": INT64_MIN, "exclusiveMaximum": INT64_MAX + 1}
_Text = Annotated[str, Field(max_length=MAX_SPEC_STRING)]
_Float = Annotated[float, WithJsonSchema({"type": "number", "not": {"type": "integer"}})]


@functools.cache
def _table_value(levels: int) -> Any:
    """A table's value with ``levels`` more levels of lists and tables in it allowed (the bus
    takes MAX_DEPTH in all): a schema cannot count, so each level is a schema of its own."""
    inner = _table_value(levels - 1) if levels else Any
    size = MAX_SPEC_ITEMS if levels else 0  # at the last level, lists and tables are empty
    # The two ignores: ``inner`` is a type made at run time, which mypy cannot check statically.
    return TypeAliasType(
        f"TableValue{levels}",
        None
        | bool
        | _Int64
        | _Float
        | _Text
        | Annotated[list[inner], Field(max_length=size)]  # type: ignore[valid-type]
        | Annotated[dict[_Text, inner], Field(max_length=size)],  # type: ignore[valid-type]
    )


class _ExperimentSchema:
    """Keeps a field a plain table but documents it as an ``Experiment`` that the bus can carry.

    ``JobCreate.experiment`` is validated as that table (``_valid_experiment``), and
    ``JobPublic.experiment`` is the stored spec, returned as it was stored. To the model's schema
    this adds what the app checks beyond the model: the bus's limits (on both: a stored spec kept
    them) and, on input, the registry's tasks, with final matches only for two-player ones.
    """

    def __get_pydantic_json_schema__(
        self, _: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        json_schema = handler(Experiment.__pydantic_core_schema__)
        _limit(json_schema, handler, depth=0, seen=set())
        if handler.mode == "validation":
            from shared.tasks import TASKS  # local: the registry imports the task packages

            experiment = handler.resolve_ref_schema(json_schema)
            experiment["properties"]["task"]["enum"] = sorted(TASKS)
            one_player = sorted(name for name, t in TASKS.items() if t.two_player_matches is None)
            experiment["if"] = {"properties": {"task": {"enum": one_player}}}
            no_matches = {"properties": {"final_matches": {"const": 0}}}
            experiment["then"] = {"properties": {"evaluation": no_matches}}
        return json_schema


def _limit(
    node: JsonSchemaValue, handler: GetJsonSchemaHandler, depth: int, seen: set[int]
) -> None:
    """Adds the bus's limits to ``node``, ``depth`` levels into the experiment, and to what it
    holds, in place (a shared ``$defs`` entry once)."""
    node = handler.resolve_ref_schema(node)
    if id(node) in seen:
        return
    seen.add(id(node))
    kind = node.get("type")
    if kind == "integer":  # bounds that it has are all narrower than int64's
        if "minimum" not in node and "exclusiveMinimum" not in node:
            node["minimum"] = INT64_MIN
        if "maximum" not in node and "exclusiveMaximum" not in node:
            node["exclusiveMaximum"] = INT64_MAX + 1  # see _Int64
    elif kind == "number" and "anyOf" not in node and handler.mode == "validation":
        # Any finite number that is not whole, or an int64. Not on output, where it is a float:
        # -2**63 reads -9.223372036854776e+18 there, which a reader may take for less.
        node["anyOf"] = [{"not": {"type": "integer"}}, dict(_INT64_RANGE)]
    elif kind == "string":
        node["maxLength"] = min(node.get("maxLength", MAX_SPEC_STRING), MAX_SPEC_STRING)
    elif kind == "array":
        node["maxItems"] = min(node.get("maxItems", MAX_SPEC_ITEMS), MAX_SPEC_ITEMS)
    elif kind == "object" and node.get("additionalProperties") is True:  # a free-form table
        value = TypeAdapter(_table_value(MAX_DEPTH - depth - 1))  # one level deeper than it
        node["additionalProperties"] = handler(value.core_schema)
        node["propertyNames"] = {"maxLength": MAX_SPEC_STRING}
        node["maxProperties"] = MAX_SPEC_ITEMS
    for child in node.get("anyOf", []):
        _limit(child, handler, depth, seen)
    children = [*node.get("properties", {}).values()]
    if isinstance(node.get("items"), dict):
        children.append(node["items"])
    for child in children:
        _limit(child, handler, depth + 1, seen)


_EXPERIMENT_RULES = (
    "Rules that a JSON Schema cannot state answer 422 too: actors.min <= actors.count, and "
    "algorithm.config as the named algorithm's config."
)


def _valid_experiment(table: dict[str, Any]) -> dict[str, Any]:
    """``table`` if it is an experiment as its schema here says, overrides or not, else the errors,
    each naming its field: ``experiment.budget.env_steps: ...``. The route validates it again,
    overrides applied, in lax mode, which would take "5" and true for integers.

    As in a JSON Schema, a whole number is an integer however it is written, 5.0 or 1e300: one
    is held to what an integer must be (an int64 on the bus)."""
    as_schema_reads = _whole_numbers_as_ints(table)
    # JSON mode: strict, yet a list is a tuple there (experiment.evaluation.baselines)
    Experiment.model_validate_json(json.dumps(as_schema_reads), strict=True)
    problem = spec_problem(as_schema_reads)
    if problem:
        raise PydanticCustomError("bus_limit", "{problem}", {"problem": problem})
    return table


def _as_json_integer(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


def _whole_numbers_as_ints(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _whole_numbers_as_ints(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_whole_numbers_as_ints(item) for item in value]
    return _as_json_integer(value)


# An integer as JSON has it: 3 or 3.0, not "3" or true, which pydantic's lax mode takes too. The
# bounds go before it in the Annotated: after it, its schema would hold pydantic's ge and le.
_JSON_INTEGER = BeforeValidator(_as_json_integer)


class JobCreate(BaseModel):
    """A job to run: an experiment (the TOML file as JSON) and optional overrides."""

    model_config = ConfigDict(extra="forbid")
    experiment: Annotated[
        dict[str, Any], AfterValidator(_valid_experiment), _ExperimentSchema()
    ] = Field(description=f"the experiment table, as in a TOML file. {_EXPERIMENT_RULES}")
    # The bounds of the experiment fields they replace, so that the schema says so.
    seed: Annotated[int, Strict(), Field(ge=0, lt=INT64_MAX + 1), _JSON_INTEGER] | None = Field(
        default=None, description="replaces experiment.seed"
    )
    actors: Annotated[int, Strict(), Field(ge=1, le=256), _JSON_INTEGER] | None = Field(
        default=None, description="replaces experiment.actors.count"
    )

    def experiment_data(self) -> dict[str, Any]:
        """The experiment table with the overrides applied, not yet validated."""
        data = dict(self.experiment)
        if self.seed is not None:
            data["seed"] = self.seed
        if self.actors is not None:
            actors = data.get("actors", {})
            # A non-table "actors" is left as it is for the experiment schema to reject.
            if isinstance(actors, dict):
                data["actors"] = {**actors, "count": self.actors}
        return data


class EvaluationRowPublic(BaseModel):
    policy: str
    episodes: int
    mean_return: float
    ci95_return: float
    mean_length: float
    success_rate: float
    outcomes: dict[str, int]


class MatchRowPublic(BaseModel):
    policy: str
    opponent: str
    matches: int
    matches_won: int
    score: int
    hit_rate: float
    turns: int


class EvaluationPublic(BaseModel):
    phase: Literal["periodic", "final"]
    weights_version: int
    env_steps: int
    rows: list[EvaluationRowPublic]
    matches: list[MatchRowPublic] = Field(
        default_factory=list,
        description="a two-player task's final matches against each baseline, a row per side",
    )


class ServiceStatsPublic(BaseModel):
    """What one service instance counted on the job (a learner's from its status, an actor's
    or evaluator's from its ``stats`` messages), as it last reported."""

    instance_id: str
    role: Literal["learner", "actor", "evaluator"]
    dropped: dict[str, dict[str, int]] = Field(description="channel -> drop reason -> count")
    counted: dict[str, int] = Field(description="the part of its drops in the job's total")
    episodes_sent: int = Field(description="an actor's episode summaries sent on the job")
    updated_at: datetime


class PolicyFilePublic(BaseModel):
    """The policy file ``GET /jobs/{id}/policy`` serves: an encoded ``weights`` message, the
    same bytes as on the bus (``zenrl eval --policy checkpoint:FILE`` plays it)."""

    name: str = Field(description="policy-final.msgpack, or policy-v<version>.msgpack")
    final: bool = Field(description="the learner's final weights; else its latest checkpoint's")
    size_bytes: int = Field(ge=0)


class JobPublic(BaseModel):
    id: str
    name: str
    task: str
    algorithm: str
    state: JobState
    phase: str | None = Field(description="waiting, starting, training or final_evaluation")
    progress: float = Field(ge=0.0, le=1.0, description="env_steps / budget.env_steps")
    env_steps: int
    episodes: int
    updates: int
    weights_version: int
    actors_alive: list[str]
    actor_nodes: dict[str, str] = Field(
        default_factory=dict,
        description="actor id -> the machine it runs on: the host label its id names "
        "(actor-<label>-<hex>; on Ray the node's address, docs/scale-out.md)",
    )
    learners_alive: list[str]
    evaluators_alive: list[str]
    dropped: dict[str, int] = Field(
        description="drop reason -> count over the job, each bad message counted once: the "
        "API's own, the learners' and the evaluators' (docs/protocol.md)"
    )
    services: list[ServiceStatsPublic] = Field(
        default_factory=list, description="each service instance's own counts on the job"
    )
    metrics: dict[str, float | None]
    last_evaluation: EvaluationPublic | None
    final_evaluation: EvaluationPublic | None
    message: str
    policy_file: PolicyFilePublic | None = Field(
        default=None,
        description="the job's policy file where the API can read it (ZENRL_VAR_DIR/checkpoints,"
        " beside its store); null: none yet, or the learner's files are on another machine",
    )
    experiment: Annotated[dict[str, Any], _ExperimentSchema()] = Field(
        description="the experiment as validated, every default filled in"
    )
    created_at: datetime
    updated_at: datetime


_WALL_TIME = (
    "seconds from the API's receipt of the job's first result (episode or evaluation) to its "
    "receipt of this one: training time, the same for a job that waited in the queue (one "
    "taken from a service's log after an API restart counts from that restart)"
)


class EpisodePoint(BaseModel):
    env_steps: int = Field(description="sum of the lengths of the job's episodes up to this one")
    wall_time_s: float = Field(description=_WALL_TIME)
    episode_return: float
    length: int
    actor_id: str
    policy_version: int
    success: bool
    outcome: str


class EvaluationPoint(BaseModel):
    env_steps: int
    wall_time_s: float = Field(description=_WALL_TIME)
    weights_version: int
    phase: Literal["periodic", "final"]
    mean_return: float
    ci95_return: float
    success_rate: float
    policy: str


class CurvePublic(BaseModel):
    episodes: list[EpisodePoint]
    evaluations: list[EvaluationPoint]


class LearnerMetricsPoint(BaseModel):
    """The learner's metrics after one update, as its status reported them."""

    updates: int = Field(ge=0)
    env_steps: int = Field(ge=0)
    wall_time_s: float = Field(description=_WALL_TIME)
    received_at: datetime
    metrics: dict[str, float | None] = Field(
        description="namespaced, e.g. `losses/value`; null where the learner reported NaN or inf"
    )


ACTOR_RATE_WINDOW_S = 30.0  # long enough to span several episodes, short enough to be "now"


class ActorPublic(BaseModel):
    """One actor on a job: from its membership token, the episodes it sent and its counts."""

    actor_id: str
    node: str = Field(description="the host label its id names, as in JobPublic.actor_nodes")
    alive: bool = Field(description="holds the job's actor token now")
    episodes: int = Field(ge=0, description="its episodes on the job's curve")
    env_steps: int = Field(ge=0, description="the sum of their lengths")
    steps_per_s: float | None = Field(
        ge=0.0,
        description=f"env steps per second over its last {ACTOR_RATE_WINDOW_S:.0f} s of episodes "
        "(at least its last two): the steps of all but the first of them over the time from the "
        "first to the last; null with fewer than two episodes",
    )
    last_seen: datetime | None = Field(
        description="its last episode or counts that the API received; null: none yet"
    )


XAxis = Literal["env_steps", "wall_time_s"]


class RunCurvePublic(BaseModel):
    job_id: str
    values: list[float] = Field(description="its smoothed episode return at each x")


class AggregatePublic(BaseModel):
    """Several jobs' curves on one x grid, their mean and its bootstrap 95% band."""

    x_axis: XAxis
    window: int = Field(description="episodes in each job's running mean")
    resamples: int = Field(description="bootstrap resamples of the jobs behind the band")
    x: list[float] = Field(
        description="evenly spaced over the span that every job covers; empty while one has no "
        "episodes, or their spans do not meet"
    )
    runs: list[RunCurvePublic] = Field(description="each job as asked for, repeats left out")
    mean: list[float] = Field(description="the mean over the jobs at each x")
    ci95_low: list[float] = Field(description="the percentile bootstrap band, resampling jobs")
    ci95_high: list[float]


class HealthPublic(BaseModel):
    status: Literal["ok", "unavailable"]
    bridge_running: bool
    jobs_active: int
    inbox_depth: int
    dropped_unknown_job: dict[str, int] = Field(
        default_factory=dict,
        description="drop reason -> count for messages on keys that name no valid job id",
    )


def describe_errors(exc: ValidationError, prefix: str = "") -> str:
    """One line per error, each naming its field: ``budget.env_steps: Input should be ...``."""
    return _describe(exc.errors(), prefix)


def describe_request_errors(errors: Sequence[Mapping[str, Any]]) -> str:
    """``describe_errors`` for FastAPI's request errors, whose locations start with where the
    value was: ``body`` is left out (``experiment.budget.env_steps: ...``) unless it is the whole
    location, ``query`` is kept (``query.format: ...``)."""
    located = []
    for error in errors:
        loc = tuple(error["loc"])
        if error["type"] == "json_invalid":  # loc is (body, character offset)
            reason = error.get("ctx", {}).get("error", "")
            located.append({**error, "loc": ("body",), "msg": f"{error['msg']}: {reason}"})
            continue
        located.append({**error, "loc": loc[1:] if loc[:1] == ("body",) and loc[1:] else loc})
    return _describe(located)


def _describe(errors: Sequence[Mapping[str, Any]], prefix: str = "") -> str:
    lines = []
    for error in errors:
        field = ".".join([prefix, *map(str, error["loc"])] if prefix else map(str, error["loc"]))
        lines.append(f"{field}: {error['msg']}" if field else error["msg"])
    return "; ".join(lines)
