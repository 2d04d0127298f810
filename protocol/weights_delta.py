"""Actor weight sendings as lossless deltas against the sending the agent holds (pure: no bus, no learner).

With the actors trained at the critic, each agent gets its actor's flat weights every ``actor_sync_every``
transitions, as the wire carries them (float16 with ``update_wire_dtype = float16``, else float32). Plain float16
weights hardly compress (zlib takes 7-12% off), but two sendings 200 transitions apart differ by a few dozen units in
the last place in most weights. So a sending travels as its difference from the one before it, exactly:

1. each value's bit pattern (uint16 for float16, uint32 for float32) is mapped to an unsigned integer that orders
   as the values do (``_ordered``: sign bit set for positive values, every bit flipped for negative ones), so that
   neighbouring floats are neighbouring integers, across zero and binade boundaries too;
2. the difference from the base's integers, modulo 2^bits (invertible whatever the values), is zigzag-coded
   (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...): a move of a few units in the last place has its high byte zero;
3. the bytes are shuffled, every value's lowest byte first, then the next (``_shuffle``), and compressed (LZMA2,
   raw, ``LZMA_FILTERS``).

A key sending is the same against no base (the difference from zero). Decoding undoes it bit for bit, so an agent
acts with the very values the critic sent, and learning, and the distributed = serial equivalence, stay exact.
Sending 0 is the actor as both ends built it from the agent's seed (the critic's copy before its first update, the
agent's actor at its start: the same values), so even the first sending, at the end of the warm-up, is a delta.

The payload is ``[dtype code, compression code, compressed bytes]`` (dtype codes as ``protocol.codec.DTYPE_CODES``).
Which sending a delta is against travels in the message (``ActorWeights.base``), with a CRC-32 of the result
(``weights_checksum``), so a wrong base is detected and never applied. Decoding refuses, with ``WeightsPayloadError``,
whatever a hostile or broken sender could get wrong: an unknown dtype or compression, a base of another dtype or
size, and a compressed stream that is cut short, has bytes after its end, or inflates to more or fewer bytes than
``count`` values (decompression stops at the expected size: no zip bomb can make it allocate more).
"""

from __future__ import annotations

import lzma
import zlib
from dataclasses import dataclass

import numpy as np

DTYPE_CODES = {3: np.dtype("<f2"), 4: np.dtype("<f4")}
"""The dtypes a sending may have, by the code ``protocol.codec.DTYPE_CODES`` gives them (float16 3, float32 4)."""
_CODE_OF = {dtype: code for code, dtype in DTYPE_CODES.items()}
_UINT = {2: np.dtype("<u2"), 4: np.dtype("<u4")}
_INT = {2: np.dtype("<i2"), 4: np.dtype("<i4")}

LZMA = 1
"""The one compression code so far: a raw LZMA2 stream with ``LZMA_FILTERS``."""
LZMA_FILTERS = [{"id": lzma.FILTER_LZMA2, "dict_size": 1 << 20, "lc": 0, "lp": 0, "pb": 0, "mode": lzma.MODE_NORMAL,
                 "mf": lzma.MF_HC4, "nice_len": 64, "depth": 4}]
"""Measured on a camera team's sendings 200 transitions apart (both actors, 48,467 float16 values, 96,934 B):
57 KB a delta in 25-35 ms, against zlib's 61 KB at level 6 (10 ms) or 9 (90 ms). The literals are coded with no
context of the byte before (``lc`` 0: the deltas are noise) and the match finder is the fast one (``MF_HC4``,
``depth`` 4: matches are the high bytes' zero runs). The dictionary is fixed here, not taken from the stream, so no
payload can make a decoder allocate more than 1 MiB for it."""
HEADER = 2
"""Payload bytes before the compressed stream: the dtype code and the compression code."""


class WeightsPayloadError(ValueError):
    """A payload that cannot be decoded against the given base (``reason`` is the counter name)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def weights_checksum(values: np.ndarray) -> int:
    """CRC-32 of ``values``' little-endian bytes in their wire dtype: what a decoded sending must match."""
    return zlib.crc32(np.ascontiguousarray(values, dtype=values.dtype.newbyteorder("<")).tobytes())


def _ordered(patterns: np.ndarray) -> np.ndarray:
    """Unsigned integers that order as the floats of these bit patterns do (an involution up to the sign bit)."""
    sign = patterns.dtype.type(1 << (8 * patterns.dtype.itemsize - 1))
    return np.where(patterns & sign, ~patterns, patterns | sign)


def _unordered(ordered: np.ndarray) -> np.ndarray:
    """Inverse of ``_ordered``."""
    sign = ordered.dtype.type(1 << (8 * ordered.dtype.itemsize - 1))
    return np.where(ordered & sign, ordered & ~sign, ~ordered)


def _zigzag(difference: np.ndarray) -> np.ndarray:
    """Two's-complement differences (as unsigned) to 0, 1, 2, ... for 0, -1, 1, -2, ..."""
    width = difference.dtype.itemsize
    signed = difference.view(_INT[width])
    return ((signed << 1) ^ (signed >> (8 * width - 1))).view(_UINT[width])


def _unzigzag(coded: np.ndarray) -> np.ndarray:
    return (coded >> 1) ^ (np.zeros_like(coded) - (coded & 1))


def _shuffle(values: np.ndarray) -> bytes:
    """Every value's byte 0, then every value's byte 1, ...: the (mostly zero) high bytes in one run."""
    return values.view(np.uint8).reshape(-1, values.dtype.itemsize).T.tobytes()


def _unshuffle(data: bytes, dtype: np.dtype) -> np.ndarray:
    planes = np.frombuffer(data, np.uint8).reshape(dtype.itemsize, -1)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(-1)


def _patterns(values: np.ndarray) -> np.ndarray:
    if values.ndim != 1 or values.dtype.newbyteorder("<") not in _CODE_OF:
        raise ValueError(f"weights must be a 1-D float16 or float32 array, got {values.dtype} {values.shape}")
    little = np.ascontiguousarray(values, dtype=values.dtype.newbyteorder("<"))
    return little.view(_UINT[values.dtype.itemsize])


def encode_weights(previous: np.ndarray | None, current: np.ndarray) -> bytes:
    """The payload that turns ``previous`` (the base the receiver holds; None: a key sending) into ``current``.
    Both in the dtype they travel in (``protocol.codec.wire_floats``), of one size; ValueError otherwise."""
    now = _ordered(_patterns(current))
    if previous is None:
        difference = now  # against zero: the key sending
    else:
        if previous.dtype != current.dtype or previous.shape != current.shape:
            raise ValueError(f"base {previous.dtype} {previous.shape} is not of the sending's {current.dtype} "
                             f"{current.shape}: send a key")
        difference = now - _ordered(_patterns(previous))  # modulo 2^bits
    header = bytes((_CODE_OF[current.dtype.newbyteorder("<")], LZMA))
    return header + lzma.compress(_shuffle(_zigzag(difference)), format=lzma.FORMAT_RAW, filters=LZMA_FILTERS)


def payload_dtype(payload: bytes) -> np.dtype:
    """The dtype a payload's values decode to (``WeightsPayloadError`` for an unknown one)."""
    if len(payload) < HEADER:
        raise WeightsPayloadError("weights_bad_payload", f"{len(payload)} bytes, no header")
    dtype = DTYPE_CODES.get(payload[0])
    if dtype is None:
        raise WeightsPayloadError("weights_bad_payload", f"dtype code {payload[0]} not in {sorted(DTYPE_CODES)}")
    return dtype


def decode_weights(previous: np.ndarray | None, payload: bytes, count: int) -> np.ndarray:
    """The ``count`` values ``payload`` makes of ``previous`` (None: a key sending), in the payload's dtype, exactly
    as ``encode_weights`` was given them. ``WeightsPayloadError`` for anything else (see the module docstring);
    whether the base was the right one, the caller checks with ``weights_checksum``."""
    dtype = payload_dtype(payload)
    if payload[1] != LZMA:
        raise WeightsPayloadError("weights_bad_payload", f"compression code {payload[1]} unknown")
    if previous is not None and (previous.dtype.newbyteorder("<") != dtype or previous.shape != (count,)):
        raise WeightsPayloadError("weights_base_mismatch",
                                  f"base {previous.dtype} {previous.shape}, payload {dtype.name} ({count},)")
    expected = count * dtype.itemsize
    inflate = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=LZMA_FILTERS)
    try:
        data = inflate.decompress(payload[HEADER:], max_length=expected + 1)  # a byte more at most, never a bomb
    except lzma.LZMAError as err:
        raise WeightsPayloadError("weights_bad_payload", f"not an LZMA2 stream ({err})") from err
    if len(data) > expected:
        raise WeightsPayloadError("weights_bad_payload", f"inflates to more than {expected} bytes")
    if len(data) < expected or not inflate.eof:
        raise WeightsPayloadError("weights_bad_payload", f"cut short: {len(data)} of {expected} bytes")
    if inflate.unused_data:
        raise WeightsPayloadError("weights_bad_payload", f"{len(inflate.unused_data)} bytes after the stream")
    uint = _UINT[dtype.itemsize]
    difference = _unzigzag(_unshuffle(data, uint))
    ordered = difference if previous is None else difference + _ordered(_patterns(previous))
    return _unordered(ordered).astype(uint, copy=False).view(dtype)


# --------------------------------------------------------------- both ends of the sendings

WHOLE = -1
"""``ActorWeights.base`` of a key sending: against no base, the whole weights."""
INITIAL = 0
"""The number of the virtual sending 0: the actor's weights as both ends built them, before any update."""

KEY_EVERY = 50
"""The default of ``LearnConfig.actor_sync_key_every``: every 50th sending goes whole (about 1% more bytes than
deltas alone), so an agent that missed one, and whose request for a key was lost too, is back within 50 sendings."""

LACKING_BASE = ("weights_base_missing", "weights_wrong_base")
"""``WeightsPayloadError`` reasons that mean the receiver does not hold the sending a delta was made against (it
restarted, a sending was lost): no refusal of a hostile message, a request for a key (``WeightsWanted``)."""


@dataclass(frozen=True)
class Sending:
    """One sending of an actor's weights as both ends keep it: its number, values (wire dtype) and checksum."""

    version: int
    values: np.ndarray
    checksum: int


class WeightsSender:
    """The critic's end: per agent, the last sending (the base of the next one; sending 0, the initial weights,
    once ``start`` has it); each new sending a delta against it, or a key (with no base, after a change of dtype or
    size, every ``key_every``-th), and the last sending again whole for an agent that asks (``key_for``)."""

    def __init__(self, key_every: int = KEY_EVERY, resend_s: float = 0.5) -> None:
        if key_every < 0:
            raise ValueError(f"actor_sync_key_every must be >= 0, got {key_every}")
        self.key_every = key_every
        self.resend_s = resend_s
        self.last: dict[str, Sending] = {}
        self._answered: dict[str, tuple[int, float]] = {}
        self.keys_sent = 0
        """Key sendings made, those due and those asked for."""
        self.keys_asked = 0
        """Key sendings made because an agent asked."""

    def start(self, agent: str, initial: np.ndarray) -> None:
        """``agent``'s actor as both ends built it (the copy's weights before any update, as the wire carries them):
        sending 0, the base of the first sending."""
        self.last[agent] = Sending(INITIAL, initial, weights_checksum(initial))

    def forget(self) -> None:
        """No sending is known to be held any more (this critic resumed: the agents hold what it sent before, or,
        restarted, their initial weights): the next sending to each agent goes whole."""
        self.last.clear()
        self._answered.clear()

    def fields(self, agent: str, version: int, values: np.ndarray) -> dict[str, object]:
        """The ``ActorWeights`` fields (besides the header) of sending ``version`` of ``values`` to ``agent``."""
        last = self.last.get(agent)
        key = (last is None or last.values.dtype != values.dtype or last.values.shape != values.shape
               or (self.key_every > 0 and version % self.key_every == 0))
        sending = Sending(version, values, weights_checksum(values))
        self.last[agent] = sending
        self.keys_sent += key
        return _fields(sending, None if key else last)

    def key_for(self, agent: str, wanted: int, now: float) -> dict[str, object] | None:
        """The fields of the last sending to ``agent``, whole, for its request (``WeightsWanted``) for sending
        ``wanted``; None when there is nothing to send: nothing sent yet, a sending not made yet (a forgery), or
        this one answered already within the resend interval (a request sent again, or a flood)."""
        last = self.last.get(agent)
        if last is None or last.version == INITIAL or wanted > last.version:
            return None
        answered = self._answered.get(agent)
        if answered is not None and answered[0] == last.version and now - answered[1] < self.resend_s:
            return None
        self._answered[agent] = (last.version, now)
        self.keys_sent += 1
        self.keys_asked += 1
        return _fields(last, None)


def _fields(sending: Sending, base: Sending | None) -> dict[str, object]:
    payload = encode_weights(None if base is None else base.values, sending.values)
    return {"version": sending.version, "base": WHOLE if base is None else base.version, "count": sending.values.size,
            "checksum": sending.checksum, "payload": np.frombuffer(payload, np.uint8)}


class WeightsReceiver:
    """The agent's end: the sending it holds (at first sending 0, ``initial``), and the weights each new one decodes
    to (``decode``), checked."""

    def __init__(self, initial: np.ndarray | None = None) -> None:
        """``initial``: the agent's actor as it built it, as the wire carries it (sending 0); None: none held."""
        self.held: Sending | None = None
        if initial is not None:
            self.hold(INITIAL, initial, weights_checksum(initial))

    @property
    def held_version(self) -> int:
        """The number of the sending held (``INITIAL`` also when none is)."""
        return self.held.version if self.held is not None else INITIAL

    def decode(self, version: int, base: int, count: int, checksum: int, payload: bytes) -> np.ndarray:
        """The values of a sending (``ActorWeights``' fields), in its wire dtype. ``WeightsPayloadError``: with a
        ``LACKING_BASE`` reason when the base it names is not the one held, or the result does not match its
        checksum (so it was made against another base); else for a payload that cannot be decoded, or values that
        are not finite."""
        previous = None
        if base != WHOLE:
            if self.held is None or self.held.version != base:
                raise WeightsPayloadError("weights_base_missing",
                                          f"sending {version} is a delta on {base}, holding {self.held_version}")
            previous = self.held.values
        values = decode_weights(previous, payload, count)
        if weights_checksum(values) != checksum:
            if base != WHOLE:
                raise WeightsPayloadError("weights_wrong_base", f"sending {version} on {base}: checksum differs")
            raise WeightsPayloadError("weights_bad_checksum", f"key sending {version}: checksum differs")
        if not np.isfinite(values).all():  # what the codec refused when the weights travelled as an array
            raise WeightsPayloadError("weights_not_finite", f"sending {version} holds NaN or Inf")
        return values

    def hold(self, version: int, values: np.ndarray, checksum: int) -> None:
        """``values`` (as ``decode`` gave them) are acted with from now on: the base of the next delta."""
        self.held = Sending(version, values, checksum)
