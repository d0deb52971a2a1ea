"""The transitions frame (``shared/bus/frame.py``): what it carries, what it refuses, and why.

A frame decodes to the same batch as the map form of the same message, and refuses the same
faults under the same drop reasons; every frame cut short or with a byte changed is refused
with ``DecodeError`` and nothing else; a receiver checks each layout once.
"""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np
import pytest

from shared.bus.codec import DecodeError
from shared.bus.frame import FRAME_MAGIC, LayoutCache, encode_frame, is_frame
from shared.bus.messages import (
    SCHEMA_VERSION,
    TransitionBatch,
    check_transition_columns,
    decode_message,
    encode_message,
    encode_message_map,
    transition_layouts,
)
from tests.test_messages import transition_batch


def assert_same_batch(got: TransitionBatch, want: TransitionBatch) -> None:
    assert (got.job_id, got.actor_id, got.run_id, got.seq) == (
        want.job_id,
        want.actor_id,
        want.run_id,
        want.seq,
    )
    for name, column in want.columns():
        found = got.extras[name] if name in want.extras else getattr(got, name)
        assert found.dtype == column.dtype and found.shape == column.shape, name
        np.testing.assert_array_equal(found, column, err_msg=name)
    assert set(got.extras) == set(want.extras)


def frame_parts(payload: bytes) -> tuple[dict, dict, bytes]:
    identity_len, layout_len = struct.unpack_from("<II", payload, 4)
    identity = msgpack.unpackb(payload[12 : 12 + identity_len])
    layout = msgpack.unpackb(payload[12 + identity_len : 12 + identity_len + layout_len])
    start = 12 + identity_len + layout_len
    return identity, layout, payload[start + (-start % 8) :]


def reframe(identity: dict, layout: dict, data: bytes) -> bytes:
    head, lay = msgpack.packb(identity), msgpack.packb(layout)
    start = 12 + len(head) + len(lay)
    return (
        FRAME_MAGIC
        + struct.pack("<II", len(head), len(lay))
        + head
        + lay
        + bytes(-start % 8)
        + data
    )


def reason_of(payload: bytes, **kwargs) -> str:
    with pytest.raises(DecodeError) as info:
        decode_message(payload, **kwargs)
    return info.value.reason


@pytest.mark.parametrize(
    "batch",
    [
        transition_batch(),
        transition_batch(n=7, obs_dim=3),  # odd rows: float32 columns padded inside the run
        transition_batch(n=1, obs_dim=1, extras={}),
        transition_batch(
            n=3,
            action=np.linspace(-1, 1, 6, dtype=np.float32).reshape(3, 2),
            extras={
                "value": np.arange(3, dtype=np.float64),
                "mask": np.ones((3, 2), bool),
                "none": np.zeros((3, 0), np.float32),  # a column of no values
            },
        ),
        transition_batch(  # no rows at all
            n=0,
            obs=np.zeros((0, 8), np.float32),
            next_obs=np.zeros((0, 8), np.float32),
            terminated=np.zeros(0, bool),
            extras={},
        ),
    ],
    ids=["discrete", "odd_rows", "one_row", "box_action_and_extras", "empty"],
)
def test_a_frame_decodes_to_the_batch_and_agrees_with_the_map_form(batch):
    payload = encode_message(batch)
    assert is_frame(payload)
    framed = decode_message(payload, expected=TransitionBatch, layouts=transition_layouts())
    assert_same_batch(framed, batch)
    assert_same_batch(framed, decode_message(encode_message_map(batch)))
    for name, column in framed.columns():
        assert not column.flags.writeable, name  # views of the payload, as the map form gives


def test_float_columns_lead_so_that_one_pass_tests_them():
    _, layout, _ = frame_parts(encode_message(transition_batch()))
    kinds = [np.dtype(dtype).kind for _, dtype, _ in layout["columns"]]
    assert kinds == sorted(kinds, key=lambda kind: kind != "f") and kinds[0] == "f"


def test_nan_or_inf_in_any_float_column_is_nonfinite_in_both_forms():
    base = transition_batch(n=6, extras={"logp": np.zeros(6, np.float32)})
    for column in ("obs", "next_obs", "reward", "logp"):
        for bad in (math.nan, math.inf, -math.inf):
            arrays = {name: np.array(value) for name, value in base.columns()}
            arrays[column].reshape(-1)[-1] = bad
            extras = {"logp": arrays.pop("logp")}
            batch = transition_batch(n=6, extras=extras, **arrays)
            assert reason_of(encode_message(batch)) == "nonfinite", (column, bad)
            if column != "logp":  # the map form leaves extras to the job's batch check
                assert reason_of(encode_message_map(batch)) == "nonfinite", (column, bad)


def test_padding_inside_a_float_run_is_not_data():
    """NaN bits in the padding between two float32 columns of odd length refuse nothing."""
    batch = transition_batch(n=3, obs_dim=1, extras={})
    identity, layout, data = frame_parts(encode_message(batch))
    names = [name for name, _, _ in layout["columns"]]
    assert names[:3] == ["obs", "reward", "next_obs"]
    nan = np.array([math.nan], np.float32).tobytes()
    data = data[:12] + nan + data[16:]  # obs: 3 float32 = 12 bytes, then 4 bytes of padding
    assert_same_batch(decode_message(reframe(identity, layout, data)), batch)


def test_the_message_rules_hold_in_the_frame_as_in_the_map():
    batch = transition_batch()
    identity, layout, data = frame_parts(encode_message(batch))

    def with_column(name: str, dtype: str | None = None, dims: list | None = None) -> bytes:
        columns = [
            [n, dtype or d, dims if dims is not None else s] if n == name else [n, d, s]
            for n, d, s in layout["columns"]
        ]
        return reframe(identity, {**layout, "columns": columns}, data)

    assert reason_of(with_column("terminated", "|u1")) == "schema"  # bool only
    assert reason_of(with_column("episode_id", "<f8")) == "schema"  # int only
    assert reason_of(with_column("reward", "<i4")) == "schema"  # float only
    assert reason_of(with_column("obs", "<c8")) == "schema"  # not a bus dtype
    assert reason_of(with_column("reward", dims=[1])) == "shape"  # reward is [n]
    assert reason_of(with_column("obs", dims=[-1])) == "shape"
    missing = [c for c in layout["columns"] if c[0] != "step_index"]
    assert reason_of(reframe(identity, {**layout, "columns": missing}, data)) == "schema"
    twice = [*layout["columns"], layout["columns"][0]]
    assert reason_of(reframe(identity, {**layout, "columns": twice}, data)) == "schema"
    assert reason_of(reframe(identity, {**layout, "rows": 4}, data)) == "shape"  # bytes differ
    assert reason_of(reframe(identity, layout, data[:-8])) == "shape"
    assert reason_of(reframe(identity, layout, data + bytes(8))) == "shape"
    assert reason_of(reframe(identity, {**layout, "extra": 1}, data)) == "schema"
    assert reason_of(with_column("logp", dims=[2] * 17)) == "shape"  # too many dimensions
    assert reason_of(with_column("logp", dims=[2**40])) == "shape"  # more than any payload
    many = [[f"x{i}", "|u1", []] for i in range(65)]
    assert reason_of(reframe(identity, {**layout, "columns": many}, data)) == "schema"
    clash = transition_batch(extras={"obs": np.zeros(5, np.float32)})
    with pytest.raises(ValueError, match="named like a column"):
        encode_message(clash)
    assert reason_of(encode_message_map(clash)) == "schema"


def test_the_identity_is_checked_and_names_the_sender_of_a_refused_frame():
    batch = transition_batch()
    identity, layout, data = frame_parts(encode_message(batch))
    assert reason_of(reframe({**identity, "v": 2}, layout, data)) == "version"
    assert reason_of(reframe({**identity, "kind": "episode"}, layout, data)) == "schema"
    assert reason_of(reframe({**identity, "seq": "7"}, layout, data)) == "schema"
    assert reason_of(reframe({**identity, "seq": True}, layout, data)) == "schema"
    assert reason_of(reframe({**identity, "run_id": 3}, layout, data)) == "schema"
    assert reason_of(reframe({**identity, "extra": 1}, layout, data)) == "schema"
    with pytest.raises(DecodeError) as info:
        decode_message(reframe(identity, layout, data[:-8]))
    assert info.value.header == {
        "job_id": "job-1",
        "actor_id": "actor-1",
        "run_id": "run1",
        "seq": 7,
    }
    assert identity["v"] == SCHEMA_VERSION


def test_a_frame_where_another_kind_is_expected_or_over_the_size_limit():
    from shared.bus.messages import Weights

    payload = encode_message(transition_batch())
    assert reason_of(payload, expected=Weights) == "schema"
    assert reason_of(payload, max_bytes=len(payload) - 1) == "too_large"


def test_every_cut_and_every_changed_byte_is_refused_cleanly_or_decodes():
    """Only ``DecodeError`` leaves the decoder, whatever the bytes (bounded: one frame)."""
    payload = encode_message(transition_batch(n=3, obs_dim=2))
    layouts = transition_layouts()
    for end in range(len(payload)):
        with pytest.raises(DecodeError):
            decode_message(payload[:end], layouts=layouts)
    rng = np.random.default_rng(0)
    for at in range(len(payload)):
        for value in rng.integers(0, 256, 3):
            changed = payload[:at] + bytes([int(value)]) + payload[at + 1 :]
            try:
                decode_message(changed, layouts=layouts)
            except DecodeError:
                pass
    lengths = struct.pack("<II", 2**32 - 1, 2**32 - 1)
    assert reason_of(FRAME_MAGIC + lengths + payload[12:]) == "garbage"


def test_a_receiver_checks_each_layout_once_and_keeps_a_bounded_number():
    checked = []

    def check(columns):
        checked.append(tuple(columns))
        check_transition_columns(columns)

    layouts = LayoutCache(check, capacity=2)
    for seq in range(5):
        decode_message(encode_message(transition_batch(seq=seq)), layouts=layouts)
    assert len(checked) == 1
    for n in (2, 3, 4):  # each row count is its own layout
        decode_message(encode_message(transition_batch(n=n)), layouts=layouts)
    assert len(checked) == 4 and len(layouts._layouts) == 2
    identity = {"v": 1, "kind": "transitions", "job_id": "j", "actor_id": "a", "run_id": "r"}
    bad = encode_frame({**identity, "seq": 0}, [("x", np.zeros(2))])  # no declared column
    with pytest.raises(DecodeError):
        decode_message(bad, layouts=layouts)
    assert len(layouts._layouts) == 2  # a refused layout is not kept
