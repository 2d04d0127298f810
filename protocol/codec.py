"""msgpack codec for the schemas: ``encode(msg) -> bytes``, ``decode(bytes) -> msg``.

Wire layout (schema version 6, ``docs/protocol.md``): one msgpack array
``[version, type code, run, sender, episode, step, epoch, <fields>]``, every field by its
position in the schema (``WireMessage.rules``), no string keys. An array field travels as
``[dtype code, *shape, raw little-endian bytes]`` (``DTYPE_CODES``); a float32 array whose last
values are exactly float16 numbers (bounded features and messages rounded by their sender)
travels as ``[SPLIT, *shape, head, bytes]``: its first ``head`` values as float32, the rest as
float16, and decodes to the very same float32 values. ``decode`` checks everything a hostile
sender could get wrong (size, version, type, field count, scalar types and ranges, dtype
whitelist, shape caps and byte count, finiteness) and raises only ``DecodeError``.

Update traffic may travel compact: ``wire_floats`` gives float16 for a float32 array when the run
asks for it (and every value fits), ``wire_ids`` int32 for step ids that fit; fields that allow it
(``ArrayField.decoded_dtype``) are decoded back to float32 / int64, so receivers, and the trust
checks on what they received, only ever see the wide dtypes. ``wire_rounded`` is what a receiver
will see, for a one-process trainer that emulates the wire.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np

from protocol.errors import DecodeError, DecodeErrorKind
from protocol.schemas import (
    MESSAGE_CODES,
    METRIC_NAME,
    SCHEMA_VERSION,
    TOPIC_NAME,
    ArrayField,
    BoolField,
    FieldRule,
    FloatField,
    IntField,
    MetricsField,
    StrField,
    TrafficField,
    WireMessage,
)

MAX_PAYLOAD_BYTES = 32 * 2**20
"""Payloads above this are refused before any parsing."""

_DTYPES = {name: np.dtype(name).newbyteorder("<")
           for name in ("uint8", "int32", "int64", "float16", "float32")}

DTYPE_CODES = {0: "uint8", 1: "int32", 2: "int64", 3: "float16", 4: "float32"}
"""An array's dtype on the wire: code -> name (the whitelist; a field allows those of ``ArrayField.dtypes``)."""
_CODE_OF = {name: code for code, name in DTYPE_CODES.items()}

SPLIT = 5
"""The dtype code of a float32 array sent as a float32 head and a float16 tail (lossless: the tail's values are
float16 numbers); allowed wherever float32 is."""

_HEADER = 2
"""Entries before the fields: the version and the type code."""

WIRE_FLOAT_DTYPES = ("float32", "float16")
"""How update traffic's floats may travel (``LearnConfig.update_wire_dtype``)."""

FLOAT16_MAX = float(np.finfo(np.float16).max)
"""65504: a float32 beyond it would become Inf as float16."""

M = TypeVar("M", bound=WireMessage)


def wire_floats(values: np.ndarray, wire_dtype: str) -> np.ndarray:
    """``values`` as they should travel: float16 when ``wire_dtype`` is float16 and every value fits in it,
    else float32 (a rare value beyond 65504 then travels exactly instead of as an Inf the receiver refuses)."""
    if wire_dtype not in WIRE_FLOAT_DTYPES:
        raise ValueError(f"wire dtype {wire_dtype!r} not in {WIRE_FLOAT_DTYPES}")
    wide = np.asarray(values, dtype=np.float32)
    if wire_dtype == "float16" and (wide.size == 0 or float(np.abs(wide).max()) <= FLOAT16_MAX):
        return wide.astype(np.float16)
    return wide


def wire_rounded(values: np.ndarray, wire_dtype: str) -> np.ndarray:
    """The float32 values a receiver decodes when ``values`` travel as ``wire_floats(values, wire_dtype)``."""
    return wire_floats(values, wire_dtype).astype(np.float32)


def wire_ids(ids: np.ndarray) -> np.ndarray:
    """Step ids as they travel: int32 (half the bytes) while they fit, else int64; decoded as int64."""
    ids = np.asarray(ids, dtype=np.int64)
    info = np.iinfo(np.int32)
    if ids.size == 0 or (int(ids.min()) >= info.min and int(ids.max()) <= info.max):
        return ids.astype(np.int32)
    return ids


def float16_tail(values: np.ndarray) -> int:
    """How many of ``values``' last entries (flattened, float32) are float16 numbers, i.e. survive a round trip
    through float16 bit for bit (what the SPLIT form sends at 2 bytes a value)."""
    flat = values.reshape(-1)
    with np.errstate(over="ignore"):
        back = flat.astype(np.float16).astype(np.float32)
    inexact = np.flatnonzero(back.view(np.uint32) != flat.view(np.uint32))
    return flat.size - (int(inexact[-1]) + 1 if inexact.size else 0)


def encode(message: WireMessage) -> bytes:
    """Serialise a message; raises ``ValueError`` if it breaks its own schema."""
    body: list[Any] = [SCHEMA_VERSION, message.CODE]
    for name, spec in type(message).rules().items():
        value = getattr(message, name)
        body.append(_encode_array(name, value, spec) if isinstance(spec, ArrayField) else value)
    payload = msgpack.packb(body, use_bin_type=True)
    # Validate what we send with the same rules we apply to what we receive.
    try:
        decode(payload, type(message))
    except DecodeError as err:
        raise ValueError(f"refusing to send an invalid {message.TYPE} message: {err}") from err
    return payload


def decode(payload: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
    """Parse and validate ``payload``; ``expected`` pins the message type."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(DecodeErrorKind.OVERSIZE, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    body = _unpack(bytes(payload))
    if type(body) is not list:
        if isinstance(body, dict):  # the layout of schema versions <= 5: a map with "v" and "t"
            raise DecodeError(DecodeErrorKind.WRONG_VERSION, f"version {body.get('v')!r} != {SCHEMA_VERSION}")
        raise DecodeError(DecodeErrorKind.MALFORMED, f"top level is {type(body).__name__}, not array")
    version = body[0] if body else None
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError(DecodeErrorKind.WRONG_VERSION, f"version {version!r} != {SCHEMA_VERSION}")
    code = body[1] if len(body) > 1 else None
    cls = MESSAGE_CODES.get(code) if type(code) is int else None
    if cls is None:
        raise DecodeError(DecodeErrorKind.WRONG_TYPE, f"unknown message type {code!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(DecodeErrorKind.WRONG_TYPE, f"got {cls.TYPE}, expected {expected.TYPE}")
    checkers = _CHECKERS.get(cls) or _compile_checkers(cls)
    count = len(body) - _HEADER
    if count != len(checkers):
        if count < len(checkers):
            raise DecodeError(DecodeErrorKind.MISSING_FIELD, f"{cls.TYPE}.{checkers[count][0]} missing")
        raise DecodeError(DecodeErrorKind.UNKNOWN_FIELD,
                          f"{cls.TYPE}: {count - len(checkers)} values beyond its {len(checkers)} fields")
    return cls(**{name: check(value) for (name, check), value in zip(checkers, body[_HEADER:], strict=True)})


_CHECKERS: dict[type, list[tuple[str, Callable[[Any], Any]]]] = {}
"""Per message class, its fields in wire order with their checks (``_field_checker``), made at its first decode."""


def _compile_checkers(cls: type[WireMessage]) -> list[tuple[str, Callable[[Any], Any]]]:
    checkers = [(name, _field_checker(f"{cls.TYPE}.{name}", spec)) for name, spec in cls.rules().items()]
    _CHECKERS[cls] = checkers
    return checkers


def _field_checker(where: str, spec: FieldRule) -> Callable[[Any], Any]:
    """``_check`` for one field, with the rule's branch chosen once: what every decode of the field runs.

    ``type(value) is int`` is ``isinstance(value, int)`` without bool (bool is a subclass of int)."""
    if isinstance(spec, IntField):
        low, high = spec.low, spec.high

        def check_int(value: Any) -> int:
            if type(value) is not int:
                if isinstance(value, int) and not isinstance(value, bool):
                    return _check(where, value, spec)  # an int subclass: the general rule decides
                raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be int")
            if not low <= value <= high:
                raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where}={value} out of range")
            return value
        return check_int
    if isinstance(spec, FloatField):
        def check_float(value: Any) -> float:
            if type(value) is float and math.isfinite(value):
                return value
            return _check(where, value, spec)  # ints, and what is refused, with the general rule's message
        return check_float
    if isinstance(spec, BoolField):
        def check_bool(value: Any) -> bool:
            if value is True or value is False:
                return value
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be bool")
        return check_bool
    if isinstance(spec, StrField) and spec.pattern is not None and not spec.optional:
        max_len, match = spec.max_len, spec.pattern.match

        def check_str(value: Any) -> str:
            if type(value) is str and len(value) <= max_len and match(value):
                return value
            return _check(where, value, spec)
        return check_str
    if isinstance(spec, ArrayField):
        return _array_checker(where, spec)
    return lambda value: _check(where, value, spec)


_F32, _F16 = _DTYPES["float32"], _DTYPES["float16"]


def _split_values(data: bytes, count: int, head: int) -> np.ndarray:
    """The float32 values of a SPLIT array's bytes: ``head`` float32, then ``count - head`` float16."""
    out = np.empty(count, np.float32)
    out[:head] = np.frombuffer(data, dtype=_F32, count=head)
    out[head:] = np.frombuffer(data, dtype=_F16, offset=4 * head)
    return out


def _array_checker(where: str, spec: ArrayField) -> Callable[[Any], np.ndarray]:
    """``_check_array`` for one field: a well-formed array is taken in one pass of cheap tests; anything
    else goes to ``_check_array``, which finds what is wrong and says it the same way."""
    wire = {_CODE_OF[name]: (_DTYPES[name], np.dtype(spec.decoded_dtype or _DTYPES[name].newbyteorder("=")))
            for name in spec.dtypes}
    split = "float32" in spec.dtypes
    ndim, max_dims, max_bytes = spec.ndim, spec.max_dims, spec.max_bytes
    plain_len, split_len = ndim + 2, ndim + 3

    optional = spec.optional

    def check_array(value: Any) -> np.ndarray | None:
        if value is None and optional:
            return None
        if type(value) is list:
            size, data = len(value), value[-1] if value else None
            code = value[0] if size else None
            dtypes = wire.get(code) if type(code) is int else None
            if type(data) is bytes and ((dtypes is not None and size == plain_len)
                                        or (split and type(code) is int and code == SPLIT and size == split_len)):
                count = 1
                for d, cap in zip(value[1:ndim + 1], max_dims, strict=True):
                    if type(d) is not int or not 0 <= d <= cap:
                        break
                    count *= d
                else:
                    shape = value[1:ndim + 1]
                    if dtypes is not None:
                        dtype, decoded = dtypes
                        nbytes = count * dtype.itemsize
                        if nbytes <= max_bytes and len(data) == nbytes:
                            array = np.frombuffer(data, dtype=dtype).reshape(shape).astype(decoded)
                            if decoded.kind != "f" or np.isfinite(array).all():
                                return array
                    else:
                        head = value[ndim + 1]
                        if (type(head) is int and 0 <= head <= count and 4 * count <= max_bytes
                                and len(data) == 2 * count + 2 * head):
                            array = _split_values(data, count, head).reshape(shape)
                            if np.isfinite(array).all():
                                return array
        return _check_array(where, value, spec)
    return check_array


def _unpack(payload: bytes) -> Any:
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_str_len=4096,
            max_array_len=64,
            max_map_len=64,
            max_ext_len=0,
        )
    except msgpack.ExtraData as err:
        raise DecodeError(DecodeErrorKind.MALFORMED, "trailing bytes after the message") from err
    except ValueError as err:
        kind = DecodeErrorKind.TRUNCATED if "incomplete" in str(err) else DecodeErrorKind.MALFORMED
        raise DecodeError(kind, f"not a msgpack message ({err})") from err
    except Exception as err:  # msgpack raises a few unrelated types on hostile input
        raise DecodeError(DecodeErrorKind.MALFORMED, f"not a msgpack message ({err!r})") from err


def _encode_array(name: str, value: Any, spec: ArrayField) -> list[Any] | None:
    if value is None and spec.optional:
        return None
    if not isinstance(value, np.ndarray):
        raise ValueError(f"field {name} must be a numpy array, got {type(value).__name__}")
    if value.dtype.name not in _DTYPES:
        raise ValueError(f"field {name}: dtype {value.dtype} not in {spec.dtypes}")
    wire = np.ascontiguousarray(value, dtype=_DTYPES[value.dtype.name])
    if wire.dtype.name == "float32" and (tail := float16_tail(wire)):
        head = wire.size - tail
        flat = wire.reshape(-1)
        data = flat[:head].tobytes() + flat[head:].astype(_F16).tobytes()
        return [SPLIT, *value.shape, head, data]
    return [_CODE_OF[value.dtype.name], *value.shape, wire.tobytes()]


def _check(where: str, value: Any, spec: FieldRule) -> Any:
    if isinstance(spec, ArrayField):
        return _check_array(where, value, spec)
    if isinstance(spec, BoolField):
        if not isinstance(value, bool):
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be bool")
        return value
    if isinstance(spec, IntField):
        if not isinstance(value, int) or isinstance(value, bool):
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be int")
        if not spec.low <= value <= spec.high:
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where}={value} out of range")
        return value
    if isinstance(spec, FloatField):
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be a number")
        if not math.isfinite(value):
            raise DecodeError(DecodeErrorKind.NON_FINITE, f"{where}={value}")
        return float(value)
    if isinstance(spec, MetricsField):
        return {name: _check(f"{where}[{name}]", number, FloatField())
                for name, number in _map_items(where, value, spec.max_entries, METRIC_NAME, "metric name")}
    if isinstance(spec, TrafficField):
        return _check_traffic(where, value, spec)
    if isinstance(spec, StrField):
        if value is None and spec.optional:
            return None
        if not isinstance(value, str) or len(value) > spec.max_len:
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be a short string")
        if spec.pattern is not None and not spec.pattern.match(value):
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where}={value!r} has bad characters")
        return value
    raise AssertionError(f"no check for rule {spec!r}")


def _map_items(where: str, value: Any, max_entries: int, key_pattern: re.Pattern[str], what: str
               ) -> list[tuple[str, Any]]:
    """The entries of a map field whose keys must match ``key_pattern`` (a metric name, a topic)."""
    if not isinstance(value, dict) or len(value) > max_entries:
        raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be a map of <= {max_entries}")
    for key in value:
        if not (isinstance(key, str) and key_pattern.match(key)):
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} has a bad {what} {key!r}")
    return list(value.items())


def _check_traffic(where: str, value: Any, spec: TrafficField) -> dict[str, tuple[int, int]]:
    out = {}
    for topic, counts in _map_items(where, value, spec.max_entries, TOPIC_NAME, "topic"):
        if not (isinstance(counts, list | tuple) and len(counts) == 2):
            raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where}[{topic}] must be [bytes, messages]")
        nbytes, messages = (_check(f"{where}[{topic}]", n, IntField()) for n in counts)
        out[topic] = (nbytes, messages)
    return out


def _check_array(where: str, value: Any, spec: ArrayField) -> np.ndarray | None:
    if value is None and spec.optional:
        return None
    form = f"[dtype, *{spec.ndim} dims, bytes]"
    if not (isinstance(value, list) and len(value) >= 2):
        raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be {form}")
    code, data = value[0], value[-1]
    split = code == SPLIT and isinstance(code, int) and not isinstance(code, bool) and "float32" in spec.dtypes
    dtype_name = DTYPE_CODES.get(code) if isinstance(code, int) and not isinstance(code, bool) else None
    if not split and dtype_name not in spec.dtypes:
        allowed = {c: n for c, n in DTYPE_CODES.items() if n in spec.dtypes}
        raise DecodeError(DecodeErrorKind.BAD_DTYPE, f"{where} dtype code {code!r} not in {allowed}")
    shape = value[1:spec.ndim + 1]
    if not (
        len(value) == spec.ndim + (3 if split else 2)
        and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise DecodeError(DecodeErrorKind.BAD_SHAPE, f"{where} {value[1:-1]!r} is not a rank-{spec.ndim} shape")
    if any(d > cap for d, cap in zip(shape, spec.max_dims, strict=True)):
        raise DecodeError(DecodeErrorKind.OVERSIZE, f"{where} shape {shape} exceeds {spec.max_dims}")
    count = math.prod(shape)
    itemsize = 4 if split else _DTYPES[dtype_name].itemsize
    if count * itemsize > spec.max_bytes:
        raise DecodeError(DecodeErrorKind.OVERSIZE, f"{where} is {count * itemsize} bytes > {spec.max_bytes}")
    head = value[spec.ndim + 1] if split else count
    if split and not (isinstance(head, int) and not isinstance(head, bool) and 0 <= head <= count):
        raise DecodeError(DecodeErrorKind.BAD_SHAPE, f"{where}: float32 head {head!r} of {count} values")
    nbytes = 4 * head + 2 * (count - head) if split else count * itemsize
    if not isinstance(data, bytes) or len(data) != nbytes:
        got = len(data) if isinstance(data, bytes) else type(data).__name__
        raise DecodeError(DecodeErrorKind.BAD_SHAPE, f"{where}: {got} bytes for shape {shape}")
    if split:
        array = _split_values(data, count, head).reshape(shape)
    else:
        dtype = _DTYPES[dtype_name]
        array = np.frombuffer(data, dtype=dtype).reshape(shape).astype(spec.decoded_dtype or dtype.newbyteorder("="))
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise DecodeError(DecodeErrorKind.NON_FINITE, f"{where} holds NaN or Inf")
    return array
