"""Codec: every schema round-trips, and every kind of bad input raises DecodeError only."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.codec import DTYPE_CODES, MAX_PAYLOAD_BYTES, SPLIT, decode, encode, wire_floats, wire_ids, wire_rounded
from protocol.errors import DecodeError, DecodeErrorKind
from protocol.examples import example_messages
from protocol.schemas import (
    MESSAGE_TYPES,
    NAME_PATTERN,
    SCHEMA_VERSION,
    ArrayField,
    BatchReply,
    BatchRequest,
    BoolField,
    FloatField,
    IntField,
    MetricsField,
    StateMessage,
    StrField,
    TrafficField,
)

names = st.from_regex(NAME_PATTERN, fullmatch=True)
DTYPE_CODES_BY_NAME = {name: code for code, name in DTYPE_CODES.items()}


def strategy_for(rule) -> st.SearchStrategy:
    """Values that obey one field rule (small arrays, to keep examples fast)."""
    if isinstance(rule, IntField):
        return st.integers(rule.low, min(rule.high, 2**40))
    if isinstance(rule, FloatField):
        return st.floats(allow_nan=False, allow_infinity=False)
    if isinstance(rule, BoolField):
        return st.booleans()
    if isinstance(rule, StrField):
        base = names if rule.pattern is not None else st.text(max_size=rule.max_len)
        return st.none() | base if rule.optional else base
    if isinstance(rule, MetricsField):
        metric = st.from_regex(r"[a-z][a-z_/]{0,20}", fullmatch=True)
        return st.dictionaries(metric, st.floats(allow_nan=False, allow_infinity=False), max_size=6)
    if isinstance(rule, TrafficField):
        topic = st.tuples(names, names, names).map("/".join)
        count = st.integers(0, 2**40)
        return st.dictionaries(topic, st.tuples(count, count), max_size=6)
    if isinstance(rule, ArrayField):
        dims = st.tuples(*[st.integers(0, min(cap, 5)) for cap in rule.max_dims])

        def array(dtype: str, shape: tuple[int, ...]) -> st.SearchStrategy:
            n = int(np.prod(shape))
            if dtype == "float16":
                elems = st.floats(-6e4, 6e4, width=16, allow_nan=False)
            elif dtype.startswith("float"):
                elems = st.floats(-1e6, 1e6, width=32, allow_nan=False)
            else:
                info = np.iinfo(dtype)
                elems = st.integers(int(info.min), int(info.max))
            return st.lists(elems, min_size=n, max_size=n).map(
                lambda xs: np.array(xs, dtype=dtype).reshape(shape)
            )

        return st.tuples(st.sampled_from(rule.dtypes), dims).flatmap(lambda ds: array(*ds))
    raise AssertionError(rule)


def as_decoded(message):
    """``message`` as a receiver sees it: compact wire dtypes widened (``ArrayField.decoded_dtype``)."""
    widened = {name: getattr(message, name).astype(rule.decoded_dtype)
               for name, rule in type(message).rules().items()
               if isinstance(rule, ArrayField) and rule.decoded_dtype is not None}
    return dataclasses.replace(message, **widened)


def message_strategy(cls) -> st.SearchStrategy:
    return st.fixed_dictionaries({k: strategy_for(r) for k, r in cls.rules().items()}).map(
        lambda kw: cls(**kw)
    )


@pytest.mark.parametrize("type_name", sorted(MESSAGE_TYPES))
def test_every_schema_round_trips(type_name: str) -> None:
    cls = MESSAGE_TYPES[type_name]

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(message_strategy(cls))
    def check(message) -> None:
        decoded = decode(encode(message), cls)
        assert decoded == as_decoded(message)
        for f in dataclasses.fields(cls):
            value = getattr(decoded, f.name)
            if isinstance(value, np.ndarray):
                assert value.flags.writeable

    check()


def _valid_body() -> list:
    message = StateMessage(run="r", sender="sim", episode=1, step=2, vector=np.arange(12, dtype=np.float32) + 0.1)
    return msgpack.unpackb(encode(message))


def _at(cls, name: str) -> int:
    """Where field ``name`` of ``cls`` sits in the positional wire array (after the version and the type code)."""
    return 2 + list(cls.rules()).index(name)


def _with(body: list, name: str, value, cls=StateMessage) -> list:
    body = list(body)
    body[_at(cls, name)] = value
    return body


def _pack(body) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def _expect(kind: DecodeErrorKind, payload: bytes, expected=StateMessage) -> None:
    with pytest.raises(DecodeError) as info:
        decode(payload, expected)
    assert info.value.kind is kind, str(info.value)


def test_the_wire_is_a_positional_array_with_no_string_keys() -> None:
    body = _valid_body()
    assert body[:2] == [SCHEMA_VERSION, StateMessage.CODE]
    assert body[2:7] == ["r", "sim", 1, 2, 0]  # run, sender, episode, step, epoch
    code, length, data = body[_at(StateMessage, "vector")]
    assert (code, length, len(data)) == (DTYPE_CODES_BY_NAME["float32"], 12, 48)


def test_truncated() -> None:
    payload = encode(StateMessage(run="r", sender="s", episode=0, step=0, vector=np.ones(12, np.float32) / 3))
    for cut in (1, len(payload) // 2, len(payload) - 1):
        _expect(DecodeErrorKind.TRUNCATED, payload[:cut])


def test_malformed_not_an_array_or_trailing_bytes() -> None:
    _expect(DecodeErrorKind.MALFORMED, _pack("a string"))
    _expect(DecodeErrorKind.MALFORMED, _pack(7))
    _expect(DecodeErrorKind.MALFORMED, b"\xc1")  # a byte msgpack never uses
    _expect(DecodeErrorKind.MALFORMED, _pack(_valid_body()) + b"\x00")


def test_wrong_version() -> None:
    for version in (SCHEMA_VERSION + 1, 0, "1", None, True, 6.0):
        _expect(DecodeErrorKind.WRONG_VERSION, _pack([version, *_valid_body()[1:]]))
    _expect(DecodeErrorKind.WRONG_VERSION, _pack([]))
    # The layout of schema version 5 and before: a map with string keys.
    _expect(DecodeErrorKind.WRONG_VERSION, _pack({"v": 5, "t": "state", "run": "r", "sender": "sim"}))


def test_wrong_type() -> None:
    for code in (99, -1, "state", None, True, 1.0):
        _expect(DecodeErrorKind.WRONG_TYPE, _pack([SCHEMA_VERSION, code, *_valid_body()[2:]]))
    _expect(DecodeErrorKind.WRONG_TYPE, _pack([SCHEMA_VERSION]))
    image = example_messages("r", 0, np.random.default_rng(0))[1][2]
    _expect(DecodeErrorKind.WRONG_TYPE, encode(image), StateMessage)


def test_unknown_and_missing_fields() -> None:
    _expect(DecodeErrorKind.UNKNOWN_FIELD, _pack([*_valid_body(), 1]))
    _expect(DecodeErrorKind.MISSING_FIELD, _pack(_valid_body()[:-1]))
    _expect(DecodeErrorKind.MISSING_FIELD, _pack(_valid_body()[:2]))


@pytest.mark.parametrize(
    "field,value",
    [("step", -1), ("step", 1.5), ("step", True), ("run", "a/b"), ("run", ""), ("sender", "x" * 65),
     ("sender", None), ("episode", "3"), ("epoch", -1), ("vector", "not an array"), ("vector", [1]),
     ("vector", {"a": 1.0})],
)
def test_bad_scalar_fields(field: str, value) -> None:
    _expect(DecodeErrorKind.BAD_FIELD, _pack(_with(_valid_body(), field, value)))


def test_bad_dtype() -> None:
    for code in (99, -1, DTYPE_CODES_BY_NAME["uint8"], DTYPE_CODES_BY_NAME["float16"], "float32", "<f4", None, True,
                 4.0):
        vector = list(_valid_body()[_at(StateMessage, "vector")])
        vector[0] = code
        _expect(DecodeErrorKind.BAD_DTYPE, _pack(_with(_valid_body(), "vector", vector)))


def test_bad_shape() -> None:
    code, _, data = _valid_body()[_at(StateMessage, "vector")]
    for vector in ([code, 3, 4, data],  # rank 2 for a vector
                   [code, 13, data],  # byte count does not match
                   [code, -12, data], [code, True, data], [code, 12.0, data], [code, None, data],
                   [code, 12, data[:-1]], [code, 12, "text"], [code, 12, None]):
        _expect(DecodeErrorKind.BAD_SHAPE, _pack(_with(_valid_body(), "vector", vector)))


def test_non_finite() -> None:
    for bad in (np.nan, np.inf, -np.inf):
        vector = np.zeros(12, np.float32)
        vector[3] = bad
        _expect(DecodeErrorKind.NON_FINITE,
                _pack(_with(_valid_body(), "vector", [DTYPE_CODES_BY_NAME["float32"], 12, vector.tobytes()])))
    outcome = example_messages("r", 0, np.random.default_rng(0))[2][2]
    body = _with(msgpack.unpackb(encode(outcome)), "reward", float("nan"), type(outcome))
    _expect(DecodeErrorKind.NON_FINITE, _pack(body), type(outcome))


def test_bad_metrics_map() -> None:
    metrics = next(m for s, _, m in example_messages("r", 0, np.random.default_rng(0)) if s is keys.CRITIC_METRICS)
    body = msgpack.unpackb(encode(metrics))
    for values in ({"a b": 1.0}, {"x": "1"}, [1.0], {f"m{i}": 1.0 for i in range(49)}):
        _expect(DecodeErrorKind.BAD_FIELD, _pack(_with(body, "values", values, type(metrics))), type(metrics))
    _expect(DecodeErrorKind.NON_FINITE, _pack(_with(body, "values", {"x": float("inf")}, type(metrics))),
            type(metrics))


def test_oversize() -> None:
    _expect(DecodeErrorKind.OVERSIZE, b"\x00" * (MAX_PAYLOAD_BYTES + 1))
    code, _, data = _valid_body()[_at(StateMessage, "vector")]
    _expect(DecodeErrorKind.OVERSIZE, _pack(_with(_valid_body(), "vector", [code, 10**9, data])))  # before allocating


def test_encode_refuses_what_decode_would_refuse() -> None:
    with pytest.raises(ValueError, match="non_finite"):
        encode(StateMessage(run="r", sender="s", episode=0, step=0, vector=np.full(3, np.nan, np.float32)))
    with pytest.raises(ValueError, match="bad_dtype"):
        encode(StateMessage(run="r", sender="s", episode=0, step=0, vector=np.zeros(3, np.int64)))


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_raise_only_decode_error(payload: bytes) -> None:
    try:
        decode(payload)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_corrupted_valid_payloads_raise_only_decode_error(data) -> None:
    examples = example_messages("r", 3, np.random.default_rng(0))
    _, _, message = examples[data.draw(st.integers(0, len(examples) - 1))]
    payload = bytearray(encode(message))
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    try:
        decoded = decode(bytes(payload))
    except DecodeError:
        return
    # A flip that still decodes must still satisfy every rule: re-encoding accepts it.
    assert decode(encode(decoded)) == decoded


def _reply(actions: np.ndarray) -> BatchReply:
    return BatchReply(run="r", sender="uav1", episode=0, step=1, batch_id=2, actions=actions, target_actions=actions)


def test_update_traffic_as_float16_is_half_the_bytes_and_decodes_as_float32() -> None:
    values = np.random.default_rng(0).uniform(-1, 1, (256, 6)).astype(np.float32)
    wide, compact = encode(_reply(wire_floats(values, "float32"))), encode(_reply(wire_floats(values, "float16")))
    assert len(compact) < 0.52 * len(wide)
    decoded = decode(compact, BatchReply)
    assert decoded.actions.dtype == decoded.target_actions.dtype == np.float32  # no math on float16
    np.testing.assert_array_equal(decoded.actions, wire_rounded(values, "float16"))
    assert 0 < np.abs(decoded.actions - values).max() <= 2**-11  # half a float16 step near 1
    np.testing.assert_array_equal(decode(wide, BatchReply).actions, values)  # float32: exact
    np.testing.assert_array_equal(wire_rounded(values, "float32"), values)


def test_a_value_beyond_float16_travels_as_float32_never_as_inf() -> None:
    values = np.array([[1.0, 7e4]], np.float32)
    assert wire_floats(values, "float16").dtype == np.float32
    np.testing.assert_array_equal(decode(encode(_reply(wire_floats(values, "float16"))), BatchReply).actions, values)
    body = msgpack.unpackb(encode(_reply(wire_floats(np.ones((1, 2), np.float32), "float16"))))
    body[_at(BatchReply, "actions")][-1] = np.array([[1.0, np.inf]], np.float16).tobytes()  # it overflowed anyway
    _expect(DecodeErrorKind.NON_FINITE, _pack(body), BatchReply)
    with pytest.raises(ValueError, match="wire dtype"):
        wire_floats(values, "bfloat16")


def test_float16_only_where_the_schema_allows_it() -> None:
    with pytest.raises(ValueError, match="bad_dtype"):
        encode(StateMessage(run="r", sender="s", episode=0, step=0, vector=np.zeros(3, np.float16)))


def test_step_ids_travel_as_int32_while_they_fit() -> None:
    assert wire_ids(np.array([0, 2**31 - 1])).dtype == np.int32
    assert wire_ids(np.array([0, 2**31])).dtype == np.int64
    for ids in (np.arange(256) * 1000, np.array([5, 2**40])):
        request = BatchRequest(run="r", sender="critic", episode=0, step=1, batch_id=1, gradients_before=0,
                               steps=wire_ids(ids), next_steps=wire_ids(ids + 1),
                               observations=np.zeros((0, 4), np.float32),
                               next_observations=np.zeros((0, 4), np.float32), want_policy_actions=False)
        decoded = decode(encode(request), BatchRequest)
        assert decoded.steps.dtype == np.int64
        np.testing.assert_array_equal(decoded.next_steps, ids + 1)


def test_bad_traffic_map() -> None:
    traffic = next(m for s, _, m in example_messages("r", 0, np.random.default_rng(0)) if s is keys.AGENT_TRAFFIC)
    body = msgpack.unpackb(encode(traffic))
    for sent in ({"agent/uav1": [1, 1]}, {"agent/uav 1/x": [1, 1]}, {"agent/uav1/x": [1]},
                 {"agent/uav1/x": [-1, 1]}, {"agent/uav1/x": [1.5, 1]}, {"agent/uav1/x": "1,1"}, [1, 1]):
        _expect(DecodeErrorKind.BAD_FIELD, _pack(_with(body, "sent", sent, type(traffic))), type(traffic))
    too_many = {f"agent/uav1/s{i}": [1, 1] for i in range(65)}  # msgpack's own map cap refuses it first
    _expect(DecodeErrorKind.MALFORMED, _pack(_with(body, "sent", too_many, type(traffic))), type(traffic))


U8, I32, I64, F16, F32 = (DTYPE_CODES_BY_NAME[n] for n in ("uint8", "int32", "int64", "float16", "float32"))
HOSTILE_VALUES = [True, False, None, 0, -1, 1, 2**62, 2**62 + 1, 2**63, 1.5, -0.0, float("nan"), float("inf"), "",
                  "x", "a/b", "é" * 70, b"raw", [], [1, 2], {}, {"a": 1.0}, [F32, 2, b"\0" * 8],
                  [F32, 2, b"\0" * 7], [7, 1, b"\0" * 8], [F32, True, b""], [True, 1, b"\0" * 4],
                  [F32, -1, b""], [F32, 1, 1, b"\0" * 4], [I64, 1, b"\0" * 8], [F32, 1.0, b"\0" * 4],
                  [F32, 1, np.float32(np.nan).tobytes()], [F16, 2, b"\0\x7c" * 2], [F16, 1, 1, b"\0\x7c"],
                  [U8, 1, 2, 2, b"\0" * 4], [F32, 0, b""], [I32, 2, b"\1\0\0\0" * 2], [I32, 1, 2, b"\1\0" * 4],
                  [SPLIT, 2, 1, b"\0" * 6], [SPLIT, 2, 0, b"\0" * 4], [SPLIT, 2, 3, b"\0" * 10], [SPLIT, 2, -1, b""],
                  [SPLIT, 2, True, b"\0" * 6], [SPLIT, 2, 1.0, b"\0" * 6], [SPLIT, 2, 1, b"\0" * 5],
                  [SPLIT, 2, b"\0" * 6], [SPLIT, 1, 2, 1, b"\0" * 6], [SPLIT, 1, 2, 0, b"\0" * 4],
                  [SPLIT, 2, 1, b"\0" * 4 + b"\0\x7c"], [SPLIT, 2, 2, np.float32([1, np.inf]).tobytes()],
                  [SPLIT, 10**9, 0, b""], [float(SPLIT), 2, 1, b"\0" * 6], [float(F32), 2, b"\0" * 8]]


def _general_decode(payload: bytes, cls):
    """The rules applied by the general ``_check`` alone: what the compiled checks must agree with."""
    from protocol.codec import _check
    body = msgpack.unpackb(payload, raw=False)
    return cls(**{name: _check(f"{cls.TYPE}.{name}", value, spec)
                  for (name, spec), value in zip(cls.rules().items(), body[2:], strict=True)})


@pytest.mark.parametrize("type_name", sorted(MESSAGE_TYPES))
def test_compiled_field_checks_take_and_refuse_exactly_what_the_general_rules_do(type_name: str) -> None:
    cls = MESSAGE_TYPES[type_name]
    message = next(m for _, _, m in example_messages("r", 3, np.random.default_rng(0)) if type(m) is cls)
    body = msgpack.unpackb(encode(message), raw=False)
    for name in cls.rules():
        for value in HOSTILE_VALUES:
            payload = _pack(_with(body, name, value, cls))
            try:
                expected = _general_decode(payload, cls)
            except DecodeError as err:
                with pytest.raises(DecodeError) as got:
                    decode(payload, cls)
                assert (got.value.kind, str(got.value)) == (err.kind, str(err)), (name, value)
            else:
                assert decode(payload, cls) == expected, (name, value)
