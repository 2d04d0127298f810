"""The compact wire layout (schema version 6): what a per-step message costs, lossless round trips of the SPLIT
form, and hostile input aimed at the new layout.

Size bounds are derived from msgpack's encoding, part by part, so a regression of the envelope (string keys, names
inside the payload, a dtype as text) fails here instead of showing up as a worse bandwidth bench. Under schema 5
the 4-number message below took 102 B and UAV 1's observation 447 B (``bench/results/archive/bandwidth_lean_*``)."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from critic.replay import ReplayBuffer
from protocol.codec import DTYPE_CODES, SPLIT, decode, encode, float16_tail
from protocol.errors import DecodeError, DecodeErrorKind
from protocol.layout import AgentLayout
from protocol.schemas import (
    SCHEMA_VERSION,
    AgentMessage,
    BatchRequest,
    CriticProgress,
    ImageMessage,
    ObservationMessage,
    OutcomeMessage,
    StateMessage,
)

F32 = next(code for code, name in DTYPE_CODES.items() if name == "float32")
RUN, EPOCH = "bw0", time.time_ns()
HEAD = {"run": RUN, "episode": 1_234, "step": 123_456, "epoch": EPOCH}

# msgpack sizes of the parts of an envelope (each a bound: a smaller value takes fewer bytes).
ARRAY_HEADER = 1  # a fixarray (< 16 entries; an array16 takes 3)
SMALL_INT = 1  # a positive fixint (< 128): the version, the type code, a short array's length
EPISODE = 3  # uint16 (< 65,536 episodes)
STEP = 5  # uint32 (< 2**32 steps)
EPOCH_BYTES = 9  # uint64: a start time in ns
BOOL = 1


def _str(text: str) -> int:
    return 1 + len(text)  # a fixstr (< 32 bytes)


def _bin(n: int) -> int:
    return (2 if n < 256 else 3) + n  # bin8 / bin16 header, then the bytes


def _envelope(sender: str, fields: int) -> int:
    """Version, type code, run, sender, episode, step, epoch and ``fields`` more in one array."""
    header = ARRAY_HEADER if 7 + fields < 16 else 3
    return header + 2 * SMALL_INT + _str(RUN) + _str(sender) + EPISODE + STEP + EPOCH_BYTES


def _vector(nbytes: int, split: bool = False) -> int:
    """``[dtype code, length, bytes]`` (``[SPLIT, length, head, bytes]``)."""
    return ARRAY_HEADER + SMALL_INT + SMALL_INT + (SMALL_INT if split else 0) + _bin(nbytes)


def _floats(n: int, seed: int = 0) -> np.ndarray:
    """Values no float16 holds exactly (the worst case: all travel as float32)."""
    return (np.random.default_rng(seed).uniform(-1, 1, n) + 1e-4).astype(np.float32)


def test_a_four_number_message_costs_its_16_bytes_and_at_most_34_more() -> None:
    message = AgentMessage(sender="uav1", message=_floats(4), **HEAD)
    bound = _envelope("uav1", 1) + _vector(16)
    assert bound == 16 + 34
    assert len(encode(message)) <= bound < 102 / 2  # schema 5: 102 B


def test_an_observation_costs_its_floats_and_at_most_41_bytes_more() -> None:
    # UAV 1 at the default preset: 36 state + 32 image features + 4 heard, and its 6-number previous action.
    message = ObservationMessage(sender="uav1", observation=_floats(72), previous_action=_floats(6, 1), **HEAD)
    bound = _envelope("uav1", 3) + _vector(4 * 72) + _vector(4 * 6) + BOOL
    assert bound == 4 * 78 + 41
    assert len(encode(message)) <= bound < 447 * 0.8  # schema 5: 447 B


def test_an_observation_whose_features_and_messages_are_float16_numbers_sends_them_at_2_bytes() -> None:
    # The features and heard messages (bounded, stored as float16 by the replay) rounded by their sender: the state
    # travels as float32, the rest as float16, and decodes to the very same float32 values.
    observation = _floats(72)
    observation[36:] = observation[36:].astype(np.float16)
    message = ObservationMessage(sender="uav1", observation=observation, previous_action=_floats(6, 1), **HEAD)
    payload = encode(message)
    assert len(payload) <= _envelope("uav1", 3) + _vector(4 * 36 + 2 * 36, split=True) + _vector(4 * 6) + BOOL
    assert decode(payload, ObservationMessage) == message


def test_what_an_agent_sends_is_what_the_replay_stores_at_2_bytes_a_feature() -> None:
    # An agent sends o_i with its features and heard messages rounded as the critic's replay stores them
    # (AgentLayout.as_stored): the replay row is bit for bit the row of the unrounded observation, the vector
    # part travels exact, and the rounded parts go at 2 bytes a value.
    layout = AgentLayout(name="uav1", vector_dim=36, image_shape=(3, 48, 64), action_dim=2, received_dim=4,
                         message_dim=4, feature_dim=32)
    rng = np.random.default_rng(7)
    observation = np.concatenate([rng.normal(0, 50, 36), rng.uniform(-1, 1, 36)]).astype(np.float32)
    sent = layout.as_stored(observation)
    np.testing.assert_array_equal(sent[:36], observation[:36])
    assert not np.array_equal(sent[36:], observation[36:])  # the features were not float16 numbers before
    rows = []
    for stored in (observation, sent):
        replay = ReplayBuffer(4, [layout.segments()], [layout.ext_action_dim])
        replay.start_episode([stored])
        rows.append([part[0].copy() for part in replay.obs[0]])
    for raw_part, sent_part in zip(*rows, strict=True):
        assert raw_part.tobytes() == sent_part.tobytes()
    raw = ObservationMessage(sender="uav1", observation=observation, previous_action=_floats(6, 1), **HEAD)
    compact = ObservationMessage(sender="uav1", observation=sent, previous_action=_floats(6, 1), **HEAD)
    assert len(encode(raw)) - len(encode(compact)) >= 2 * 36 - 4  # 2 bytes saved a value, less the split header
    np.testing.assert_array_equal(layout.as_stored(observation, "float32"), observation)


def test_the_other_per_step_messages_stay_small() -> None:
    outcome = OutcomeMessage(sender="sim", episode_start=False, reward=-0.05, terminated=False, truncated=False,
                             distance=12.5, success=False, collision=None, reason=None, **HEAD)
    # ten fields: five bools and three nils (agent_rewards None: a team reward alone) one byte each, two float64s
    # nine each
    assert len(encode(outcome)) <= _envelope("sim", 10) + 5 * BOOL + 3 + 2 * 9 < 184 / 3  # schema 5: 184 B
    progress = CriticProgress(sender="critic", transitions=10**6, updates=10**6, gradients=10**4, **HEAD)
    assert len(encode(progress)) <= _envelope("critic", 3) + 3 * 5 < 108 / 2  # schema 5: 108 B


@pytest.mark.parametrize("values", [
    [0.0, -0.0, 1.0, 0.5],  # every value float16: head 0
    [0.1, 1.0, 2.0],  # a float32 head of 1
    [7e4, 1e-8, 6e-8, 65504.0, -65504.0],  # beyond float16, a float16 subnormal exactly, the largest float16
    [np.float32(2**-24) * 3, 0.1, 0.2],  # a float16 subnormal before float32 values: no tail
])
def test_a_split_array_decodes_bit_for_bit(values: list[float]) -> None:
    vector = np.array(values, np.float32)
    decoded = decode(encode(StateMessage(sender="sim", vector=vector, **HEAD)), StateMessage).vector
    assert decoded.dtype == np.float32 and decoded.flags.writeable
    np.testing.assert_array_equal(decoded.view(np.uint32), vector.view(np.uint32))  # -0.0 included


def test_split_only_where_it_is_lossless() -> None:
    assert float16_tail(np.array([0.1, 0.5, 0.25], np.float32)) == 2
    assert float16_tail(np.array([0.5, 0.1], np.float32)) == 0
    assert float16_tail(np.array([1e5, 7e4], np.float32)) == 0  # Inf in float16: not exact
    assert float16_tail(np.zeros(0, np.float32)) == 0
    body = msgpack.unpackb(encode(StateMessage(sender="sim", vector=np.array([0.1, 0.5], np.float32), **HEAD)))
    assert body[-1][0] == SPLIT and body[-1][2] == 1
    body = msgpack.unpackb(encode(StateMessage(sender="sim", vector=np.array([0.5, 0.1], np.float32), **HEAD)))
    assert body[-1][0] == F32


def test_a_2d_float32_array_splits_over_its_flattened_values() -> None:
    rows = np.array([[0.1, 0.2], [0.5, 0.25]], np.float32)
    request = BatchRequest(sender="critic", batch_id=1, gradients_before=0, steps=np.arange(2), next_steps=np.arange(2),
                           observations=rows, next_observations=rows, want_policy_actions=True, **HEAD)
    body = msgpack.unpackb(encode(request))
    assert body[-3][:4] == [SPLIT, 2, 2, 2]
    np.testing.assert_array_equal(decode(encode(request), BatchRequest).observations, rows)


# ----------------------------------------------------------------------------- hostile input


def _state_body(values=(0.1, 0.5, 0.25)) -> list:
    return msgpack.unpackb(encode(StateMessage(sender="sim", vector=np.array(values, np.float32), **HEAD)))


def _refused(body, kind: DecodeErrorKind, expected=StateMessage) -> None:
    with pytest.raises(DecodeError) as info:
        decode(msgpack.packb(body, use_bin_type=True), expected)
    assert info.value.kind is kind, str(info.value)


def _with_vector(vector: list) -> list:
    return [*_state_body()[:-1], vector]


def test_hostile_split_arrays_are_refused_by_kind() -> None:
    f32, f16 = np.float32(0.1).tobytes(), np.float16([0.5, 0.25]).tobytes()
    good = [SPLIT, 3, 1, f32 + f16]
    assert _state_body()[-1] == good
    for head in (4, -1, True, 1.0, None, "1"):
        _refused(_with_vector([SPLIT, 3, head, f32 + f16]), DecodeErrorKind.BAD_SHAPE)
    for data in (f32 + f16[:-1], f32 + f16 + b"\0", (f32 + f16).decode("latin-1"), None):
        _refused(_with_vector([SPLIT, 3, 1, data]), DecodeErrorKind.BAD_SHAPE)
    _refused(_with_vector([SPLIT, 3, f32 + f16]), DecodeErrorKind.BAD_SHAPE)  # no head
    _refused(_with_vector([SPLIT, 1, 3, 1, f32 + f16]), DecodeErrorKind.BAD_SHAPE)  # rank 2 for a vector
    _refused(_with_vector([SPLIT, 10**9, 0, b""]), DecodeErrorKind.OVERSIZE)  # before allocating
    _refused(_with_vector([SPLIT, 3, 1, f32 + np.float16([0.5, np.inf]).tobytes()]), DecodeErrorKind.NON_FINITE)
    _refused(_with_vector([SPLIT, 3, 3, np.float32([0.1, 0.5, np.nan]).tobytes()]), DecodeErrorKind.NON_FINITE)
    _refused(_with_vector([5.0, 3, 1, f32 + f16]), DecodeErrorKind.BAD_DTYPE)


def test_split_is_refused_where_float32_is_not_allowed() -> None:
    image = msgpack.unpackb(encode(ImageMessage(sender="sim", image=np.zeros((1, 2, 2), np.uint8), **HEAD)))
    image[-1] = [SPLIT, 1, 2, 2, 0, b"\0" * 8]
    _refused(image, DecodeErrorKind.BAD_DTYPE, ImageMessage)
    request = msgpack.unpackb(encode(BatchRequest(
        sender="critic", batch_id=1, gradients_before=0, steps=np.arange(2), next_steps=np.arange(2),
        observations=np.zeros((0, 2), np.float32), next_observations=np.zeros((0, 2), np.float32),
        want_policy_actions=True, **HEAD)))
    request[9] = [SPLIT, 2, 0, b"\0" * 4]  # step ids
    _refused(request, DecodeErrorKind.BAD_DTYPE, BatchRequest)


def test_fields_out_of_place_are_refused_where_their_rules_differ() -> None:
    body = _state_body()  # version, code, run, sender, episode, step, epoch, vector

    def swapped(i: int, j: int) -> list:
        out = list(body)
        out[i], out[j] = out[j], out[i]
        return out

    # Two fields of one rule swap unnoticed by the codec, as two wrong values of a map would: the trust rules refuse
    # these (the run is not "sim", the key's owner is not "bw0"; a step out of the window).
    assert decode(msgpack.packb(swapped(2, 3), use_bin_type=True), StateMessage).sender == RUN
    assert decode(msgpack.packb(swapped(4, 5), use_bin_type=True), StateMessage).step == HEAD["episode"]
    _refused(swapped(2, 4), DecodeErrorKind.BAD_FIELD)  # an int where the run goes
    _refused(swapped(6, 7), DecodeErrorKind.BAD_FIELD)  # the vector where the epoch goes
    _refused(body[:-1], DecodeErrorKind.MISSING_FIELD)
    _refused([*body, body[-1]], DecodeErrorKind.UNKNOWN_FIELD)


def test_the_layout_before_version_6_is_refused_as_another_version() -> None:
    old = {"v": 5, "t": "state", "run": RUN, "sender": "sim", "episode": 0, "step": 0, "epoch": 0,
           "vector": ["float32", [1], b"\0" * 4]}
    _refused(old, DecodeErrorKind.WRONG_VERSION)
    _refused([SCHEMA_VERSION - 1, *_state_body()[1:]], DecodeErrorKind.WRONG_VERSION)
    _refused([SCHEMA_VERSION, "state", *_state_body()[2:]], DecodeErrorKind.WRONG_TYPE)


def test_nothing_on_disk_is_in_the_wire_format() -> None:
    """What a run writes (the replay journal and increments, checkpoints, recordings, reports) is not encoded by the
    codec, so a change of the wire layout leaves every older run folder readable."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    writers = ["critic/replay_journal.py", "critic/frames.py", "common/checkpoint.py", "simulator/recorder.py",
               "simulator/counters.py", "deploy/report/metrics.py"]
    for path in writers:
        tree = ast.parse((root / path).read_text())
        modules = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
        modules |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
        assert not modules & {"protocol.codec", "msgpack"}, path
