"""The message schema, declared once: a record's dataclass fields are its wire fields.

A record (a message, or a map nested in one) is a frozen dataclass deriving from :class:`Record`.
Each field travels under its own name, in declaration order, and its annotation says how it is
encoded and what a receiver accepts:

================================  =============================================================
``str``, ``int``, ``bool``        as themselves; a bool where an int is due is refused
``float``                         a finite number (an int is taken and made a float)
``np.ndarray``                    an array map (:func:`shared.bus.codec.encode_array`)
``dict[str, np.ndarray]``         a map of array maps
``dict[str, int]``                str -> int (counters)
``dict[str, float]``              str -> number, made floats (metrics)
``dict[str, dict[str, int]]``     str -> (str -> int >= 0) (drop counters by channel)
``dict[str, Any]``                a JSON-like map (:func:`check_json_like`)
``tuple[R, ...]``                 a list of maps of the record ``R``
``R | None``                      a map of the record ``R``, or nil
================================  =============================================================

``Annotated[T, ...]`` adds to that: :class:`OneOf` (a str from a fixed set), :class:`Check` (a
further test of the value), :data:`MAY_BE_ABSENT` (a receiver takes a map without the field as
the field's default: a field added after senders that do not know it), :class:`SentAs` (the
value a sender puts on the wire when the field is left empty). Checks across fields go in the
record's :meth:`Record.check`. A receiver runs all of these; a sender runs none, so that a test
(or a buggy sender) can build any message and the receiver judges it.

Every refusal is a :class:`DecodeError` whose ``reason`` is the drop counter: field by field in
declaration order, then :meth:`Record.check`.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Self, get_args, get_origin, get_type_hints

import numpy as np

from shared.bus.codec import DecodeError, decode_array, encode_array

MAX_DEPTH = 8  # levels of nesting in a meta, metrics or experiment map

# What a job spec may hold beyond being JSON-like: every client must be able to carry it in
# msgpack and decode it into fixed-width numbers (a seed of 2**64 cannot be packed at all, so one
# such job once made every jobs/active answer fail). Generous for any real experiment file.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
MAX_SPEC_STRING = 4096  # characters in one string of a job spec
MAX_SPEC_ITEMS = 4096  # entries in one list or map of a job spec


@dataclass(frozen=True)
class OneOf:
    """A str field that must be one of ``choices``; ``what`` names it in the refusal."""

    choices: tuple[str, ...]
    what: str


@dataclass(frozen=True)
class Check:
    """A further test of a decoded value: ``problem(value, name)`` says why it is refused (as
    ``schema``), or None."""

    problem: Callable[[Any, str], str | None]


@dataclass(frozen=True)
class SentAs:
    """The value sent for a field left falsy: ``fill(record)`` (a digest computed on send)."""

    fill: Callable[[Any], Any]


MAY_BE_ABSENT = "may be absent"


class Record:
    """Base of the types that travel as maps. The dataclass fields are the schema."""

    def to_map(self) -> dict[str, Any]:
        """The wire map of this record (a message's without ``v`` and ``kind``)."""
        return {f.name: f.encode(self) for f in _plan(type(self))}

    @classmethod
    def from_map(cls, obj: Mapping[str, Any]) -> Self:
        """Decode and check a wire map; raises :class:`DecodeError` on anything it refuses."""
        values = {}
        for f in _plan(cls):
            if f.name in obj:
                values[f.name] = f.decode(obj[f.name], f.name)
            elif not f.may_be_absent:
                raise DecodeError("schema", f"missing field {f.name!r}")
        record = cls(**values)
        record.check()
        return record

    def check(self) -> None:
        """Checks across fields, run by a receiver once every field has decoded."""


@dataclass(frozen=True)
class _Field:
    name: str
    encode: Callable[[Any], Any]  # the record -> the field's wire value
    decode: Callable[[Any, str], Any]  # (wire value, field name) -> the field's value
    may_be_absent: bool


def wire_fields(cls: type[Record]) -> tuple[str, ...]:
    """The names a record sends, in order."""
    return tuple(f.name for f in _plan(cls))


def fields_of_type(cls: type[Any], annotation: Any) -> tuple[str, ...]:
    """The names of a record's fields declared with exactly ``annotation``."""
    hints = get_type_hints(cls)
    return tuple(f.name for f in dataclasses.fields(cls) if hints[f.name] == annotation)


_PLANS: dict[type, tuple[_Field, ...]] = {}


def _plan(cls: type[Any]) -> tuple[_Field, ...]:
    """Each field's encoder and decoder, from its annotation (made once per type)."""
    plan = _PLANS.get(cls)
    if plan is None:
        hints = get_type_hints(cls, include_extras=True)
        plan = tuple(_field(cls, f.name, hints[f.name]) for f in dataclasses.fields(cls))
        _PLANS[cls] = plan
    return plan


def _field(cls: type, name: str, annotation: Any) -> _Field:
    extras: tuple[Any, ...] = ()
    if get_origin(annotation) is Annotated:
        annotation, extras = annotation.__origin__, annotation.__metadata__
    try:
        encode_value, decode = _codec(annotation)
    except TypeError:
        raise TypeError(f"{cls.__name__}.{name}: no wire form for {annotation!r}") from None
    fill = None
    for extra in extras:
        if isinstance(extra, OneOf):
            decode = _one_of(decode, extra)
        elif isinstance(extra, Check):
            decode = _checked(decode, extra)
        elif isinstance(extra, SentAs):
            fill = extra.fill
        elif extra != MAY_BE_ABSENT:
            raise TypeError(f"{cls.__name__}.{name}: unknown schema marker {extra!r}")
    return _Field(name, _encoder(name, encode_value, fill), decode, MAY_BE_ABSENT in extras)


def _encoder(
    name: str, encode_value: Callable[[Any], Any], fill: Callable[[Any], Any] | None
) -> Callable[[Any], Any]:
    if fill is None:
        return lambda record: encode_value(getattr(record, name))
    return lambda record: encode_value(getattr(record, name) or fill(record))


Codec = tuple[Callable[[Any], Any], Callable[[Any, str], Any]]


def _codec(annotation: Any) -> Codec:
    """(encode, decode) of one value of this annotation."""
    if annotation in _PLAIN:
        return _PLAIN[annotation]
    origin, args = get_origin(annotation), get_args(annotation)
    if origin is dict and args[0] is str and args[1] in _MAPS:
        return _MAPS[args[1]]
    if origin is dict and args == (str, dict[str, int]):
        return _same, _channel_counts
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis and _is_record(args[0]):
        return _record_list(args[0])
    if origin is types.UnionType and len(args) == 2 and args[1] is type(None):
        if _is_record(args[0]):
            return _record_or_nil(args[0])
    raise TypeError(annotation)


def _is_record(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, Record)


def _same(value: Any) -> Any:
    return value


def typed(value: Any, name: str, types: type | tuple[type, ...]) -> Any:
    """``value`` if it is of ``types`` (a bool only where bool is named), else ``schema``."""
    # bool is an int subclass: a bool where an int is expected is a schema error, not a value.
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise DecodeError("schema", f"field {name!r} has type bool")
    if not isinstance(value, types):
        raise DecodeError("schema", f"field {name!r} has type {type(value).__name__}")
    return value


def finite(value: float, name: str) -> float:
    if not math.isfinite(value):
        raise DecodeError("nonfinite", f"{name} is {value}")
    return float(value)


def first_nonfinite(columns: Iterable[tuple[str, np.ndarray]]) -> str | None:
    """The name of the first float array that holds NaN or inf, or None.

    This runs on every column of every batch, so it is one BLAS call per array: a dot product
    of the values with themselves is finite unless one is NaN or inf, or the squares overflow;
    only then does the exact (slower) test run. One error-state scope serves all the arrays
    (it costs as much as a dot product)."""
    with np.errstate(over="ignore", invalid="ignore"):
        for name, arr in columns:
            if arr.dtype.kind != "f":
                continue
            flat = arr.reshape(-1)
            if not math.isfinite(float(np.dot(flat, flat))) and not np.isfinite(flat).all():
                return name
    return None


def all_finite(arr: np.ndarray) -> bool:
    """No NaN or inf in a float array (any other array passes)."""
    return first_nonfinite([("", arr)]) is None


def check_json_like(value: Any, where: str, depth: int = 0) -> None:
    """Meta/metrics maps hold only JSON-like values so that any client can read them."""
    if depth > MAX_DEPTH:
        raise DecodeError("schema", f"{where}: nested too deep")
    if value is None or isinstance(value, (str, int, float, bool)):
        return
    if isinstance(value, list):
        for item in value:
            check_json_like(item, where, depth + 1)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise DecodeError("schema", f"{where}: non-string key")
            check_json_like(item, where, depth + 1)
        return
    raise DecodeError("schema", f"{where}: value of type {type(value).__name__}")


def spec_problem(value: Any, path: str = "", depth: int = 0) -> str | None:
    """Why ``value`` (a job spec, or part of one) cannot travel in a ``job`` message, or None.

    Stricter than :func:`check_json_like`: integers within int64, finite floats, bounded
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


def _json_map(raw: Any, name: str) -> dict[str, Any]:
    check_json_like(typed(raw, name, dict), name)
    return raw


def _encode_array_map(value: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: encode_array(v) for k, v in value.items()}


def _array_map(raw: Any, name: str) -> dict[str, np.ndarray]:
    return {str(k): decode_array(v, f"{name}.{k}") for k, v in typed(raw, name, dict).items()}


def _counts(raw: Any, name: str) -> dict[str, int]:
    if not all(
        isinstance(k, str) and isinstance(v, int) for k, v in typed(raw, name, dict).items()
    ):
        raise DecodeError("schema", f"{name} must map str to int")
    return dict(raw)


def _numbers(raw: Any, name: str) -> dict[str, float]:
    items = typed(raw, name, dict).items()
    if not all(isinstance(k, str) and isinstance(v, (int, float)) for k, v in items):
        raise DecodeError("schema", f"{name} must map str to number")
    return {k: float(v) for k, v in items}


def _channel_counts(raw: Any, name: str) -> dict[str, dict[str, int]]:
    for channel, counts in typed(raw, name, dict).items():
        if not isinstance(channel, str) or not isinstance(counts, dict):
            raise DecodeError("schema", f"{name} must map channel to a map")
        for key, n in counts.items():
            if not isinstance(key, str) or type(n) is not int or n < 0:
                raise DecodeError("schema", f"{name} counts must map str to int >= 0")
    return {channel: dict(counts) for channel, counts in raw.items()}


def _record_list(record: type[Record]) -> Codec:
    _plan(record)  # a nested record declared wrong fails on import, not on its first message

    def encode(value: tuple[Record, ...]) -> list[dict[str, Any]]:
        return [item.to_map() for item in value]

    def decode(raw: Any, name: str) -> tuple[Record, ...]:
        if not isinstance(raw, list) or not all(isinstance(item, dict) for item in raw):
            raise DecodeError("schema", f"{name} must be a list of maps")
        return tuple(record.from_map(item) for item in raw)

    return encode, decode


def _record_or_nil(record: type[Record]) -> Codec:
    _plan(record)

    def encode(value: Record | None) -> dict[str, Any] | None:
        return None if value is None else value.to_map()

    def decode(raw: Any, name: str) -> Record | None:
        if raw is not None and not isinstance(raw, dict):
            raise DecodeError("schema", f"{name} must be a map or nil")
        return None if raw is None else record.from_map(raw)

    return encode, decode


def _one_of(decode: Callable[[Any, str], Any], one_of: OneOf) -> Callable[[Any, str], Any]:
    def decode_one_of(raw: Any, name: str) -> Any:
        value = decode(raw, name)
        if value not in one_of.choices:
            raise DecodeError("schema", f"unknown {one_of.what} {value!r}")
        return value

    return decode_one_of


def _checked(decode: Callable[[Any, str], Any], check: Check) -> Callable[[Any, str], Any]:
    def decode_checked(raw: Any, name: str) -> Any:
        value = decode(raw, name)
        problem = check.problem(value, name)
        if problem:
            raise DecodeError("schema", problem)
        return value

    return decode_checked


_PLAIN: dict[Any, Codec] = {
    str: (_same, lambda raw, name: typed(raw, name, str)),
    int: (_same, lambda raw, name: typed(raw, name, int)),
    bool: (_same, lambda raw, name: typed(raw, name, bool)),
    float: (_same, lambda raw, name: finite(typed(raw, name, (int, float)), name)),
    np.ndarray: (encode_array, decode_array),
}
_MAPS: dict[Any, Codec] = {
    np.ndarray: (_encode_array_map, _array_map),
    int: (_same, _counts),
    float: (_same, _numbers),
    Any: (_same, _json_map),
}
