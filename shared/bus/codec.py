"""msgpack codec for bus messages: numpy arrays travel as raw bytes with dtype and shape.

An array is encoded as the map ``{"dtype": "<f4", "shape": [n, d], "data": <bin>}`` where
``data`` is the C-order little-endian buffer. Python lists of numbers never cross the bus:
encoding a 1,000-row batch that way costs milliseconds, the raw-bytes form microseconds.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

# The dtypes a message may carry. Anything else (object arrays, big-endian, complex) is refused
# so that a client in another language only has to handle this small set.
ALLOWED_DTYPES = frozenset(
    ["<f4", "<f8", "<i8", "<i4", "<i2", "|i1", "|u1", "<u2", "<u4", "<u8", "|b1"]
)


class DecodeError(ValueError):
    """A payload that does not decode or validate; ``reason`` is the counter it is filed under."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        # Who sent it, where the payload said so (``job_id``, ``actor_id``, ``run_id``, ``seq``
        # ...): a receiver can then count the sequence number as used (no false gap later).
        self.header: dict[str, Any] | None = None


def wire_array(array: np.ndarray) -> np.ndarray:
    """``array`` as its bytes travel: C order, little-endian, of an allowed dtype (else
    ``TypeError``). The array itself when it already is so."""
    arr = np.ascontiguousarray(array)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    if arr.dtype.str not in ALLOWED_DTYPES:
        raise TypeError(f"dtype {arr.dtype.str} cannot travel on the bus")
    return arr


def encode_array(array: np.ndarray) -> dict[str, Any]:
    """Encode one array as ``{"dtype", "shape", "data"}`` (little-endian, C order)."""
    arr = wire_array(array)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


_ARRAY_KEYS = frozenset(["dtype", "shape", "data"])
NP_DTYPES = {name: np.dtype(name) for name in ALLOWED_DTYPES}


def decode_array(obj: Any, field: str) -> np.ndarray:
    """Decode the map made by :func:`encode_array`, checking that the bytes fit dtype and shape.

    The array is a read-only view of the payload (no copy). This runs for every column of every
    batch, so it makes no numpy call but the view, and tests types exactly (``type(x) is``).
    """
    if type(obj) is not dict or obj.keys() != _ARRAY_KEYS:
        raise DecodeError("schema", f"{field}: not an array map")
    np_dtype = NP_DTYPES.get(obj["dtype"])
    if np_dtype is None:
        raise DecodeError("schema", f"{field}: dtype {obj['dtype']!r} not allowed")
    shape, data = obj["shape"], obj["data"]
    if type(shape) is not list:
        raise DecodeError("shape", f"{field}: bad shape {shape!r}")
    size = np_dtype.itemsize
    for n in shape:
        if type(n) is not int or n < 0:
            raise DecodeError("shape", f"{field}: bad shape {shape!r}")
        size *= n
    if type(data) is not bytes:
        raise DecodeError("schema", f"{field}: data is not binary")
    if len(data) != size:
        raise DecodeError(
            "shape", f"{field}: {len(data)} bytes for shape {shape} of {np_dtype.str}"
        )
    return np.frombuffer(data, dtype=np_dtype).reshape(shape)


def pack(obj: Mapping[str, Any]) -> bytes:
    """msgpack a message map (bin type for bytes, str type for text)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack(payload: bytes, max_bytes: int) -> dict[str, Any]:
    """Unpack a payload into a map, refusing oversized or undecodable input."""
    if len(payload) > max_bytes:
        raise DecodeError("too_large", f"{len(payload)} bytes > limit {max_bytes}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise DecodeError("garbage", f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(obj, dict):
        raise DecodeError("garbage", "top level is not a map")
    return obj


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the arrays in name order: name, dtype, shape and raw bytes of each."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        if arr.dtype.byteorder == ">":  # as encode_array sends it, so the receiver's digest agrees
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        digest.update(name.encode())
        digest.update(arr.dtype.str.encode())
        digest.update(repr(tuple(arr.shape)).encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()
