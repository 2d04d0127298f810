"""Key expressions and the bandwidth meter (pure parts, no bus)."""

from __future__ import annotations

import pytest

from protocol import keys
from protocol.keys import Link, Role
from protocol.meter import BandwidthMeter, format_table


def test_data_keys_round_trip_for_every_stream() -> None:
    for stream in keys.STREAMS:
        key = keys.data_key("run-1", stream, "uav1")
        assert key == f"l2c/run-1/{stream.role.value}/uav1/{stream.name}"
        parsed = keys.parse_data_key(key)
        assert parsed == keys.ParsedKey("run-1", stream, "uav1")


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "$x", "a b", "x" * 65, "@l2c"])
def test_ids_that_would_break_a_key_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.data_key(bad, keys.STATE, "uav1")
    with pytest.raises(ValueError):
        keys.alive_key("run", Role.AGENT, bad)


def test_foreign_keys_do_not_parse() -> None:
    for key in ("l2c/r/sim/uav1/nope", "other/r/sim/uav1/state", "l2c/r/sim/state", "l2c/r/agent/u/state"):
        assert keys.parse_data_key(key) is None
        assert keys.link_of(key) is Link.NETWORK  # unknown traffic counts against the budget


def test_liveliness_keys_are_hermetic() -> None:
    key = keys.alive_key("r", Role.CRITIC, "main")
    assert key.startswith("@l2c/")
    assert keys.parse_alive_key(key) == (Role.CRITIC, "main")
    assert keys.parse_alive_key("@l2c/r/alive/nobody/x") is None


def test_raw_images_and_commands_are_onboard_only() -> None:
    onboard = {s.name for s in keys.STREAMS if s.link is Link.ONBOARD}
    assert onboard == {"state", "image", "command"}


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_meter_window_rates_sizes_and_totals() -> None:
    clock = FakeClock()
    meter = BandwidthMeter(window_s=2.0, clock=clock)
    image_key = keys.data_key("r", keys.IMAGE, "uav1")
    message_key = keys.data_key("r", keys.MESSAGE, "uav2")
    for i in range(4):
        clock.now = i * 1.0
        meter.record(image_key, 1000 + i)
        meter.record(message_key, 50)
        meter.count_step()
    rates = {r.key: r for r in meter.rates()}
    image = rates[image_key]
    # Window [1, 3] holds the samples at t=1, 2, 3.
    assert image.messages_per_s == pytest.approx(3 / 2.0)
    assert image.bytes_per_s == pytest.approx((1001 + 1002 + 1003) / 2.0)
    assert (image.size_min, image.size_max) == (1001, 1003)
    assert image.size_mean == pytest.approx(1002)
    assert image.total_bytes == 1000 + 1001 + 1002 + 1003
    assert image.total_messages == 4
    assert image.bytes_per_step == pytest.approx(image.total_bytes / 4)
    summary = meter.summary()
    assert summary["onboard_bytes"] == image.total_bytes
    assert summary["network_bytes"] == 200
    assert summary["network_bytes_per_step"] == pytest.approx(50)
    clock.now = 100.0
    idle = {r.key: r for r in meter.rates()}[image_key]
    assert idle.messages_per_s == 0 and idle.total_messages == 4
    assert image_key in format_table(meter.rates())


def test_meter_refuses_a_bad_window() -> None:
    with pytest.raises(ValueError, match="window_s"):
        BandwidthMeter(window_s=0)


def test_traffic_totals_merge_reports_and_survive_a_sender_restart() -> None:
    from protocol.meter import TrafficTotals

    totals = TrafficTotals("r")
    assert totals.add("uav1", {"agent/uav1/batch_reply": (1000, 10), "agent/uav1/observation": (400, 4)}) is None
    assert totals.add("critic", {"critic/uav1/q_gradient": (300, 3)}) is None
    assert totals.add("uav1", {"agent/uav1/batch_reply": (1500, 15)}) is None  # a later report: totals, not sums
    assert totals.add("uav1", {"agent/uav1/batch_reply": (200, 2)}) is None  # restarted: its meter began again
    assert totals.totals() == {"l2c/r/agent/uav1/batch_reply": (1700, 17), "l2c/r/agent/uav1/observation": (400, 4),
                               "l2c/r/critic/uav1/q_gradient": (300, 3)}
    meter = totals.meter(env_steps=10)
    assert meter.total_bytes(Link.NETWORK) == 2400 and meter.env_steps == 10


@pytest.mark.parametrize(("sender", "topic", "reason"), [
    ("uav2", "agent/uav1/batch_reply", "traffic_foreign_topic"),  # one agent hiding or inflating another's bytes
    ("critic", "sim/uav1/image", "traffic_foreign_topic"),
    ("uav1", "agent/uav1/no_such_stream", "traffic_unknown_topic"),
])
def test_a_traffic_report_about_another_roles_topics_is_refused_whole(sender: str, topic: str, reason: str) -> None:
    from protocol.meter import TrafficTotals

    totals = TrafficTotals("r")
    own = {"uav1": "agent/uav1/message", "uav2": "agent/uav2/message", "critic": "critic/main/progress"}[sender]
    refusal = totals.add(sender, {own: (10, 1), topic: (10**9, 1)})
    assert refusal is not None and refusal.reason == reason
    assert totals.totals() == {}  # nothing of it counted, its own topic neither


def test_group_chunks_parse_only_in_their_one_spelling_and_only_on_grouped_streams() -> None:
    key = keys.data_key("r", keys.OBSERVATION, "uav1", group=7)
    assert key == "l2c/r/agent/uav1/observation/g7"
    assert keys.parse_data_key(key) == keys.ParsedKey("r", keys.OBSERVATION, "uav1", 7)
    base = "l2c/r/agent/uav1/observation"
    assert keys.parse_data_key(base).group == 0
    for forged in ("g0", "g01", "g256", "g-1", "g", "group1", "g1/x"):
        assert keys.parse_data_key(f"{base}/{forged}") is None, forged  # group 0 has no chunk; no other spelling
    assert keys.parse_data_key("l2c/r/agent/uav1/batch_reply/g1") is None  # one topic per run: no group
    with pytest.raises(ValueError, match="not per group"):
        keys.data_key("r", keys.BATCH_REPLY, "uav1", group=1)
    with pytest.raises(ValueError, match="0..255"):
        keys.data_key("r", keys.OBSERVATION, "uav1", group=keys.MAX_GROUPS)
    for groups in (1, 2, 5):
        for group in range(groups):
            assert keys.frame_group_step(keys.frame_key(group, 1234, groups), groups) == (group, 1234)


def test_traffic_totals_carry_a_resumed_runs_earlier_parts() -> None:
    from protocol.meter import TrafficTotals

    totals = TrafficTotals("r1")
    totals.carry({"l2c/r1/agent/uav1/message": (1000, 10), "l2c/r1/agent/uav1/metrics": (50, 1)})
    assert totals.add("uav1", {"agent/uav1/message": (300, 3)}) is None
    assert totals.totals() == {"l2c/r1/agent/uav1/message": (1300, 13), "l2c/r1/agent/uav1/metrics": (50, 1)}
    assert totals.add("uav1", {"agent/uav1/message": (100, 1)}) is None  # the sender restarted once more
    assert totals.totals()["l2c/r1/agent/uav1/message"] == (1400, 14)
