"""Codec round trips and the rejection of every malformed case, each filed under its reason."""

from __future__ import annotations

import math
import warnings

import msgpack
import numpy as np
import pytest

from shared.bus.codec import DecodeError, decode_array, encode_array, pack
from shared.bus.messages import (
    SCHEMA_VERSION,
    Control,
    EpisodeSummary,
    Evaluation,
    EvaluationRow,
    JobSpec,
    LearnerStatus,
    MatchRow,
    TransitionBatch,
    Weights,
    decode_message,
    encode_message,
)
from shared.bus.schema import first_nonfinite


def transition_batch(n: int = 5, obs_dim: int = 8, **changes) -> TransitionBatch:
    rng = np.random.default_rng(0)
    fields = dict(
        job_id="job-1",
        actor_id="actor-1",
        run_id="run1",
        seq=7,
        obs=rng.normal(size=(n, obs_dim)).astype(np.float32),
        action=rng.integers(0, 2, size=n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, obs_dim)).astype(np.float32),
        terminated=np.array([False] * (n - 1) + [True]),
        truncated=np.zeros(n, bool),
        episode_id=np.zeros(n, np.int64),
        step_index=np.arange(n, dtype=np.int64),
        policy_version=np.full(n, 3, np.int64),
        extras={"logp": np.full(n, -0.69, np.float32)},
    )
    fields.update(changes)
    return TransitionBatch(**fields)


def weights() -> Weights:
    return Weights(
        job_id="job-1",
        learner_id="learner-1",
        seq=0,
        version=4,
        params={"pi/w0": np.ones((4, 2), np.float32), "pi/b0": np.zeros(2, np.float32)},
        meta={"family": "mlp", "hidden_sizes": [64, 64], "nested": {"a": [1, 2.5, None]}},
    )


ROW = EvaluationRow("learned", 10, 480.5, 12.0, 480.5, 0.9, {"balanced": 9, "fell": 1})
MESSAGES = [
    transition_batch(),
    EpisodeSummary("job-1", "actor-1", "run1", 0, 2, 37.0, 37, "fell", False, True, 3, 120),
    weights(),
    JobSpec("job-1", {"name": "x", "budget": {"env_steps": 10}}),
    Control("job-1", "start", "", JobSpec("job-1", {"name": "x"})),
    Control("job-1", "stop", "user"),
    LearnerStatus("job-1", "l1", 3, "running", 100, 4, 2, 2, {"stale": 3}, {"losses/v": 0.5}),
    Evaluation("job-1", "e1", 0, "final", 4, 1000, (ROW,)),
    Evaluation(
        "job-1",
        "e1",
        1,
        "final",
        4,
        1000,
        (ROW,),
        (
            MatchRow("analytical", "learned", 25, 8, 16, 0.848, 178),
            MatchRow("learned", "analytical", 25, 16, 21, 0.868, 174),
        ),
    ),
]


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: m.kind)
def test_round_trip(message):
    decoded = decode_message(encode_message(message))
    assert type(decoded) is type(message)
    for name, value in vars(message).items():
        got = getattr(decoded, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got, value)
            assert got.dtype == value.dtype
        elif (
            isinstance(value, dict) and value and isinstance(next(iter(value.values())), np.ndarray)
        ):
            assert set(got) == set(value)
            for key in value:
                np.testing.assert_array_equal(got[key], value[key])
        elif name != "sha256":
            assert got == value, name


def reason_of(payload: bytes, **kwargs) -> str:
    with pytest.raises(DecodeError) as info:
        decode_message(payload, **kwargs)
    return info.value.reason


def mutate(message, **changes) -> bytes:
    body = {"v": SCHEMA_VERSION, "kind": message.kind, **message.to_map()}
    body.update(changes)
    return pack(body)


def test_an_evaluation_without_matches_decodes_and_bad_match_rows_are_dropped():
    final = MESSAGES[-1]
    body = final.to_map()
    del body["matches"]  # a sender from before the field: no matches
    assert decode_message(pack({"v": SCHEMA_VERSION, "kind": "evaluation", **body})).matches == ()
    good = final.matches[1].to_map()
    for bad, reason in [
        ({**good, "matches_won": 26}, "schema"),  # more wins than matches
        ({**good, "hit_rate": 1.5}, "schema"),
        ({**good, "hit_rate": float("nan")}, "nonfinite"),
        ({k: v for k, v in good.items() if k != "opponent"}, "schema"),
    ]:
        assert reason_of(mutate(final, matches=[bad])) == reason, bad
    assert reason_of(mutate(final, matches={"a": 1})) == "schema"


def test_garbage_bytes():
    assert reason_of(b"\xc1\xff\x00garbage") == "garbage"
    assert reason_of(b"") == "garbage"
    assert reason_of(msgpack.packb([1, 2, 3])) == "garbage"


def test_wrong_schema_version():
    assert reason_of(mutate(transition_batch(), v=99)) == "version"
    assert reason_of(mutate(transition_batch(), v=None)) == "version"


def test_unknown_kind_and_unexpected_kind():
    assert reason_of(mutate(transition_batch(), kind="nope")) == "schema"
    payload = encode_message(next(m for m in MESSAGES if m.kind == "episode"))
    assert reason_of(payload, expected=TransitionBatch) == "schema"


def test_missing_and_mistyped_fields():
    body = {"v": 1, "kind": "transitions", **transition_batch().to_map()}
    del body["reward"]
    assert reason_of(pack(body)) == "schema"
    assert reason_of(mutate(transition_batch(), seq="7")) == "schema"
    assert reason_of(mutate(transition_batch(), seq=True)) == "schema"


def test_wrong_shapes():
    batch = transition_batch()
    short = encode_array(np.zeros(3, np.float32))
    assert reason_of(mutate(batch, reward=short)) == "shape"
    lying = dict(encode_array(batch.obs), shape=[5, 9])
    assert reason_of(mutate(batch, obs=lying)) == "shape"
    assert reason_of(mutate(batch, next_obs=encode_array(np.zeros((5, 3), np.float32)))) == "shape"


def test_nan_and_inf_rejected():
    reward = np.array([0, 1, math.nan, 0, 0], np.float32)
    assert reason_of(encode_message(transition_batch(reward=reward))) == "nonfinite"
    obs = np.full((5, 8), np.inf, np.float32)
    assert reason_of(encode_message(transition_batch(obs=obs))) == "nonfinite"
    episode = EpisodeSummary("j", "a", "r", 0, 0, math.nan, 1, "x", False, True, 0, 1)
    assert reason_of(encode_message(episode)) == "nonfinite"


def test_finiteness_check_is_exact():
    """The one-dot-product test of each column: huge finite values (whose squares overflow)
    pass, a single NaN or inf anywhere fails, and it says which column; no warning either way."""
    huge = np.full((5, 8), 3e38, np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        decoded = decode_message(encode_message(transition_batch(obs=huge, next_obs=huge)))
        assert float(decoded.obs.max()) == pytest.approx(3e38)
        for bad in (math.nan, math.inf, -math.inf):
            next_obs = np.zeros((5, 8), np.float32)
            next_obs[3, 7] = bad
            with pytest.raises(DecodeError, match="next_obs holds NaN or inf"):
                decode_message(encode_message(transition_batch(next_obs=next_obs)))
        action = np.array([[0.5], [1e200], [0.0], [math.nan], [1.0]])
        assert first_nonfinite([("ints", np.arange(3)), ("action", action)]) == "action"
        assert first_nonfinite([("empty", np.zeros((0, 4), np.float32))]) is None


def test_too_large():
    payload = encode_message(transition_batch(n=1000))
    assert reason_of(payload, max_bytes=len(payload) - 1) == "too_large"


def test_weights_checksum_verified():
    body = weights().to_map()
    body["params"]["pi/b0"] = encode_array(np.ones(2, np.float32))  # tampered after hashing
    assert reason_of(pack({"v": 1, "kind": "weights", **body})) == "checksum"


def test_disallowed_dtype():
    arr = {"dtype": "|O", "shape": [1], "data": b"x"}
    with pytest.raises(DecodeError) as info:
        decode_array(arr, "x")
    assert info.value.reason == "schema"


def test_big_endian_is_normalised():
    arr = np.arange(4, dtype=">f4")
    decoded = decode_array(encode_array(arr), "x")
    assert decoded.dtype.str == "<f4"
    np.testing.assert_array_equal(decoded, arr)


def test_decode_never_raises_other_errors():
    """Random and truncated payloads only ever raise DecodeError."""
    rng = np.random.default_rng(1)
    good = encode_message(transition_batch())
    for i in range(300):
        if i % 2:
            payload = bytes(rng.integers(0, 256, size=int(rng.integers(0, 200)), dtype=np.uint8))
        else:
            payload = good[: int(rng.integers(0, len(good)))]
        with pytest.raises(DecodeError):
            decode_message(payload)
