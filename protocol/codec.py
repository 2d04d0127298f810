"""msgpack codec for the schemas: ``encode(msg) -> bytes``, ``decode(bytes) -> msg``.

Wire layout: a msgpack map ``{"v": version, "t": type, <header and fields>}``;
an array travels as ``[dtype, shape, raw little-endian bytes]``. ``decode``
checks everything a hostile sender could get wrong (size, version, type, field
set, scalar types and ranges, dtype whitelist, shape caps and byte count,
finiteness) and raises only ``DecodeError``.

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
    MESSAGE_TYPES,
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

_VERSION_KEY, _TYPE_KEY = "v", "t"
_DTYPES = {name: np.dtype(name).newbyteorder("<")
           for name in ("uint8", "int32", "int64", "float16", "float32")}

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


def encode(message: WireMessage) -> bytes:
    """Serialise a message; raises ``ValueError`` if it breaks its own schema."""
    body: dict[str, Any] = {_VERSION_KEY: SCHEMA_VERSION, _TYPE_KEY: message.TYPE}
    for name, spec in type(message).rules().items():
        value = getattr(message, name)
        body[name] = _encode_array(name, value, spec) if isinstance(spec, ArrayField) else value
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
    if not isinstance(body, dict):
        raise DecodeError(DecodeErrorKind.MALFORMED, f"top level is {type(body).__name__}, not map")
    version = body.pop(_VERSION_KEY, None)
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise DecodeError(DecodeErrorKind.WRONG_VERSION, f"version {version!r} != {SCHEMA_VERSION}")
    type_name = body.pop(_TYPE_KEY, None)
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise DecodeError(DecodeErrorKind.WRONG_TYPE, f"unknown message type {type_name!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(DecodeErrorKind.WRONG_TYPE, f"got {cls.TYPE}, expected {expected.TYPE}")
    checkers = _CHECKERS.get(cls) or _compile_checkers(cls)
    if body.keys() - checkers.keys():
        unknown = sorted(str(k) for k in body if k not in checkers)
        raise DecodeError(DecodeErrorKind.UNKNOWN_FIELD, f"{cls.TYPE}: unknown fields {unknown}")
    values = {}
    for name, check in checkers.items():
        if name not in body:
            raise DecodeError(DecodeErrorKind.MISSING_FIELD, f"{cls.TYPE}.{name} missing")
        values[name] = check(body[name])
    return cls(**values)  # type: ignore[return-value]


_CHECKERS: dict[type, dict[str, Callable[[Any], Any]]] = {}
"""Per message class, field name -> its check (``_field_checker``), made at its first decode."""


def _compile_checkers(cls: type[WireMessage]) -> dict[str, Callable[[Any], Any]]:
    checkers = {name: _field_checker(f"{cls.TYPE}.{name}", spec) for name, spec in cls.rules().items()}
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


def _array_checker(where: str, spec: ArrayField) -> Callable[[Any], np.ndarray]:
    """``_check_array`` for one field: a well-formed array is taken in one pass of cheap tests; anything
    else goes to ``_check_array``, which finds what is wrong and says it the same way."""
    wire = {name: (_DTYPES[name], np.dtype(spec.decoded_dtype or _DTYPES[name].newbyteorder("=")))
            for name in spec.dtypes}
    ndim, max_dims, max_bytes = spec.ndim, spec.max_dims, spec.max_bytes

    def check_array(value: Any) -> np.ndarray:
        if type(value) is list and len(value) == 3:
            dtype_name, shape, data = value
            dtypes = wire.get(dtype_name) if type(dtype_name) is str else None
            if dtypes is not None and type(shape) is list and len(shape) == ndim and type(data) is bytes:
                count = 1
                for d, cap in zip(shape, max_dims, strict=True):
                    if type(d) is not int or not 0 <= d <= cap:
                        break
                    count *= d
                else:
                    dtype, decoded = dtypes
                    nbytes = count * dtype.itemsize
                    if nbytes <= max_bytes and len(data) == nbytes:
                        array = np.frombuffer(data, dtype=dtype).reshape(shape).astype(decoded)
                        if decoded.kind != "f" or np.isfinite(array).all():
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


def _encode_array(name: str, value: Any, spec: ArrayField) -> list[Any]:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"field {name} must be a numpy array, got {type(value).__name__}")
    if value.dtype.name not in _DTYPES:
        raise ValueError(f"field {name}: dtype {value.dtype} not in {spec.dtypes}")
    wire = np.ascontiguousarray(value, dtype=_DTYPES[value.dtype.name])
    return [value.dtype.name, list(value.shape), wire.tobytes()]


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


def _check_array(where: str, value: Any, spec: ArrayField) -> np.ndarray:
    if not (isinstance(value, list) and len(value) == 3):
        raise DecodeError(DecodeErrorKind.BAD_FIELD, f"{where} must be [dtype, shape, bytes]")
    dtype_name, shape, data = value
    if not isinstance(dtype_name, str) or dtype_name not in spec.dtypes:
        raise DecodeError(DecodeErrorKind.BAD_DTYPE, f"{where} dtype {dtype_name!r} not in {spec.dtypes}")
    if not (
        isinstance(shape, list)
        and len(shape) == spec.ndim
        and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise DecodeError(DecodeErrorKind.BAD_SHAPE, f"{where} shape {shape!r} is not rank {spec.ndim}")
    if any(d > cap for d, cap in zip(shape, spec.max_dims, strict=True)):
        raise DecodeError(DecodeErrorKind.OVERSIZE, f"{where} shape {shape} exceeds {spec.max_dims}")
    dtype = _DTYPES[dtype_name]
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > spec.max_bytes:
        raise DecodeError(DecodeErrorKind.OVERSIZE, f"{where} is {nbytes} bytes > {spec.max_bytes}")
    if not isinstance(data, bytes) or len(data) != nbytes:
        got = len(data) if isinstance(data, bytes) else type(data).__name__
        raise DecodeError(DecodeErrorKind.BAD_SHAPE, f"{where}: {got} bytes for shape {shape}")
    array = np.frombuffer(data, dtype=dtype).reshape(shape).astype(spec.decoded_dtype or dtype.newbyteorder("="))
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise DecodeError(DecodeErrorKind.NON_FINITE, f"{where} holds NaN or Inf")
    return array
