"""Two real Zenoh sessions on loopback (multicast off) exchange every message type."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest

from protocol import keys
from protocol.bus import (
    BadInputLog,
    BusConfig,
    Inbox,
    Liveliness,
    MeteredPublisher,
    PullInbox,
    declare_alive,
    open_session,
    zenoh_config,
)
from protocol.codec import encode
from protocol.examples import example_messages
from protocol.keys import Role
from protocol.meter import BandwidthMeter
from protocol.ports import free_port
from protocol.schemas import ObservationMessage, StateMessage

RUN = "bus-test"


@pytest.fixture
def sessions():
    port = free_port()
    with (
        open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as receiver,
        open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as sender,
    ):
        yield sender, receiver


def test_config_pins_loopback_and_turns_multicast_off() -> None:
    config = zenoh_config(BusConfig())
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert "127.0.0.1" in config.get_json("listen/endpoints")
    with pytest.raises(ValueError, match="mode"):
        BusConfig(mode="mesh")


def test_every_message_type_arrives_intact_and_meter_counts_sent_bytes(sessions) -> None:
    sender, receiver = sessions
    sent_meter, received_meter = BandwidthMeter(), BandwidthMeter()
    bad = BadInputLog("test")
    inboxes = {
        s: Inbox(receiver, keys.stream_wildcard(RUN, s), s.schema, bad, RUN, meter=received_meter)
        for s in keys.STREAMS
    }
    publishers: dict[str, MeteredPublisher] = {}
    sent_bytes: dict[str, int] = {}
    rng = np.random.default_rng(1)
    for step in range(3):
        for stream, entity_id, message in example_messages(RUN, step, rng):
            key = keys.data_key(RUN, stream, entity_id)
            if key not in publishers:
                publishers[key] = MeteredPublisher(sender, key, sent_meter)
                assert publishers[key].wait_matched(10)
            size = publishers[key].put(message)
            assert size == len(encode(message))
            sent_bytes[key] = sent_bytes.get(key, 0) + size
            got = inboxes[stream].get(timeout=10)
            assert got is not None, f"{stream.name} lost"
            assert got.key == key and got.message == message and got.size == size
    assert bad.total == 0
    for rates in sent_meter.rates():
        assert rates.total_bytes == sent_bytes[rates.key]
    assert sent_meter.total_bytes() == received_meter.total_bytes() == sum(sent_bytes.values())


INBOXES = [Inbox, PullInbox]
"""Both ways a node takes messages in: decoded on Zenoh's callback threads (``Inbox``) or in its own (``PullInbox``,
the critic's)."""


@pytest.mark.parametrize("inbox_kind", INBOXES)
def test_hostile_payloads_are_counted_and_dropped(sessions, inbox_kind) -> None:
    sender, receiver = sessions
    bad = BadInputLog("test")
    inbox = inbox_kind(receiver, keys.stream_wildcard(RUN, keys.STATE), StateMessage, bad, RUN)
    key = keys.data_key(RUN, keys.STATE, "uav1")
    publisher = MeteredPublisher(sender, key)
    assert publisher.wait_matched(10)
    good = StateMessage(run=RUN, sender="sim", episode=0, step=5, vector=np.ones(12, np.float32))
    other_run = StateMessage(run="intruder", sender="sim", episode=0, step=5, vector=np.ones(12, np.float32))
    hostile = [b"", b"\xff" * 100, encode(good)[:-4], encode(other_run)]
    raw = sender.declare_publisher(key)
    for payload in hostile:
        raw.put(payload)
    publisher.put(good)  # the node keeps working after the junk
    got = inbox.get(timeout=10)
    assert got is not None and got.message == good
    assert bad.total == len(hostile)
    assert bad.counts["wrong_run"] == 1 and bad.counts["truncated"] == 2  # empty and cut short


@pytest.mark.parametrize("inbox_kind", INBOXES)
def test_a_grouped_inbox_tells_groups_apart_and_drops_hostile_input_on_any_groups_key(sessions, inbox_kind) -> None:
    """What a critic of two rollout groups subscribes to: every agent's observations of groups 0 and 1."""
    sender, receiver = sessions
    bad = BadInputLog("test")
    inbox = inbox_kind(receiver, keys.stream_wildcard(RUN, keys.OBSERVATION), ObservationMessage, bad, RUN)
    inbox.also(keys.stream_wildcard(RUN, keys.OBSERVATION, group=1), ObservationMessage)

    def observation(sender_name: str, step: int) -> ObservationMessage:
        return ObservationMessage(run=RUN, sender=sender_name, episode=0, step=step, epoch=1,
                                  observation=np.ones(4, np.float32), previous_action=np.zeros(0, np.float32))

    publishers = {g: MeteredPublisher(sender, keys.data_key(RUN, keys.OBSERVATION, "uav1", group=g)) for g in (0, 1, 2)}
    for g in (0, 1):
        assert publishers[g].wait_matched(10)
    raw = sender.declare_publisher(keys.data_key(RUN, keys.OBSERVATION, "uav1", group=1))
    impostor = sender.declare_publisher(keys.data_key(RUN, keys.OBSERVATION, "uav2", group=1))
    for payload in (b"", b"\xff" * 64, encode(observation("uav1", 3))[:-3]):
        raw.put(payload)
    impostor.put(encode(observation("uav1", 4)))  # uav1's message on uav2's key of group 1
    publishers[2].put(observation("uav1", 5))       # a group this critic does not have: never subscribed
    publishers[1].put(observation("uav1", 6))
    publishers[0].put(observation("uav1", 7))
    got = inbox.wait_quiet(1.0)
    assert sorted((g.group, g.message.step) for g in got) == [(0, 7), (1, 6)]  # two keys: no order between them
    assert bad.total == 4 and bad.counts["sender_mismatch"] == 1
    raw.undeclare()
    impostor.undeclare()


def _observation(step: int, sender_name: str = "uav1") -> ObservationMessage:
    return ObservationMessage(run=RUN, sender=sender_name, episode=0, step=step, epoch=1,
                              observation=np.full(4, step, np.float32), previous_action=np.zeros(0, np.float32))


def test_a_pulled_inbox_keeps_each_keys_order_and_loses_nothing_beyond_its_capacity(sessions) -> None:
    """Two senders' bursts, each five times what a channel holds, while the node does not read: Zenoh is held back
    (the senders' puts wait), then every message comes, each key's in the order sent, interleaved with the other's."""
    sender, receiver = sessions
    bad = BadInputLog("test")
    inbox = PullInbox(receiver, keys.stream_wildcard(RUN, keys.OBSERVATION), ObservationMessage, bad, RUN,
                      capacity=64)
    inbox.also(keys.data_key(RUN, keys.STATE, "uav1"), StateMessage)
    observations = MeteredPublisher(sender, keys.data_key(RUN, keys.OBSERVATION, "uav1"))
    states = MeteredPublisher(sender, keys.data_key(RUN, keys.STATE, "uav1"))
    assert observations.wait_matched(10) and states.wait_matched(10)
    assert inbox.get(timeout=0.2) is None  # nothing yet: it waits the time it is given, no more
    n = 320

    def send() -> None:
        for step in range(n):
            observations.put(_observation(step))
            states.put(StateMessage(run=RUN, sender="sim", episode=0, step=step, vector=np.zeros(12, np.float32)))

    senders = threading.Thread(target=send)
    senders.start()
    time.sleep(1.0)  # the node busy elsewhere: the channels fill and hold Zenoh back
    got = []
    while len(got) < 2 * n and (one := inbox.get(timeout=10)) is not None:
        got.append(one)
    senders.join(timeout=10)
    assert not senders.is_alive() and bad.total == 0
    assert [g.message.step for g in got if isinstance(g.message, ObservationMessage)] == list(range(n))
    assert [g.message.step for g in got if isinstance(g.message, StateMessage)] == list(range(n))
    kinds = [type(g.message) for g in got[: n // 2]]
    assert StateMessage in kinds and ObservationMessage in kinds  # taken in turn, not one key after the other
    assert inbox.drain() == [] and inbox.get(timeout=0.1) is None
    inbox.undeclare()


def test_a_pulled_inbox_wakes_for_a_message_after_idling_and_undeclares_while_waiting(sessions) -> None:
    sender, receiver = sessions
    inbox = PullInbox(receiver, keys.stream_wildcard(RUN, keys.OBSERVATION), ObservationMessage, BadInputLog("t"),
                      RUN)
    publisher = MeteredPublisher(sender, keys.data_key(RUN, keys.OBSERVATION, "uav2"))
    assert publisher.wait_matched(10)
    for step in range(3):  # idle, then one message: each wakes the node
        assert inbox.get(timeout=0.05) is None
        threading.Timer(0.1, publisher.put, args=(_observation(step, "uav2"),)).start()
        got = inbox.get(timeout=10)
        assert got is not None and got.message.step == step and "/uav2/" in got.key
    assert inbox.get(timeout=0.05) is None  # idle again: its waiter now blocks in Zenoh's recv
    waiters = [t for t in threading.enumerate() if t.name == f"pull {keys.stream_wildcard(RUN, keys.OBSERVATION)}"]
    assert len(waiters) == 1 and waiters[0].is_alive()
    began = time.monotonic()
    inbox.undeclare()
    assert time.monotonic() - began < 2.0 and not any(t.is_alive() for t in waiters)
    publisher.put(_observation(9, "uav2"))  # nobody listens now: nothing breaks


@pytest.mark.parametrize("inbox_kind", INBOXES)
def test_a_signal_whose_handler_outlasts_a_timed_get_does_not_make_it_wait_forever(sessions, inbox_kind) -> None:
    # A node's main loop waits in get(timeout=0.2) when its SIGTERM comes. CPython 3.11's SimpleQueue, once a handler
    # returned after the deadline, waited on with a negative timeout: forever, until the supervisor's SIGKILL (its
    # final traffic report lost). Here the handler sleeps past the deadline; a message 5 s later ends a hung get.
    sender, receiver = sessions
    inbox = inbox_kind(receiver, keys.stream_wildcard(RUN, keys.STATE), StateMessage, BadInputLog("t"), RUN)
    publisher = MeteredPublisher(sender, keys.data_key(RUN, keys.STATE, "uav1"))
    assert publisher.wait_matched(10)
    rescue = threading.Timer(5.0, publisher.put, args=(
        StateMessage(run=RUN, sender="sim", episode=0, step=1, vector=np.ones(12, np.float32)),))
    previous = signal.signal(signal.SIGUSR1, lambda *_: time.sleep(0.3))
    try:
        rescue.start()
        threading.Timer(0.1, signal.pthread_kill, args=(threading.main_thread().ident, signal.SIGUSR1)).start()
        began = time.monotonic()
        got = inbox.get(timeout=0.2)
        waited = time.monotonic() - began
    finally:
        rescue.cancel()
        signal.signal(signal.SIGUSR1, previous)
    assert got is None and 0.35 < waited < 2.0, f"got {got}, after {waited:.2f} s"
    inbox.undeclare()


def test_a_pulled_inbox_closes_promptly_with_its_channel_full(sessions) -> None:
    """Undeclared while a sender keeps its channel full and nobody reads: the waiter is woken all the same, and
    neither the node nor the sender is left blocked."""
    sender, receiver = sessions
    before = set(threading.enumerate())
    inbox = PullInbox(receiver, keys.stream_wildcard(RUN, keys.OBSERVATION), ObservationMessage, BadInputLog("t"),
                      RUN, capacity=8)
    waiters = [t for t in threading.enumerate() if t not in before and t.name.startswith("pull ")]
    assert len(waiters) == 1
    publisher = MeteredPublisher(sender, keys.data_key(RUN, keys.OBSERVATION, "uav1"))
    assert publisher.wait_matched(10)
    assert inbox.get(timeout=0.05) is None  # idle: the waiter blocks in recv
    flooding = threading.Event()

    def flood() -> None:
        step = 0
        while not flooding.is_set():
            publisher.put(_observation(step))
            step += 1

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    try:
        time.sleep(0.5)  # the waiter took one sample and parked; the channel is full behind it
        began = time.monotonic()
        inbox.undeclare()
        assert time.monotonic() - began < 3.0 and not waiters[0].is_alive()
    finally:
        flooding.set()
        flooder.join(timeout=5)
    assert not flooder.is_alive()


def test_liveliness_tracks_roles_coming_and_going(sessions) -> None:
    sender, receiver = sessions
    live = Liveliness(receiver, RUN)
    token = declare_alive(sender, RUN, Role.CRITIC, "main")
    assert live.wait_for({(Role.CRITIC, "main")}, timeout=10)
    token.undeclare()
    assert live.wait_gone(Role.CRITIC, "main", timeout=10)


def test_a_queryable_answers_specs_and_bad_replies_are_refused(sessions) -> None:
    from protocol.bus import ask, serve
    from protocol.schemas import SpacesMessage

    sender, receiver = sessions
    spaces = SpacesMessage(run=RUN, sender="sim", episode=0, step=0, vector_dim=36,
                           image_shape=np.array([3, 48, 96]), action_dim=2)
    key = keys.data_key(RUN, keys.SPACES, "uav1")
    queryable = serve(sender, key, lambda: spaces)
    bad = BadInputLog("test")
    assert ask(receiver, key, SpacesMessage, bad, RUN, timeout=10) == spaces  # waits for the queryable to match
    queryable.undeclare()
    hostile = receiver.declare_queryable(key, lambda q: q.reply(key, b"\x00junk"))
    assert ask(sender, key, SpacesMessage, bad, RUN, timeout=10) is None
    assert bad.counts["truncated"] + bad.counts["malformed"] == 1
    hostile.undeclare()


def test_clients_meet_through_a_router_session() -> None:
    import threading

    from deploy.cli.router import RouterConfig
    from deploy.cli.router import run as run_router

    port = free_port()
    stop = threading.Event()
    router = threading.Thread(target=run_router, args=(RouterConfig(BusConfig(mode="router",
                                                                              listen=[f"tcp/127.0.0.1:{port}"])),
                                                        stop), daemon=True)
    router.start()
    client = BusConfig(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    with open_session(client) as simulator, open_session(client) as critic:
        bad = BadInputLog("test")
        inbox = Inbox(critic, keys.stream_wildcard(RUN, keys.STATE), StateMessage, bad, RUN)
        publisher = MeteredPublisher(simulator, keys.data_key(RUN, keys.STATE, "uav1"))
        assert publisher.wait_matched(10)
        message = StateMessage(run=RUN, sender="sim", episode=0, step=0, vector=np.ones(12, np.float32))
        publisher.put(message)
        got = inbox.get(timeout=10)
        assert got is not None and got.message == message
    stop.set()
    router.join(timeout=10)
    assert not router.is_alive()


def test_a_fork_that_execs_at_once_is_not_reported_as_sharing_the_session(caplog) -> None:
    import subprocess
    import sys

    from protocol.bus import BusConfig, exec_follows, open_session

    with open_session(BusConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[])):
        with exec_follows():  # how the supervisor starts each role (preexec_fn forces a fork)
            subprocess.run([sys.executable, "-c", "pass"], preexec_fn=lambda: None, check=True)
        assert "fork() with an open Zenoh session" not in caplog.text
        subprocess.run([sys.executable, "-c", "pass"], preexec_fn=lambda: None, check=True)
        assert "fork() with an open Zenoh session" in caplog.text  # any other fork is still reported


def test_nodes_report_their_traffic_typed_and_the_watcher_refuses_forged_reports(tmp_path) -> None:
    from deploy.orchestrate.watcher import RunWatcher
    from protocol.node import NodeRuntime
    from protocol.schemas import AgentMessage, MetricsMessage, TrafficMessage

    port = free_port()
    with open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as supervisor:
        bad = BadInputLog("supervisor")
        reports = Inbox(supervisor, keys.stream_wildcard(RUN, keys.AGENT_TRAFFIC), TrafficMessage, bad, RUN)
        reports.also(keys.stream_wildcard(RUN, keys.AGENT_METRICS), MetricsMessage)
        watcher = RunWatcher(tmp_path, RUN)
        with NodeRuntime(RUN, Role.AGENT, "uav1", BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"]),
                         handle_signals=False) as node:
            messages = node.publisher(keys.MESSAGE, "uav1")
            metrics = node.publisher(keys.AGENT_METRICS, "uav1", must_arrive=False)  # declares the traffic key too
            assert metrics.wait_matched(10)
            for step in range(3):
                messages.put(AgentMessage(run=RUN, sender="uav1", episode=0, step=step,
                                          message=np.zeros(4, np.float32)))
            node.publish_metrics(metrics, step=3, episode=0, values={"agent/uav1/actor_loss": 1.0})
            sent = {r.key: (r.total_bytes, r.total_messages) for r in node.meter.rates()}
            got = [reports.get(timeout=10), reports.get(timeout=10)]
            assert all(g is not None for g in got)
            for received in got:
                watcher.on_report(received, bad)
            traffic = next(g.message for g in got if isinstance(g.message, TrafficMessage))
            assert traffic.sender == "uav1" and set(traffic.sent) <= {"agent/uav1/message", "agent/uav1/metrics"}
            message_key = keys.data_key(RUN, keys.MESSAGE, "uav1")
            assert watcher.traffic.totals()[message_key] == sent[message_key]
            assert "agent/uav1/actor_loss" in watcher.metrics and not any("bytes" in name for name in watcher.metrics)
        # The last report, sent as the node closes, completes the totals (its traffic key included).
        final = reports.get(timeout=10)
        assert final is not None and isinstance(final.message, TrafficMessage)
        watcher.on_report(final, bad)
        assert keys.data_key(RUN, keys.AGENT_TRAFFIC, "uav1") in watcher.traffic.totals()

        # Forged: uav2 (on its own key) reports uav1's topic; and a report on uav1's key that uav2 signs.
        with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as intruder:
            forged = TrafficMessage(run=RUN, sender="uav2", episode=0, step=9,
                                    sent={"agent/uav1/message": (10**9, 10**6)})
            own_key = MeteredPublisher(intruder, keys.data_key(RUN, keys.AGENT_TRAFFIC, "uav2"))
            other_key = MeteredPublisher(intruder, keys.data_key(RUN, keys.AGENT_TRAFFIC, "uav1"))
            assert own_key.wait_matched(10) and other_key.wait_matched(10)
            own_key.put(forged)
            other_key.put(forged)
            received = reports.get(timeout=10)
            assert received is not None
            watcher.on_report(received, bad)
            assert reports.get(timeout=1) is None  # the other never reached the queue
            own_key.undeclare()
            other_key.undeclare()
        assert bad.counts["traffic_foreign_topic"] == 1 and bad.counts["sender_mismatch"] == 1
        assert watcher.traffic.totals()[message_key] == sent[message_key]
        reports.undeclare()
        watcher.close()


def test_a_grouped_simulator_reports_its_traffic_on_its_own_groups_key() -> None:
    # Group k's simulator once reported on group 0's traffic key, so two simulators' totals of that key
    # overwrote each other in the supervisor's tally.
    from protocol.node import NodeRuntime
    from protocol.schemas import TrafficMessage

    port = free_port()
    with open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as supervisor:
        bad = BadInputLog("supervisor")
        reports = Inbox(supervisor, keys.stream_wildcard(RUN, keys.SIM_TRAFFIC), TrafficMessage, bad, RUN)
        reports.also(keys.stream_wildcard(RUN, keys.SIM_TRAFFIC, group=1), TrafficMessage)
        with NodeRuntime(RUN, Role.SIM, keys.ENV_ID, BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"]),
                         handle_signals=False, group=1) as node:
            metrics = node.publisher(keys.SIM_METRICS, keys.ENV_ID, must_arrive=False, group=1)  # + the traffic key
            got = None
            for _ in range(50):  # until the supervisor's subscription has matched the new traffic key
                node.publish_metrics(metrics, step=1, episode=0, values={"env/steps": 1.0})  # then its traffic
                if (got := reports.get(timeout=0.2)) is not None:
                    break
        assert got is not None and got.group == 1
        assert got.key == keys.data_key(RUN, keys.SIM_TRAFFIC, keys.ENV_ID, 1)
        reports.undeclare()
