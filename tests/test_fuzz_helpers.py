"""The pure helpers of bench/fuzz.py and its fuzz_common / fuzz_insider: the stranger's malformed payloads are built
in the current positional wire layout (schema 6) and each reaches the decoder path it is named for; what the insider
bench counts as poisoned or forged is counted right. No bus, no run: milliseconds."""

from __future__ import annotations

import json
import random

import msgpack
import numpy as np
import pytest
import zenoh

from bench.fuzz import _forgeries, _subscribed_keys, parse_args
from bench.fuzz_common import (
    INSIDER,
    MARK_BYTES,
    MARK_METRIC,
    MARK_OBS,
    agent_ready,
    critic_dims,
    forged_metric_rows,
    forged_traffic_topics,
    malformed_payloads,
    marked_rows,
    poisoned_rows,
    refusals,
    stalled,
    with_nan,
)
from bench.fuzz_insider import SCENARIOS, WILDCARDS
from deploy.orchestrate.secure import access_control
from protocol import keys
from protocol.codec import decode, encode
from protocol.errors import DecodeError, DecodeErrorKind
from protocol.schemas import (
    MESSAGE_CODES,
    SCHEMA_VERSION,
    AgentSpecMessage,
    ImageMessage,
    ObservationMessage,
    SpacesMessage,
    TrafficMessage,
)

RUN = "fz"
HEAD = {"run": RUN, "episode": 3, "step": 41, "epoch": 7}


def _bases() -> list[bytes]:
    """A valid payload of every stream a role subscribes to (the stranger's first forgery of each key) and of
    the types no forgery covers (images with their uint8 array, spaces, specs, traffic maps)."""
    out = [_forgeries(RUN, stream, entity, 7, 41)[0] for stream, entity in _subscribed_keys()]
    out += [encode(ImageMessage(sender="sim", image=np.zeros((3, 4, 5), np.uint8), **HEAD)),
            encode(SpacesMessage(sender="sim", vector_dim=36, image_shape=np.zeros(0, np.int64), action_dim=2, **HEAD)),
            encode(AgentSpecMessage(sender="uav1", vector_dim=36, image_shape=np.array([3, 8, 8]), feature_dim=8,
                                    received_dim=4, action_dim=2, message_dim=4, **HEAD)),
            encode(TrafficMessage(sender="uav1", sent={"agent/uav1/message": (10, 1)}, **HEAD))]
    return out


def _kind(payload: bytes, expected: type) -> str | None:
    try:
        decode(payload, expected)
    except DecodeError as err:
        return err.kind.value
    return None


@pytest.mark.parametrize("base", _bases(), ids=lambda b: MESSAGE_CODES[msgpack.unpackb(b)[1]].TYPE)
def test_every_malformed_payload_is_refused_with_the_kind_it_is_built_for(base: bytes) -> None:
    expected = MESSAGE_CODES[msgpack.unpackb(base)[1]]
    built = malformed_payloads(base, random.Random(0))
    assert len(built) >= 20
    for kind, payload in built:
        got = _kind(payload, expected)
        if kind is None:  # random bytes: refused, whatever the kind
            assert got is not None
        else:
            assert got == kind, (kind, got, payload[:40])


def test_the_payloads_are_in_the_positional_layout_and_cover_every_error_kind() -> None:
    kinds: set[str] = set()
    for base in _bases():
        for kind, payload in malformed_payloads(base, random.Random(1)):
            kinds.add(kind or "")
            try:
                body = msgpack.unpackb(payload, raw=False)
            except Exception:  # noqa: BLE001 (not msgpack at all: the truncated and junk ones)
                continue
            if isinstance(body, list) and len(body) > 7 and kind not in ("wrong_version", "malformed"):
                assert body[0] == SCHEMA_VERSION  # schema 6's array, aimed past the version check
    assert {k.value for k in DecodeErrorKind} <= kinds
    # Only one payload per key is still a schema-5 map (the old sender's path): the rest probe schema 6's checks.
    maps = [p for _, p in malformed_payloads(_bases()[0], random.Random(2)) if p[:1] and (p[0] & 0xF0) == 0x80]
    assert len(maps) == 1


def test_a_nan_payload_is_refused_as_non_finite() -> None:
    good = encode(ObservationMessage(sender="uav1", observation=np.zeros(40, np.float32),
                                     previous_action=np.zeros(6, np.float32), **HEAD))
    assert _kind(with_nan(good, "observation"), ObservationMessage) == "non_finite"
    assert _kind(with_nan(good, "previous_action"), ObservationMessage) == "non_finite"


def _replay(rows: int = 6) -> dict[str, np.ndarray]:
    return {"reward": np.zeros(rows, np.float32), "valid": np.ones(rows, bool),
            "obs_0_0": np.zeros((rows, 3), np.float32), "obs_0_1": np.zeros((rows, 4), np.float16),
            "obs_1_0": np.zeros((rows, 4), np.float16), "act_0": np.zeros((rows, 6), np.float32),
            "act_1": np.zeros((rows, 4), np.float32)}


def test_poisoned_rows_are_non_finite_or_impossible_values_in_the_type_stored() -> None:
    replay = _replay()
    assert poisoned_rows(replay) == 0
    with np.errstate(over="ignore"):
        replay["obs_0_1"][0] = np.float32(7e4)  # a finite float32 that float16 stores as Inf
    replay["obs_0_0"][1, 2] = 1e30  # finite, but no state of the task
    replay["act_1"][2, 0] = 1.5  # an action beyond its bound
    replay["obs_1_0"][3, 1] = 1.01  # a heard message beyond [-1, 1]
    replay["reward"][4] = np.nan
    replay["obs_0_0"][5] = 250.0  # a state vector may be large: metres
    assert poisoned_rows(replay) == 5


def test_marked_rows_count_rows_whose_every_value_is_the_mark_within_float16_rounding() -> None:
    replay = _replay()
    replay["obs_1_0"][:2] = np.float16(MARK_OBS)
    replay["act_1"][1] = MARK_OBS
    replay["act_1"][2, :3] = MARK_OBS  # not the whole row: a real action may hold a value near it
    assert marked_rows(replay, MARK_OBS) == {"obs_1_0": 2, "act_1": 1}


def test_forged_metrics_are_rows_credited_to_another_role_or_under_another_roles_names() -> None:
    rows = ["step,source,name,value,wall_time", "5,critic,critic/critic_loss,-999.0,1.0",
            "5,uav1,critic/critic_loss,-999.0,1.0", "5,uav1,agent/uav1/actor_loss,-999.0,1.0",
            "5,uav1,agent/uav2/actor_loss,-999.0,1.0", "5,uav2,agent/uav2/actor_loss,-999.0,1.0",
            "5,critic,critic/critic_loss,0.25,1.0"]
    assert forged_metric_rows("\n".join(rows) + "\n", MARK_METRIC) == {"credited_to_other_roles": 2,
                                                                       "in_other_roles_names": 2}


def test_forged_traffic_is_another_roles_topic_with_the_marked_byte_count() -> None:
    topics = {f"l2c/{RUN}/agent/uav2/observation": {"total_bytes": MARK_BYTES + 5},
              f"l2c/{RUN}/agent/uav1/observation": {"total_bytes": MARK_BYTES},
              f"l2c/{RUN}/critic/main/progress": {"total_bytes": 400}}
    found = forged_traffic_topics(json.loads(json.dumps({"topics": topics})), RUN)
    assert found == [f"l2c/{RUN}/agent/uav2/observation"]


def test_a_run_stalls_when_it_does_not_finish_or_runs_at_less_than_half_the_clean_speed() -> None:
    done = {"status": "finished", "env_steps": 1501, "env_steps_per_s": 30.0}
    assert not stalled(done, 1500, 41.0)
    assert stalled({**done, "env_steps_per_s": 20.0}, 1500, 41.0)
    assert stalled({**done, "status": "interrupted"}, 1500, 41.0)
    assert stalled({**done, "env_steps": 900}, 1500, None)
    assert not stalled({**done, "env_steps_per_s": 1.0}, 1500, None)


def test_the_roles_sizes_are_read_from_their_ready_lines() -> None:
    critic = ("2026-12-20 18:09:56,298 l2c.critic INFO critic: ready (team ['uav1', 'uav2'], obs [40, 8], "
              "actions [6, 4], replay 1000000 frames)\n")
    agent = ("2026-12-20 18:09:53,845 l2c.agent INFO uav1: ready (obs 40, action 2, message 4, camera False, "
             "lockstep True, groups 1)\n")
    assert critic_dims(critic) == ([40, 8], [6, 4])
    assert agent_ready(agent) == {"obs": 40, "action": 2, "message": 4}
    assert critic_dims("") is None and agent_ready("nothing") is None


def test_the_cli_picks_modes_and_scenarios_and_names_a_bad_flag(capsys: pytest.CaptureFixture[str]) -> None:
    args = parse_args(["--modes", "clean,insider", "--scenarios", "values,stale_certificate"])
    assert args.mode_list == ["clean", "insider"] and args.scenario_list == ["values", "stale_certificate"]
    assert parse_args([]).scenario_list == list(SCENARIOS)
    with pytest.raises(SystemExit, match="--scenarios"):
        parse_args(["--scenarios", "values,nope"])
    with pytest.raises(SystemExit, match="--modes"):
        parse_args(["--modes", "insiders"])


def test_a_roles_refusals_are_read_from_its_last_departure_line() -> None:
    log = ("2026-12-20 18:11:36,307 protocol.node WARNING critic/main dropped 3 bad messages: {'old_epoch': 3}\n"
           "2026-12-20 18:12:36,307 protocol.node WARNING critic/main dropped 7 bad messages: "
           "{'old_epoch': 5, 'sender_mismatch': 2}\n")
    assert refusals(log) == {"old_epoch": 5, "sender_mismatch": 2}
    assert refusals("no departure yet") == {}


def test_the_insiders_wildcard_keys_are_inside_its_grant_and_reach_other_roles_subscriptions() -> None:
    # What the ACL lets uav1's certificate put (deploy.orchestrate.secure), and what some role subscribes to.
    acl = access_control(RUN, ["uav1", "uav2"])
    grant = next(r for r in acl["rules"] if r["id"].startswith(f"{INSIDER}-") and r["messages"] == ["put"])
    subscriptions = [keys.stream_wildcard(RUN, s) for s in (keys.OBSERVATION, keys.MESSAGE, keys.AGENT_METRICS,
                                                            keys.AGENT_TRAFFIC, keys.BATCH_REPLY)]
    reached = set()
    for wildcard in WILDCARDS:
        key = zenoh.KeyExpr(f"l2c/{RUN}/agent/{INSIDER}/{wildcard}")
        assert any(zenoh.KeyExpr(g).includes(key) for g in grant["key_exprs"]), wildcard
        assert keys.parse_data_key(str(key)) is None  # no key of the protocol: whoever takes it in must refuse it
        hits = [s for s in subscriptions if zenoh.KeyExpr(s).intersects(key)]
        assert hits, wildcard
        reached.update(hits)
    assert reached == set(subscriptions)
