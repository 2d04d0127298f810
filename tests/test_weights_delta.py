"""Actor weight sendings as deltas (``protocol.weights_delta``): exact round trips over many sendings, a wrong base
detected, every malformed or hostile payload refused by name, and both ends of the sendings (keys when due or asked
for). No bus: the bytes on the wire are tested in test_node_agent.py, test_node_critic.py and the equivalence test."""

from __future__ import annotations

import functools
import lzma
import time
import zlib

import numpy as np
import pytest
import torch

from common.nn import flat_weights
from protocol.codec import decode, encode, wire_floats
from protocol.schemas import ActorWeights
from protocol.weights_delta import (
    HEADER,
    LZMA,
    LZMA_FILTERS,
    WHOLE,
    WeightsPayloadError,
    WeightsReceiver,
    WeightsSender,
    decode_weights,
    encode_weights,
    weights_checksum,
)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@functools.cache
def _actor_sendings(dtype: str, count: int = 8) -> list[np.ndarray]:
    """A real actor as built, then ``count`` consecutive sendings of it trained by Adam, as the wire carries them
    (``wire_floats``)."""
    torch.manual_seed(0)
    actor = torch.nn.Sequential(torch.nn.Linear(40, 64), torch.nn.ReLU(), torch.nn.Linear(64, 6), torch.nn.Tanh())
    opt = torch.optim.Adam(actor.parameters(), lr=5e-4)
    x = torch.randn(256, 40)
    sendings = [wire_floats(flat_weights(actor), dtype)]
    for _ in range(count):
        for _ in range(20):  # the actor updates between two sendings
            opt.zero_grad()
            (actor(x) - 0.3).pow(2).mean().backward()
            opt.step()
        sendings.append(wire_floats(flat_weights(actor), dtype))
    return sendings


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_a_chain_of_deltas_decodes_bit_for_bit_and_costs_less_than_the_weights(dtype: str) -> None:
    initial, *sendings = _actor_sendings(dtype)
    sender, receiver = WeightsSender(key_every=0), WeightsReceiver(initial)  # both ends built the same actor
    sender.start("uav1", initial)
    for version, values in enumerate(sendings, start=1):
        fields = sender.fields("uav1", version, values)
        assert fields["base"] == version - 1  # the first on sending 0, the actor as built
        message = decode(encode(ActorWeights(run="r", sender="critic", episode=0, step=version, **fields)))
        got = receiver.decode(message.version, message.base, message.count, message.checksum,
                              message.payload.tobytes())
        assert _same_bits(got, values), version
        receiver.hold(message.version, got, message.checksum)
        # A delta: most weights moved by a few units in the last place.
        assert message.payload.size < 0.8 * values.nbytes, (version, message.payload.size, values.nbytes)
        assert message.payload.size < len(encode_weights(None, values))


def test_every_bit_pattern_survives_a_delta_signed_zeros_subnormals_infinities_and_nans_included() -> None:
    rng = np.random.default_rng(0)
    for uint, float_type in ((np.uint16, np.float16), (np.uint32, np.float32)):
        bits = np.iinfo(uint).max
        for _ in range(20):
            previous = rng.integers(0, bits, 2_000, dtype=uint, endpoint=True).view(float_type)
            current = rng.integers(0, bits, 2_000, dtype=uint, endpoint=True).view(float_type)
            current[:8] = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-7, -1e-7, 65504], float_type)
            for base in (previous, None):
                assert _same_bits(decode_weights(base, encode_weights(base, current), current.size), current)
    empty = np.zeros(0, np.float16)
    assert _same_bits(decode_weights(empty, encode_weights(empty, empty), 0), empty)


def test_a_delta_applied_to_another_base_is_detected_never_acted_on() -> None:
    first, second, third = _actor_sendings("float16")[1:4]
    sender, receiver = WeightsSender(key_every=0), WeightsReceiver()  # not started: the first sending goes whole
    key, delta = sender.fields("uav1", 1, first), sender.fields("uav1", 2, second)
    assert (key["base"], delta["base"]) == (WHOLE, 1)

    def take(fields: dict) -> np.ndarray:
        return receiver.decode(fields["version"], fields["base"], fields["count"], fields["checksum"],
                               fields["payload"].tobytes())

    with pytest.raises(WeightsPayloadError) as missing:  # a delta before any key: nothing held
        take(delta)
    assert missing.value.reason == "weights_base_missing"
    receiver.hold(1, third, weights_checksum(third))  # holds "sending 1", but other values than the critic sent
    with pytest.raises(WeightsPayloadError) as wrong:
        take(delta)
    assert wrong.value.reason == "weights_wrong_base"
    receiver.hold(1, take(key), key["checksum"])
    assert _same_bits(take(delta), second)
    forged = dict(key, checksum=(key["checksum"] + 1) % 2**32)
    with pytest.raises(WeightsPayloadError) as bad:
        take(forged)
    assert bad.value.reason == "weights_bad_checksum"
    nan = np.full(first.size, np.nan, np.float16)
    with pytest.raises(WeightsPayloadError) as not_finite:
        receiver.decode(3, WHOLE, nan.size, weights_checksum(nan), encode_weights(None, nan))
    assert not_finite.value.reason == "weights_not_finite"


def test_truncated_oversized_garbage_and_bomb_payloads_are_refused_by_name() -> None:
    previous, current = _actor_sendings("float16")[1:3]
    n = current.size
    good = encode_weights(previous, current)

    def refused(payload: bytes, count: int = n, base: np.ndarray | None = previous) -> str:
        with pytest.raises(WeightsPayloadError) as err:
            decode_weights(base, payload, count)
        return str(err.value)

    assert "cut short" in refused(good[:-20])
    assert "cut short" in refused(good[:HEADER])
    assert "no header" in refused(good[:1])
    assert "after the stream" in refused(good + b"\0")
    assert "more than" in refused(good, count=n - 1, base=previous[:-1])  # inflates past what was announced
    assert "cut short" in refused(good, count=n + 1, base=np.zeros(n + 1, np.float16))
    assert "not an LZMA2 stream" in refused(good[:HEADER] + b"\xff" * 64)
    assert "dtype code 9" in refused(bytes((9,)) + good[1:])
    assert "compression code 0" in refused(good[:1] + bytes((0,)) + zlib.compress(current.tobytes()))
    assert "base float32" in refused(good, base=previous.astype(np.float32))
    # A bomb: 20 MB of zeros in 3 KB. Inflating stops at the expected size, at once, whatever the stream holds.
    bomb = bytes((3, LZMA)) + lzma.compress(bytes(2 * 10**7), format=lzma.FORMAT_RAW, filters=LZMA_FILTERS)
    assert len(bomb) < 10**4
    started = time.monotonic()
    assert "more than 200 bytes" in refused(bomb, count=100, base=None)
    assert time.monotonic() - started < 1.0
    with pytest.raises(ValueError, match="send a key"):
        encode_weights(previous.astype(np.float32), current)


def test_the_critics_end_sends_keys_first_when_due_and_when_asked_at_most_once_a_resend_interval() -> None:
    initial, a, b, c = _actor_sendings("float16")[:4]
    sender = WeightsSender(key_every=3, resend_s=0.5)
    sender.start("uav1", initial)
    assert sender.key_for("uav1", 1, now=0.0) is None  # nothing sent yet: the initial weights each end has
    bases = [sender.fields("uav1", 1, a)["base"], sender.fields("uav1", 2, b)["base"],
             sender.fields("uav1", 3, c)["base"], sender.fields("uav1", 4, a)["base"],
             sender.fields("uav1", 5, c.astype(np.float32))["base"]]  # a value beyond float16: a new dtype
    assert bases == [0, 1, WHOLE, 3, WHOLE]
    assert sender.fields("uav2", 5, a)["base"] == WHOLE  # each agent its own chain; not started: whole
    assert sender.key_for("uav1", 6, now=10.0) is None  # a sending not made yet: a forgery
    assert sender.key_for("uav3", 1, now=10.0) is None  # nothing sent to it
    whole = sender.key_for("uav1", 5, now=10.0)
    assert (whole["version"], whole["base"]) == (5, WHOLE)
    assert _same_bits(decode_weights(None, whole["payload"].tobytes(), whole["count"]), c.astype(np.float32))
    assert sender.key_for("uav1", 4, now=10.2) is None  # answered already: the agent's requests sent again
    assert sender.key_for("uav1", 5, now=10.6)["version"] == 5  # a resend interval later: asked again, sent again
    assert (sender.keys_sent, sender.keys_asked) == (5, 2)
    sender.forget()  # the critic resumed: what the agents hold is unknown
    assert sender.fields("uav1", 6, b)["base"] == WHOLE
    with pytest.raises(ValueError, match="actor_sync_key_every"):
        WeightsSender(key_every=-1)
