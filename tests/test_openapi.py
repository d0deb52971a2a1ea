"""The OpenAPI document tells the truth: every status and media type the API answers is declared,
every error is an ``ErrorPublic``, request bodies are capped, and schemathesis, driving the live
app from the document with all of its checks, finds nothing the document does not say."""

from __future__ import annotations

import asyncio
import collections
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
import schemathesis.engine
from fastapi.testclient import TestClient
from schemathesis.engine import events
from schemathesis.python import asgi

from services.api.app import create_app
from services.api.schemas import ErrorPublic
from services.api.store import Store
from services.common.settings import Settings, load_settings
from shared.bus import keys
from shared.bus.memory import InMemoryBus
from tests.test_api import AUTH, TOKEN, check_algorithm, experiment

LIMIT = 4096  # a small body limit, so that the over-limit bodies stay small
MAX_EXAMPLES = 50  # per operation in the fuzzing phase: the schemathesis run takes about 10 s
STATEFUL_STEPS = 10  # calls in a stateful scenario at most
SEED = 20240601  # the same cases on every run


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    store = Store(tmp_path / "zenrl.db")
    yield store
    store.close()


@pytest.fixture
def client(store: Store) -> Iterator[TestClient]:
    settings = Settings(api_token=TOKEN, api_max_body_bytes=LIMIT)
    app = create_app(settings, _bus(), store, algorithm_check=check_algorithm)
    with TestClient(app) as client:  # the lifespan: the bus bridge runs
        yield client


def _bus() -> InMemoryBus:
    """A bus with a listener for control messages, as the services are: without one, each start
    waits half a second for a subscriber."""
    bus = InMemoryBus()
    bus.subscribe(keys.control("*"), lambda key, data: None)
    return bus


def _error(response: Any, status: int) -> str:
    assert response.status_code == status, response.text
    return ErrorPublic.model_validate(response.json()).detail


# -- the document -------------------------------------------------------------------------------
def test_the_document_declares_what_each_route_answers(client: TestClient) -> None:
    document = client.get("/openapi.json").json()
    codes = {
        (method.upper(), path): set(operation["responses"])
        for path, operations in document["paths"].items()
        for method, operation in operations.items()
    }
    assert codes == {
        ("POST", "/jobs"): {"201", "400", "401", "413", "422"},
        ("GET", "/jobs"): {"200"},
        ("GET", "/jobs/{job_id}"): {"200", "404"},
        ("GET", "/jobs/{job_id}/curve"): {"200", "404", "422"},
        ("GET", "/jobs/{job_id}/metrics"): {"200", "404"},
        ("GET", "/jobs/{job_id}/actors"): {"200", "404"},
        ("GET", "/jobs/{job_id}/policy"): {"200", "404"},
        ("GET", "/curves/aggregate"): {"200", "404", "422"},
        ("POST", "/jobs/{job_id}/stop"): {"200", "401", "404", "409", "413"},
        ("GET", "/healthz"): {"200", "503"},
    }
    error = {"$ref": "#/components/schemas/ErrorPublic"}
    for (method, path), declared in codes.items():
        operation = document["paths"][path][method.lower()]
        for code in declared - {"200", "201", "503"}:
            assert operation["responses"][code]["content"] == {
                "application/json": {"schema": error}
            }
    assert "HTTPValidationError" not in json.dumps(document)
    assert document["components"]["schemas"]["ErrorPublic"]["properties"]["detail"]["type"] == (
        "string"
    )

    curve = document["paths"]["/jobs/{job_id}/curve"]["get"]["responses"]["200"]["content"]
    assert curve["application/json"]["schema"] == {"$ref": "#/components/schemas/CurvePublic"}
    assert curve["text/csv"]["schema"] == {"type": "string"}
    policy = document["paths"]["/jobs/{job_id}/policy"]["get"]["responses"]["200"]["content"]
    assert policy == {"application/octet-stream": {"schema": {"type": "string"}}}

    schemas = document["components"]["schemas"]
    submitted = schemas["JobCreate"]["properties"]["experiment"]
    assert submitted["additionalProperties"] is False
    assert {"name", "task", "algorithm", "budget"} <= set(submitted["required"])
    assert "cartpole" in submitted["properties"]["task"]["enum"]
    assert submitted["properties"]["budget"] == {"$ref": "#/components/schemas/BudgetSection-Input"}
    env_steps = schemas["BudgetSection-Input"]["properties"]["env_steps"]
    # int64, as the bus carries it, with its bounds written exactly: not 9.223372036854776e+18
    assert (env_steps["exclusiveMinimum"], env_steps["exclusiveMaximum"]) == (0, 2**63)
    assert '"exclusiveMaximum":9223372036854775808' in client.get("/openapi.json").text
    task_args = submitted["properties"]["task_args"]["additionalProperties"]
    assert task_args == {"$ref": "#/components/schemas/TableValue6"}  # 8 levels in all
    assert schemas["TableValue0"]["anyOf"][-3]["maxItems"] == 0
    assert "budget" in schemas["JobPublic"]["properties"]["experiment"]["properties"]


# -- errors are ErrorPublic, with the declared status ----------------------------------------------
def test_a_malformed_body_is_a_one_line_422(client: TestClient) -> None:
    as_json = {**AUTH, "Content-Type": "application/json"}
    broken = client.post("/jobs", content=b'{"experiment": ', headers=as_json)
    assert _error(broken, 422).startswith("body: JSON decode error")
    unknown = client.post("/jobs", json={"experiment": experiment(), "sead": 1}, headers=AUTH)
    assert _error(unknown, 422) == "sead: Extra inputs are not permitted"
    nested = client.post("/jobs", json={"experiment": [1]}, headers=AUTH)
    assert _error(nested, 422).startswith("experiment: Input should be a valid dictionary")
    assert _error(client.post("/jobs", headers=AUTH), 422) == "body: Field required"
    bad = experiment()
    bad["budget"]["env_steps"] = "5"  # JSON's types: a string is no integer, whatever it holds
    detail = _error(client.post("/jobs", json={"experiment": bad}, headers=AUTH), 422)
    assert detail == "experiment.budget.env_steps: Input should be a valid integer"
    bad["budget"]["env_steps"] = 5.0  # but 5.0 is one, as in a JSON Schema
    assert client.post("/jobs", json={"experiment": bad}, headers=AUTH).status_code == 201
    overridden = {"experiment": experiment(), "seed": True}
    detail = _error(client.post("/jobs", json=overridden, headers=AUTH), 422)
    assert detail == "seed: Input should be a valid integer"


def test_a_bad_query_parameter_is_a_one_line_422(client: TestClient) -> None:
    job_id = client.post("/jobs", json={"experiment": experiment()}, headers=AUTH).json()["id"]
    detail = _error(client.get(f"/jobs/{job_id}/curve", params={"format": "xml"}), 422)
    assert detail.startswith("query.format: Input should be 'json' or 'csv'")


def test_other_errors_are_error_public_too(client: TestClient) -> None:
    assert _error(client.post("/jobs", json={"experiment": experiment()}), 401)
    assert _error(client.get("/jobs/nope"), 404) == "no job 'nope'"
    job_id = client.post("/jobs", json={"experiment": experiment()}, headers=AUTH).json()["id"]
    client.post(f"/jobs/{job_id}/stop", headers=AUTH)
    assert "stopped" in _error(client.post(f"/jobs/{job_id}/stop", headers=AUTH), 409)


def test_a_body_over_the_limit_is_413_with_or_without_content_length(client: TestClient) -> None:
    body = json.dumps({"experiment": {**experiment(), "task_args": {"pad": "x" * LIMIT}}})
    as_json = {**AUTH, "Content-Type": "application/json"}
    declared = client.post("/jobs", content=body, headers=as_json)
    assert _error(declared, 413) == f"request body over {LIMIT} bytes"
    assert "content-length" in {k.lower() for k in declared.request.headers}

    def chunks() -> Iterator[bytes]:  # a generator body goes chunked, with no Content-Length
        data = body.encode()
        for start in range(0, len(data), 1000):
            yield data[start : start + 1000]

    streamed = client.post("/jobs", content=chunks(), headers=as_json)
    assert "content-length" not in {k.lower() for k in streamed.request.headers}
    assert _error(streamed, 413) == f"request body over {LIMIT} bytes"
    assert client.get("/jobs").json() == []

    small = client.post("/jobs", json={"experiment": experiment()}, headers=AUTH)
    assert small.status_code == 201, small.text


def test_a_streamed_body_is_read_no_further_than_the_limit(store: Store) -> None:
    """Chunks without end and no Content-Length: 413 once they add up to more than the limit."""
    app = create_app(Settings(api_token=TOKEN, api_max_body_bytes=LIMIT), _bus(), store)
    chunks_read = 0
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        nonlocal chunks_read
        chunks_read += 1
        return {"type": "http.request", "body": b" " * 1000, "more_body": True}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    headers = [
        (b"content-type", b"application/json"),
        (b"authorization", AUTH["Authorization"].encode()),
    ]
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/jobs",
        "raw_path": b"/jobs",
        "query_string": b"",
        "root_path": "",
        "headers": headers,
        "client": ("client", 1),
        "server": ("api", 80),
    }
    asyncio.run(app(scope, receive, send))
    assert chunks_read == LIMIT // 1000 + 1
    assert sent[0]["status"] == 413
    body = b"".join(message.get("body", b"") for message in sent[1:])
    assert json.loads(body) == {"detail": f"request body over {LIMIT} bytes"}


def test_the_body_limit_is_a_setting() -> None:
    assert Settings().api_max_body_bytes == 1_048_576
    assert load_settings({"ZENRL_API_MAX_BODY_BYTES": "2048"}).api_max_body_bytes == 2048


# -- schemathesis ---------------------------------------------------------------------------------
# Every check schemathesis has, max_response_time included (it needs a limit to run at all).
ALL_CHECKS = {
    "not_a_server_error",
    "status_code_conformance",
    "content_type_conformance",
    "response_schema_conformance",
    "response_headers_conformance",
    "positive_data_acceptance",
    "negative_data_rejection",
    "use_after_free",
    "ensure_resource_availability",
    "missing_required_header",
    "ignored_auth",
    "object_level_authorization",
    "unsupported_method",
    "allow_header_conformance",
    "max_response_time",
}
# negative_data_rejection's default statuses: schemathesis.config._checks, not exported
REJECTIONS = ["400", "401", "403", "404", "405", "406", "409", "415", "422", "428", "429", "5xx"]


def _actors_min_within_count(_: schemathesis.HookContext, case: schemathesis.Case) -> Any:
    """Teaches the generator the rules of a valid experiment that a JSON Schema cannot state
    (the document says them in words): actors.min <= actors.count, and <= the override of it;
    a job's evaluation seeds stay out of the report range."""
    body = case.body
    experiment = body.get("experiment") if isinstance(body, dict) else None
    if (
        case.meta is None
        or not case.meta.generation.mode.is_positive
        or not isinstance(experiment, dict)
    ):
        return case  # a negative case stays as it was made: invalid
    actors = experiment.get("actors")
    if isinstance(actors, dict):
        counts = [n for n in (actors.get("count", 2), body.get("actors")) if n is not None]
        actors["min"] = min(actors.get("min", 1), *counts)
    # and the other (said in evaluation.seed's description), with or without an actors
    # section: a job's evaluation never plays report seeds, 2,000,000 to 2,999,999
    evaluation = experiment.get("evaluation")
    if isinstance(evaluation, dict):
        counts = (("episodes", 10), ("final_episodes", 25), ("final_matches", 0))
        played = max(int(evaluation.get(key, default)) for key, default in counts)
        seed = evaluation.get("seed", 1_000_000)
        if seed <= 2_999_999 and seed + played > 2_000_000:
            evaluation["seed"] = 3_000_000  # above every range: no report seed however many
    return case


def _describe(check: Any, interaction: Any) -> str:
    failure = check.failure_info.failure
    request, response = interaction.request, interaction.response
    answer = f"{response.status_code} {response.content[:300]!r}" if response else "no response"
    sent = f"{request.method} {request.uri} {request.body!r:.2000}"
    return f"{check.name}: {failure.title}: {failure.message}\n  {sent}\n  -> {answer}"


def test_schemathesis_finds_nothing_that_the_document_does_not_say(store: Store) -> None:
    """The whole run (examples, coverage, fuzzing, stateful) over the live app with every check.

    The app has no algorithm check: its document cannot list the learner's algorithms, so a
    schema-valid experiment with an unknown one would get a 422 that the schema does not predict.
    """
    # The body limit as deployed: no schema-valid experiment comes near it (a small one would
    # answer 413 to bodies that the document allows).
    app = create_app(Settings(api_token=TOKEN), _bus(), store)
    config = schemathesis.Config.from_dict(
        {
            "headers": {"Authorization": f"Bearer {TOKEN}"},
            "seed": SEED,
            "generation": {"max-examples": MAX_EXAMPLES, "database": "none"},
            "phases": {"stateful": {"max-steps": STATEFUL_STEPS}},
            "checks": {
                "max_response_time": 5.0,
                # A body over the limit is refused before it is read (413): a rejection too.
                "negative_data_rejection": {"expected-statuses": [*REJECTIONS, "413"]},
            },
            "cache": {"enabled": False},  # nothing written to the working tree
            # A job that exists has no policy file until its learner checkpoints: that 404 is
            # the documented answer, not a created job gone missing, which this check takes
            # every 404 after a POST /jobs for.
            "operations": [
                {
                    "include-path": "/jobs/{job_id}/policy",
                    "checks": {"ensure_resource_availability": {"enabled": False}},
                }
            ],
        }
    )
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config)
    schema.hook("map_case")(_actors_min_within_count)
    ran: collections.Counter[str] = collections.Counter()
    failures: list[str] = []
    try:
        for event in schemathesis.engine.from_schema(schema).execute():
            if isinstance(event, events.ScenarioFinished):
                for case_id, checks in event.recorder.checks.items():
                    for check in checks:
                        ran[check.name] += 1
                        if check.failure_info is not None:
                            failures.append(_describe(check, event.recorder.interactions[case_id]))
            elif isinstance(event, events.NonFatalError | events.FatalError):
                failures.append(f"{type(event).__name__}: {getattr(event, 'info', event)}")
    finally:
        asgi.shutdown_lifespans()  # schemathesis ran the app's lifespan: the bus bridge stops
    assert not failures, "\n".join(failures)
    assert set(ran) == ALL_CHECKS, ran
