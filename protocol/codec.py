"""msgpack encoding of udwer messages, and the strict decoder every role runs on what it receives.

Wire form of every message::

    {"v": PROTOCOL_VERSION, "t": <message type>, "f": {<field>: <value>, ...}}

numpy arrays travel as ``{"dtype": "<f4", "shape": [n, d], "data": <raw bytes>}``. The decoder knows
from the message's schema which dtype and rank each array must have, so a peer can never make us
allocate an arbitrary dtype or unpickle anything. Any violation raises :class:`ProtocolError`; callers
count and log it and carry on.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, TypeVar, overload

import msgpack
import numpy as np

PROTOCOL_VERSION = 7
"""Bumped whenever a message's schema changes (5: ``Credits.final_status``, ``EpisodeSummary.watched``
and ``ActorStatus.watched``; 6: ``EvalAck.kept``; 7: ``EpisodeSummary.gaps``). The type whose schema changed sets its ``SINCE`` to
the new version, so messages of the other types, and the files of them (a guidance dataset a person
flew), stay readable."""
OLDEST_PROTOCOL = 5
"""The oldest protocol this code reads: a message of protocol v decodes when its type's ``SINCE`` <= v <=
:data:`PROTOCOL_VERSION` (its schema is the same at both)."""
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_ARRAY_ELEMENTS = 16 * 1024 * 1024


class ProtocolError(ValueError):
    """A message that does not follow the protocol: wrong version, type, field, dtype, shape or size."""


@dataclasses.dataclass(frozen=True)
class Int:
    lo: int | None = None
    hi: int | None = None

    def check(self, name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(f"field {name!r}: expected int, got {type(value).__name__}")
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise ProtocolError(f"field {name!r}: {value} outside [{self.lo}, {self.hi}]")
        return value

    def pack(self, value: Any) -> Any:
        return int(value)


@dataclasses.dataclass(frozen=True)
class Float:
    finite: bool = True

    def check(self, name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError(f"field {name!r}: expected float, got {type(value).__name__}")
        if self.finite and not math.isfinite(value):
            raise ProtocolError(f"field {name!r}: non-finite value {value}")
        return float(value)

    def pack(self, value: Any) -> Any:
        return float(value)


@dataclasses.dataclass(frozen=True)
class Bool:
    def check(self, name: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise ProtocolError(f"field {name!r}: expected bool, got {type(value).__name__}")
        return value

    def pack(self, value: Any) -> Any:
        return bool(value)


@dataclasses.dataclass(frozen=True)
class Str:
    max_len: int = 256
    choices: tuple[str, ...] | None = None

    def check(self, name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise ProtocolError(f"field {name!r}: expected str, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise ProtocolError(f"field {name!r}: string longer than {self.max_len}")
        if self.choices is not None and value not in self.choices:
            raise ProtocolError(f"field {name!r}: {value!r} not one of {self.choices}")
        return value

    def pack(self, value: Any) -> Any:
        return str(value)


@dataclasses.dataclass(frozen=True)
class Bytes:
    """Opaque bytes of at most ``max_len`` (an encoded image); empty means none."""

    max_len: int

    def check(self, name: str, value: Any) -> bytes:
        if not isinstance(value, bytes):
            raise ProtocolError(f"field {name!r}: expected bytes, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise ProtocolError(f"field {name!r}: {len(value)} bytes exceed {self.max_len}")
        return value

    def pack(self, value: Any) -> Any:
        return bytes(value)


@dataclasses.dataclass(frozen=True)
class Array:
    """An ndarray of a fixed dtype and rank; ``finite`` rejects NaN/inf for float arrays."""

    dtype: str
    ndim: int
    finite: bool = True

    def check(self, name: str, value: Any) -> np.ndarray:
        if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
            raise ProtocolError(f"field {name!r}: expected an array record {{dtype, shape, data}}")
        if value["dtype"] != np.dtype(self.dtype).str:
            raise ProtocolError(
                f"field {name!r}: dtype {value['dtype']!r}, expected {np.dtype(self.dtype).str!r}"
            )
        shape = value["shape"]
        if (
            not isinstance(shape, list)
            or len(shape) != self.ndim
            or any(isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= MAX_ARRAY_ELEMENTS for d in shape)
        ):
            raise ProtocolError(f"field {name!r}: shape {shape!r} is not a rank-{self.ndim} shape")
        count = math.prod(shape)
        if count > MAX_ARRAY_ELEMENTS:
            raise ProtocolError(f"field {name!r}: {count} elements exceed {MAX_ARRAY_ELEMENTS}")
        data = value["data"]
        dtype = np.dtype(self.dtype)
        if not isinstance(data, bytes) or len(data) != count * dtype.itemsize:
            raise ProtocolError(f"field {name!r}: data size does not match shape {shape}")
        array = np.frombuffer(data, dtype=dtype).reshape(shape)
        if self.finite and dtype.kind == "f" and not np.isfinite(array).all():
            raise ProtocolError(f"field {name!r}: non-finite values")
        return array

    def pack(self, value: Any) -> Any:
        array = np.ascontiguousarray(value, dtype=self.dtype)
        return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


@dataclasses.dataclass(frozen=True)
class ArrayList:
    """A list of float arrays of any rank up to 2 (network parameters)."""

    dtype: str
    max_items: int = 64

    def check(self, name: str, value: Any) -> list[np.ndarray]:
        if not isinstance(value, list) or len(value) > self.max_items:
            raise ProtocolError(f"field {name!r}: expected a list of at most {self.max_items} arrays")
        out = []
        for i, item in enumerate(value):
            rank = len(item["shape"]) if isinstance(item, dict) and isinstance(item.get("shape"), list) else -1
            if rank not in (1, 2):
                raise ProtocolError(f"field {name!r}[{i}]: expected a rank-1 or rank-2 array")
            out.append(Array(self.dtype, rank).check(f"{name}[{i}]", item))
        return out

    def pack(self, value: Any) -> Any:
        return [Array(self.dtype, np.ndim(v)).pack(v) for v in value]


@dataclasses.dataclass(frozen=True)
class FloatMap:
    """A ``str -> finite float`` mapping (metrics, outcome counts)."""

    max_items: int = 256

    def check(self, name: str, value: Any) -> dict[str, float]:
        if not isinstance(value, dict) or len(value) > self.max_items:
            raise ProtocolError(f"field {name!r}: expected a map of at most {self.max_items} entries")
        return {Str(128).check(f"{name} key", k): Float().check(f"{name}[{k}]", v) for k, v in value.items()}

    def pack(self, value: Any) -> Any:
        return {str(k): float(v) for k, v in value.items()}


class Message:
    """Base of every wire message: a dataclass with a ``TYPE`` tag and a ``SCHEMA`` per field.

    Subclasses may override :meth:`validate` for checks that span fields; it runs on decode and encode.
    """

    TYPE: ClassVar[str]
    SCHEMA: ClassVar[dict[str, Any]]
    SINCE: ClassVar[int] = OLDEST_PROTOCOL
    """The protocol version at which ``SCHEMA`` took its present form."""

    def validate(self) -> None:
        """Cross-field checks; raise ProtocolError."""


REGISTRY: dict[str, type[Message]] = {}


M = TypeVar("M", bound="Message")


def message(cls: type[M]) -> type[M]:
    """Register a dataclass as a wire message type (its ``TYPE`` must be unique)."""
    if cls.TYPE in REGISTRY:
        raise ValueError(f"duplicate message type {cls.TYPE!r}")
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__}: a message must be a dataclass")
    names = {f.name for f in dataclasses.fields(cls)}
    if names != set(cls.SCHEMA):
        raise ValueError(f"{cls.__name__}: schema fields {sorted(cls.SCHEMA)} != dataclass fields {sorted(names)}")
    REGISTRY[cls.TYPE] = cls
    return cls


def encode(msg: Message) -> bytes:
    """Serialise a message; the same checks as :func:`decode` run first, so bad data never leaves."""
    fields = {name: spec.pack(getattr(msg, name)) for name, spec in msg.SCHEMA.items()}
    data = msgpack.packb({"v": PROTOCOL_VERSION, "t": msg.TYPE, "f": fields}, use_bin_type=True)
    decode(data, type(msg))
    return data


def readable_protocol(version: object) -> bool:
    """Whether this code reads messages, and files of messages, of protocol ``version`` (each message then
    against its own type's ``SINCE``)."""
    return type(version) is int and OLDEST_PROTOCOL <= version <= PROTOCOL_VERSION


@overload
def decode(data: bytes, expected: type[M]) -> M: ...


@overload
def decode(data: bytes, expected: None = None) -> Message: ...


def decode(data: bytes, expected: type[Message] | None = None) -> Message:
    """Parse and validate one message; raise ProtocolError on anything that is not exactly right."""
    try:
        return _decode(data, expected)
    except ProtocolError:
        raise
    except (ValueError, TypeError, KeyError, IndexError, OverflowError) as exc:
        raise ProtocolError(f"malformed message: {type(exc).__name__}: {exc}") from exc


def _decode(data: bytes, expected: type[Message] | None) -> Message:
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        raw = msgpack.unpackb(
            data, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES, max_str_len=1 << 20
        )
    except Exception as exc:  # msgpack raises several unrelated types for malformed input
        raise ProtocolError(f"not a msgpack message: {exc}") from exc
    if not isinstance(raw, dict) or set(raw) != {"v", "t", "f"}:
        raise ProtocolError("not a udwer message envelope {v, t, f}")
    if not readable_protocol(raw["v"]):
        raise ProtocolError(f"protocol version {raw['v']!r}, expected {OLDEST_PROTOCOL}-{PROTOCOL_VERSION}")
    cls = REGISTRY.get(raw["t"]) if isinstance(raw["t"], str) else None
    if cls is None:
        raise ProtocolError(f"unknown message type {raw['t']!r}")
    if raw["v"] < cls.SINCE:
        raise ProtocolError(f"{cls.TYPE} of protocol version {raw['v']}: its schema changed in version {cls.SINCE}, "
                            f"expected {cls.SINCE}-{PROTOCOL_VERSION}")
    if expected is not None and cls is not expected:
        raise ProtocolError(f"message type {raw['t']!r}, expected {expected.TYPE!r}")
    fields = raw["f"]
    if not isinstance(fields, dict) or set(fields) != set(cls.SCHEMA):
        got = sorted(map(repr, fields)) if isinstance(fields, dict) else fields
        raise ProtocolError(f"{cls.TYPE}: fields {got!r}, expected {sorted(cls.SCHEMA)}")
    msg = cls(**{name: spec.check(name, fields[name]) for name, spec in cls.SCHEMA.items()})
    msg.validate()
    return msg
