"""The wire format, byte for byte: every message kind, encoded, against bytes recorded earlier.

The bytes in ``tests/golden/wire/<case>.bin`` were recorded from the encoder as it stood before
the schema was declared once in code, so a change to the codec that moves a single byte (field
order, an int sent as a float, a default no longer sent) fails here. Each kind has one message
with every field set and one that leaves its optional fields at their defaults, as a msgpack
map (the form every kind has; a receiver still takes transitions so). The transitions frame,
the form senders use for transitions since the frame came, has its own two recordings
(``transitions_frame_*``).

Record again (only for a deliberate protocol change, with a new schema version):
``.venv/bin/python -m tests.test_wire_golden``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from shared.bus.codec import arrays_digest
from shared.bus.messages import (
    Control,
    EpisodeSummary,
    Evaluation,
    EvaluationRow,
    JobSpec,
    LearnerStatus,
    MatchRow,
    ServiceStats,
    TransitionBatch,
    Weights,
    WeightsDelta,
    decode_message,
    encode_message,
    encode_message_map,
)

WIRE = Path(__file__).parent / "golden" / "wire"

ROW = EvaluationRow("learned", 10, 480.5, 12.25, 480.5, 0.9, {"balanced": 9, "fell": 1})
MATCHES = (
    MatchRow("analytical", "learned", 25, 8, 16, 0.848, 178),
    MatchRow("learned", "analytical", 25, 16, 21, 0.868, 174),
)
SPEC = JobSpec(
    "job-1",
    {
        "name": "cartpole-ppo",
        "seed": 2**62,
        "budget": {"env_steps": 10_000, "wall_s": 60.5},
        "tags": ["a", "b"],
        "flags": {"obs_norm": True, "none": None},
    },
)


def _transitions(action: np.ndarray, extras: dict[str, np.ndarray]) -> TransitionBatch:
    return TransitionBatch(
        job_id="job-1",
        actor_id="actor-1",
        run_id="run1",
        seq=7,
        obs=np.arange(6, dtype=np.float32).reshape(3, 2),
        action=action,
        reward=np.array([1.0, -0.5, 0.25], np.float32),
        next_obs=np.arange(6, 12, dtype=np.float32).reshape(3, 2),
        terminated=np.array([False, False, True]),
        truncated=np.zeros(3, bool),
        episode_id=np.array([4, 4, 4], np.int64),
        step_index=np.arange(3, dtype=np.int64),
        policy_version=np.full(3, 2, np.int64),
        extras=extras,
    )


PARAMS = {
    "pi/w0": np.arange(8, dtype=np.float32).reshape(4, 2),
    "pi/b0": np.array([0.5, -0.5], np.float32),
    "q/table": np.array([[1, 2], [3, 4]], np.int64),
}
META = {"family": "mlp", "hidden_sizes": [64, 64], "nested": {"a": [1, 2.5, None, True]}}

# name -> message; the minimal ones leave every field with a default at it.
CASES: dict[str, Any] = {
    "transitions_full": _transitions(
        np.array([0, 1, 1], np.int64),
        {"logp": np.full(3, -0.69, np.float32), "value": np.array([0.1, 0.2, 0.3], np.float32)},
    ),
    "transitions_minimal": _transitions(np.linspace(-1, 1, 6, dtype=np.float32).reshape(3, 2), {}),
    "episode": EpisodeSummary(
        "job-1", "actor-1", "run1", 3, 2, 37.5, 37, "fell", False, True, 3, 120
    ),
    "weights_full": Weights("job-1", "learner-1", 5, 4, PARAMS, META, arrays_digest(PARAMS)),
    "weights_minimal": Weights("job-1", "learner-1", 0, 1, {}, {}),
    "weights_delta_full": WeightsDelta(
        "job-1", "learner-1", 6, 5, 4, {"q/table": PARAMS["q/table"]}, META, ""
    ),
    "weights_delta_minimal": WeightsDelta("job-1", "learner-1", 0, 2, 1, {}, {}),
    "job": SPEC,
    "control_full": Control("job-1", "start", "requested", SPEC),
    "control_minimal": Control("job-1", "stop"),
    "status_full": LearnerStatus(
        "job-1",
        "l1",
        3,
        "failed",
        100,
        4,
        2,
        2,
        {"stale": 3, "schema": 1},
        {"losses/v": 0.5, "charts/return": 12.0},
        "diverged",
    ),
    "status_minimal": LearnerStatus("job-1", "l1", 0, "starting", 0, 0, 0, 0, {}, {}),
    "evaluation_full": Evaluation("job-1", "e1", 1, "final", 4, 1000, (ROW,), MATCHES),
    "evaluation_minimal": Evaluation("job-1", "e1", 0, "periodic", 4, 1000, (ROW,)),
    "stats_full": ServiceStats(
        "job-1", "actor", "actor-1", 9, {"weights": {"stale": 2, "checksum": 1}}, 12
    ),
    "stats_minimal": ServiceStats("job-1", "evaluator", "e1", 0, {}),
}


FRAME_CASES = {
    "transitions_frame_full": CASES["transitions_full"],
    "transitions_frame_minimal": CASES["transitions_minimal"],
}


def _expected(message: Any) -> Any:
    """What the receiver holds: a sha256 left empty by the sender is filled in on the wire."""
    if isinstance(message, (Weights, WeightsDelta)) and not message.sha256:
        return dataclasses.replace(message, sha256=arrays_digest(message.params))
    return message


def assert_same(got: Any, want: Any, where: str = "") -> None:
    """Equal field by field; arrays by value, dtype and shape."""
    if isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray), where
        assert got.dtype == want.dtype and got.shape == want.shape, where
        np.testing.assert_array_equal(got, want, err_msg=where)
    elif dataclasses.is_dataclass(want) and not isinstance(want, type):
        assert type(got) is type(want), where
        for f in dataclasses.fields(want):
            assert_same(getattr(got, f.name), getattr(want, f.name), f"{where}.{f.name}")
    elif isinstance(want, dict):
        assert isinstance(got, dict) and list(got) == list(want), where
        for key in want:
            assert_same(got[key], want[key], f"{where}[{key!r}]")
    elif isinstance(want, (list, tuple)):
        assert type(got) is type(want) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same(g, w, f"{where}[{i}]")
    else:
        assert type(got) is type(want) and got == want, f"{where}: {got!r} != {want!r}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_map_encoding_is_byte_identical_to_the_recorded_bytes(name):
    assert encode_message_map(CASES[name]) == (WIRE / f"{name}.bin").read_bytes()


@pytest.mark.parametrize("name", sorted(FRAME_CASES))
def test_a_transition_frame_is_byte_identical_to_the_recorded_bytes(name):
    assert encode_message(FRAME_CASES[name]) == (WIRE / f"{name}.bin").read_bytes()


@pytest.mark.parametrize("name", sorted(CASES) + sorted(FRAME_CASES))
def test_the_recorded_bytes_decode_to_the_message(name):
    decoded = decode_message((WIRE / f"{name}.bin").read_bytes())
    assert_same(decoded, _expected({**CASES, **FRAME_CASES}[name]), name)


def test_every_kind_has_a_recorded_message():
    from shared.bus.messages import MESSAGE_TYPES

    assert {message.kind for message in CASES.values()} == set(MESSAGE_TYPES)
    assert {path.stem for path in WIRE.glob("*.bin")} == set(CASES) | set(FRAME_CASES)


def test_the_rows_alone_encode_as_inside_an_evaluation():
    """``EvaluationRow.to_map`` and ``MatchRow.to_map`` also feed the API's store and reports."""
    body = msgpack.unpackb((WIRE / "evaluation_full.bin").read_bytes())
    assert [ROW.to_map()] == body["rows"]
    assert [row.to_map() for row in MATCHES] == body["matches"]


def record() -> None:
    WIRE.mkdir(parents=True, exist_ok=True)
    for name, message in CASES.items():
        (WIRE / f"{name}.bin").write_bytes(encode_message_map(message))
        print(f"recorded {name}.bin")
    for name, message in FRAME_CASES.items():
        (WIRE / f"{name}.bin").write_bytes(encode_message(message))
        print(f"recorded {name}.bin")


if __name__ == "__main__":
    record()
