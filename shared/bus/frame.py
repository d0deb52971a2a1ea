"""The columnar frame: a batch of equal-length columns in one buffer, read without a copy.

A transition batch is the bus's bulk message, so it does not travel as a msgpack map of array
maps (unpacking that copies every column and checks each in Python: about 50 µs per 1,000-row
batch). It travels as a frame (``docs/protocol.md``, "The transitions frame")::

    magic (4 bytes: C1 'Z' 'R' 'F')  |  u32 LE identity length I  |  u32 LE layout length L
    identity: msgpack map, I bytes    (v, kind, who sent it: changes every message)
    layout:   msgpack map, L bytes    ({"rows": n, "columns": [[name, dtype, [dims]], ...]})
    zero padding to a multiple of 8 bytes from the payload's start
    each column's C-order bytes, in the layout's order, each padded to a multiple of 8 bytes

0xC1 is the one byte msgpack never uses, so no msgpack payload starts like a frame. The layout
is the same from batch to batch of one sender, so a receiver checks it once and keeps the
result (:class:`LayoutCache`, keyed by the layout's bytes): a frame whose layout is known costs
one small msgpack unpack, a view per column and one finiteness test per run of float columns.
"""

from __future__ import annotations

import collections
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.bus.codec import NP_DTYPES, DecodeError, pack, unpack, wire_array

FRAME_MAGIC = b"\xc1ZRF"
_LENGTHS = struct.Struct("<II")
_PREFIX = len(FRAME_MAGIC) + _LENGTHS.size
ALIGN = 8
MAX_COLUMNS = 64  # a layout naming more is refused before any column is looked at
MAX_DIMS = 16  # dimensions of a column after its rows
MAX_DATA_BYTES = 2**31 - 1  # numpy's limit for one record; far above any payload taken

# Checks one layout's columns ({name: (dtype, shape)}, rows first) beyond the frame's own
# rules: the message's required columns and their types. Raises DecodeError.
LayoutCheck = Callable[[dict[str, tuple[np.dtype[Any], tuple[int, ...]]]], None]


def is_frame(payload: bytes) -> bool:
    return payload[: len(FRAME_MAGIC)] == FRAME_MAGIC


def _padded(size: int) -> int:
    return size + (-size % ALIGN)


def encode_frame(identity: dict[str, Any], columns: Sequence[tuple[str, np.ndarray]]) -> bytes:
    """A frame of ``columns`` (equal first dimension), float columns first so that a receiver
    tests their finiteness in one pass. (Actors encode every batch: one pass, no sort.)"""
    floats: list[tuple[str, np.ndarray, str]] = []
    others: list[tuple[str, np.ndarray, str]] = []
    rows = None
    for name, column in columns:
        try:
            arr = wire_array(column)
        except TypeError as exc:
            raise TypeError(f"{name}: {exc}") from None
        dtype = arr.dtype.str
        if arr.ndim == 0:
            raise ValueError(f"{name}: a column needs a row dimension")
        if rows is None:
            rows = arr.shape[0]
        elif arr.shape[0] != rows:
            raise ValueError(f"{name} has {arr.shape[0]} rows, another column {rows}")
        (floats if dtype[1] == "f" else others).append((name, arr, dtype))
    ordered = floats + others
    layout = pack({"rows": rows or 0, "columns": [[n, d, arr.shape[1:]] for n, arr, d in ordered]})
    head = pack(identity)
    start = _PREFIX + len(head) + len(layout)
    parts = [
        FRAME_MAGIC,
        _LENGTHS.pack(len(head), len(layout)),
        head,
        layout,
        bytes(-start % ALIGN),
    ]
    for _, arr, _ in ordered:
        parts.append(arr.tobytes())
        if arr.nbytes % ALIGN:
            parts.append(bytes(-arr.nbytes % ALIGN))
    return b"".join(parts)


@dataclass(frozen=True)
class Layout:
    """A checked layout: the frame's data part as one numpy record whose fields are the
    columns (``c0``, ``c1``, ...) and, overlapping them, each run of adjacent float columns of
    one dtype (``r0``, ...), so that a frame is read by one ``frombuffer`` and a field per
    column, and tested for NaN and inf once per run."""

    shapes: tuple[tuple[str, np.dtype[Any], tuple[int, ...]], ...]  # name, dtype, shape
    record: np.dtype[Any] | None  # None when the data part is empty
    columns: tuple[tuple[str, str], ...]  # (name, field ``c<i>``) of each column, in order
    runs: tuple[str, ...]  # the fields of the float runs
    data_bytes: int  # the data part's exact length, padding included


def parse_layout(raw: bytes, check: LayoutCheck) -> Layout:
    """Check a layout's bytes; raises DecodeError (``garbage``, ``schema`` or ``shape``)."""
    obj = unpack(raw, len(raw))  # garbage unless a msgpack map
    if obj.keys() != {"rows", "columns"}:
        raise DecodeError("schema", "frame layout must be the map {rows, columns}")
    rows, entries = obj["rows"], obj["columns"]
    if type(rows) is not int or rows < 0:
        raise DecodeError("shape", f"frame rows {rows!r}")
    if type(entries) is not list or len(entries) > MAX_COLUMNS:
        raise DecodeError("schema", f"frame columns must be a list of at most {MAX_COLUMNS}")
    declared: dict[str, tuple[np.dtype[Any], tuple[int, ...]]] = {}
    fields: list[tuple[np.dtype[Any], tuple[int, ...], int, int]] = []  # dtype, shape, at, bytes
    offset = 0
    for entry in entries:
        if type(entry) is not list or len(entry) != 3 or type(entry[0]) is not str:
            raise DecodeError("schema", "a frame column must be [name, dtype, dims]")
        name, dtype_name, dims = entry
        dtype = NP_DTYPES.get(dtype_name) if type(dtype_name) is str else None
        if dtype is None:
            raise DecodeError("schema", f"{name}: dtype {dtype_name!r} not allowed")
        if name in declared:
            raise DecodeError("schema", f"column {name!r} twice")
        if type(dims) is not list or len(dims) > MAX_DIMS:
            raise DecodeError("shape", f"{name}: dims must be a list of at most {MAX_DIMS}")
        if any(type(d) is not int or d < 0 for d in dims):
            raise DecodeError("shape", f"{name}: bad dims {dims!r}")
        shape = (rows, *dims)
        declared[name] = (dtype, shape)
        size = math.prod(shape) * dtype.itemsize
        fields.append((dtype, shape, offset, size))
        offset += _padded(size)
        if offset > MAX_DATA_BYTES:
            raise DecodeError("shape", f"frame columns of over {MAX_DATA_BYTES} bytes")
    check(declared)
    runs = _float_runs(fields)
    record = None
    if offset:
        formats = [(dtype, shape) for dtype, shape, _, _ in fields]
        formats += [(dtype, (count,)) for dtype, _, count in runs]
        record = np.dtype(
            {
                "names": [f"c{i}" for i in range(len(fields))]
                + [f"r{i}" for i in range(len(runs))],
                "formats": formats,
                "offsets": [at for _, _, at, _ in fields] + [at for _, at, _ in runs],
                "itemsize": offset,
            }
        )
    return Layout(
        shapes=tuple((name, dtype, shape) for name, (dtype, shape) in declared.items()),
        record=record,
        columns=tuple((name, f"c{i}") for i, name in enumerate(declared)),
        runs=tuple(f"r{i}" for i in range(len(runs))),
        data_bytes=offset,
    )


def _float_runs(
    fields: list[tuple[np.dtype[Any], tuple[int, ...], int, int]],
) -> list[tuple[np.dtype[Any], int, int]]:
    """Adjacent float columns of one dtype merged into runs: (dtype, offset, count), the
    padding between two columns inside the run."""
    runs: list[list[Any]] = []  # [dtype, offset, end]
    for dtype, _, offset, size in fields:
        if dtype.kind != "f" or size == 0:
            continue
        end = offset + size
        if runs and runs[-1][0] == dtype and _padded(runs[-1][2]) == offset:
            runs[-1][2] = end
        else:
            runs.append([dtype, offset, end])
    return [(dtype, start, (end - start) // dtype.itemsize) for dtype, start, end in runs]


class LayoutCache:
    """The layouts a receiver has checked, by their bytes; at most ``capacity`` (oldest out),
    so that a sender that varies its layout costs itself the slow path and nobody memory."""

    def __init__(self, check: LayoutCheck, capacity: int = 64) -> None:
        self.check = check
        self.capacity = capacity
        self._layouts: collections.OrderedDict[bytes, Layout] = collections.OrderedDict()

    def get(self, raw: bytes) -> Layout:
        layout = self._layouts.get(raw)
        if layout is None:
            layout = parse_layout(raw, self.check)  # a refused layout is not kept
            self._layouts[raw] = layout
            if len(self._layouts) > self.capacity:
                self._layouts.popitem(last=False)
        return layout


def split_frame(payload: bytes) -> tuple[dict[str, Any], bytes, int]:
    """(identity map, layout bytes, offset of the data part); raises DecodeError."""
    if len(payload) < _PREFIX:
        raise DecodeError("garbage", f"a frame of {len(payload)} bytes")
    identity_len, layout_len = _LENGTHS.unpack_from(payload, len(FRAME_MAGIC))
    layout_at = _PREFIX + identity_len
    end = layout_at + layout_len
    if end > len(payload):
        raise DecodeError("garbage", "frame lengths run past the payload")
    identity = unpack(payload[_PREFIX:layout_at], identity_len)  # garbage unless a msgpack map
    return identity, payload[layout_at:end], _padded(end)


def read_columns(payload: bytes, layout: Layout, data_at: int) -> dict[str, np.ndarray]:
    """Views of the payload (read-only, as ``payload`` is bytes), one per column; raises
    DecodeError (``shape``, ``nonfinite``)."""
    if len(payload) - data_at != layout.data_bytes:
        raise DecodeError(
            "shape",
            f"frame data of {len(payload) - data_at} bytes, its layout needs {layout.data_bytes}",
        )
    if layout.record is None:  # no data at all: every column is empty
        return {name: _read_only(np.empty(shape, dtype)) for name, dtype, shape in layout.shapes}
    record = np.frombuffer(payload, layout.record, 1, data_at)[0]
    columns = {name: record[field] for name, field in layout.columns}
    for run in layout.runs:
        if not np.isfinite(record[run]).all():
            # Padding inside a run is not data: name the column, or accept if none is bad.
            for name, column in columns.items():
                if column.dtype.kind == "f" and not np.isfinite(column).all():
                    raise DecodeError("nonfinite", f"{name} holds NaN or inf")
    return columns


def _read_only(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr
