"""A compromised role with a real certificate (issue 31): what it sends within its own grant is still judged.

Out-of-range values are refused before they reach a replay, and a replay that holds such rows from before is never
trained on (finding 1); a wildcard key inside its own grant is refused by name and identity is the key's
(finding 2); figures only under its own names (finding 7); what Zenoh's access control drops is counted
(finding 8). A hostile publisher on a real loopback Zenoh session plays the insider.
"""

from __future__ import annotations

import csv
import logging
import time
from pathlib import Path

import numpy as np
import pytest
from test_trust import LAYOUTS, TEAM, critic_step, feed_step, head, make_agent, make_critic_node

from critic.replay import ReplayBuffer
from critic.replay_journal import ReplayStore
from deploy.orchestrate.secure import config_path, make_credentials
from deploy.orchestrate.watcher import RunWatcher
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, MeteredPublisher, PullInbox, open_session
from protocol.codec import encode
from protocol.denials import DenialLog
from protocol.keys import Role
from protocol.node import NodeRuntime
from protocol.ports import free_port
from protocol.schemas import AgentMessage, CommandMessage, MetricsMessage, ObservationMessage, TrafficMessage
from protocol.trust import metrics_problem, stored_problem

RUN = "insider"
pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def sessions():
    port = free_port()
    with (
        open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as receiver,
        open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as insider,
    ):
        yield insider, receiver


def _until(inbox: Inbox | PullInbox, key: str, timeout: float = 10.0) -> list:
    """Everything the inbox takes until a message on ``key`` came (and a quiet half second after it)."""
    got, deadline = [], time.monotonic() + timeout
    while not any(g.key == key for g in got) and time.monotonic() < deadline:
        if (one := inbox.get(timeout=0.2)) is not None:
            got.append(one)
    return got + inbox.wait_quiet(0.5)


# ------------------------------------------------------------------ finding 1: value bounds
def test_an_agent_refuses_a_peer_message_outside_the_action_bound() -> None:
    agent = make_agent()
    feed_step(agent, 0, start=True)
    g = agent.groups[0]
    agent.handle(AgentMessage(message=np.full(4, 1e30, np.float32), **head(0, "uav2")))  # the 558 messages
    assert agent.bad.counts["message_out_of_range"] == 1 and ("uav2", 0) not in g.peer_messages
    agent.handle(AgentMessage(message=np.full(4, 0.5, np.float32), **head(0, "uav2")))  # the real one still counts
    assert ("uav2", 0) in g.peer_messages and agent.bad.total == 1


@pytest.mark.parametrize(("where", "value", "reason"), [
    (5, 1e30, "observation_out_of_range"),  # a received message (stored float16): inf there, before this check
    (5, 7e4, "observation_out_of_range"),  # finite in float32, beyond float16's 65504
    (0, 1e30, "observation_out_of_range"),  # the state (float32): finite, but the normaliser's square is not
])
def test_the_critic_refuses_observations_it_could_not_store_as_they_are(where: int, value: float,
                                                                          reason: str) -> None:
    node = make_critic_node()
    for t in range(3):
        critic_step(node, t, start=t == 0)
    stored = node.transitions
    observation = np.zeros(LAYOUTS[0].obs_dim, np.float32)
    observation[where] = value
    node.handle(ObservationMessage(observation=observation, previous_action=np.zeros(4, np.float32),
                                   **head(3, "uav1")))
    assert node.bad.counts[reason] == 1
    critic_step(node, 3)  # the real step: its own uav1 observation takes the slot the forgery did not
    assert node.transitions == stored + 1
    replay = node.replay
    for segs in replay.obs:
        assert all(np.isfinite(seg[:replay.filled].astype(np.float32)).all() for seg in segs)
    assert float(max(np.abs(seg[:replay.filled]).max() for seg in replay.obs[0])) == 0.0


def test_stored_values_are_judged_in_the_dtype_that_keeps_them() -> None:
    big = np.array([1e30, 0.0], np.float32)
    assert stored_problem(big, [(2, "float32", float("inf"))]) is None  # finite in a float32 column
    assert stored_problem(big, [(2, "float16", float("inf"))]).reason == "observation_not_storable"


def _replay() -> ReplayBuffer:
    return ReplayBuffer(16, [[(2, "float32"), (2, "float16")]], [2])


def test_a_replay_holding_non_finite_rows_drops_them_on_resume_and_never_trains_on_them(tmp_path: Path) -> None:
    replay = _replay()
    store = ReplayStore(tmp_path / "critic.replay", replay, {})
    obs = [np.zeros(4, np.float32)]
    poisoned = [np.array([0.0, 0.0, 1e30, 0.0], np.float32)]  # what the critic stored before: inf in float16
    replay.start_episode(obs)
    for t in range(8):
        with np.errstate(over="ignore"):
            replay.add([np.zeros(2, np.float32)], 1.0, False, poisoned if t in (3, 4) else obs)
        store.mark([replay.open_frame() - 1, replay.open_frame()])
        store.flush({"written": t + 2})
    assert not np.isfinite(replay.obs[0][1][:replay.filled].astype(np.float32)).all()  # the old store's harm
    resumed = _replay()
    resumed_store = ReplayStore(tmp_path / "critic.replay", resumed, {})
    resumed_store.load()
    assert resumed_store.dropped_rows == 2
    assert len(resumed) == 8 - 3  # the transitions into frames 4 and 5, and out of them, are gone
    batch = resumed.sample(64, np.random.default_rng(0))
    for part in (*batch.obs, *batch.next_obs, *batch.actions, batch.reward):
        assert np.isfinite(part).all()
    again = ReplayStore(tmp_path / "critic.replay", _replay(), {})
    again.load()
    assert again.dropped_rows == 0  # the folder was rewritten without them


def test_a_resumed_critic_counts_the_poisoned_rows_it_dropped(tmp_path: Path) -> None:
    node = make_critic_node(tmp_path)
    for t in range(4):
        critic_step(node, t, start=t == 0)
    node.replay.obs[0][-1][1] = np.inf  # a row an older critic stored, which took a 1e30 into float16
    node.frames.store.mark([1])
    node.save_checkpoint()
    resumed = make_critic_node(tmp_path)
    assert resumed.counters["replay_rows_dropped"] == 1 and len(resumed.replay) == len(node.replay) - 2
    assert all(np.isfinite(seg[:resumed.replay.filled].astype(np.float32)).all()
               for segs in resumed.replay.obs for seg in segs)
    assert make_critic_node(tmp_path).counters["replay_rows_dropped"] == 0  # rewritten without it


# ------------------------------------------------------------------ finding 2: keys and senders
@pytest.mark.parametrize("forged_key", [f"l2c/{RUN}/agent/uav1/**", f"l2c/{RUN}/agent/*/observation",
                                        f"l2c/{RUN}/agent/uav$*/observation"])
@pytest.mark.parametrize("pull", [False, True])
def test_a_wildcard_key_is_refused_by_name_and_its_sender_field_never_believed(sessions, forged_key: str,
                                                                                pull: bool) -> None:
    insider, critic = sessions
    bad = BadInputLog("critic")
    box = (PullInbox if pull else Inbox)(critic, keys.stream_wildcard(RUN, keys.OBSERVATION), ObservationMessage,
                                         bad, RUN)
    own_key = keys.data_key(RUN, keys.OBSERVATION, "uav1")
    own = MeteredPublisher(insider, own_key)
    assert own.wait_matched(10)
    forged = ObservationMessage(observation=np.ones(6, np.float32), previous_action=np.zeros(0, np.float32),
                                run=RUN, sender="uav2", episode=0, step=7, epoch=1)
    insider.put(forged_key, encode(forged))  # inside uav1's grant (agent/uav1/**), in uav2's name
    own.put(ObservationMessage(observation=np.zeros(6, np.float32), previous_action=np.zeros(0, np.float32),
                               run=RUN, sender="uav1", episode=0, step=7, epoch=1))
    got = _until(box, own_key)
    assert [g.key for g in got] == [own_key]
    assert got[0].sender == "uav1"  # the identity downstream code takes: the key's
    assert dict(bad.counts) == {"key_not_parsed": 1}
    own.undeclare()
    box.undeclare()


# ------------------------------------------------------------------ finding 7: metrics scoping
def test_the_supervisor_takes_a_roles_figures_only_under_its_own_names(sessions, tmp_path: Path) -> None:
    insider, supervisor = sessions
    bad = BadInputLog("supervisor")
    reports = Inbox(supervisor, keys.stream_wildcard(RUN, keys.AGENT_METRICS), MetricsMessage, bad, RUN)
    reports.also(keys.stream_wildcard(RUN, keys.AGENT_TRAFFIC), TrafficMessage)
    watcher = RunWatcher(tmp_path, RUN)
    metrics_key = keys.data_key(RUN, keys.AGENT_METRICS, "uav1")
    own = MeteredPublisher(insider, metrics_key)
    assert own.wait_matched(10)
    head_of = {"run": RUN, "episode": 0, "step": 5}
    own.put(MetricsMessage(values={"critic/critic_loss": -999.0, "critic/bad_input": 0.0}, sender="uav1",
                           **head_of))  # on its own exact key, with its own sender field
    insider.put(f"l2c/{RUN}/agent/uav1/**", encode(MetricsMessage(values={"critic/q_mean": 1e9}, sender="critic",
                                                                  **head_of)))
    insider.put(f"l2c/{RUN}/agent/uav1/**", encode(TrafficMessage(sent={"critic/main/progress": (3_200_000_000, 1)},
                                                                  sender="critic", **head_of)))
    own.put(MetricsMessage(values={"agent/uav1/actor_loss": 0.5}, sender="uav1", **head_of))
    for received in _until(reports, metrics_key):
        watcher.on_report(received, bad)
    watcher.close()
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [(r["source"], r["name"]) for r in rows] == [("uav1", "agent/uav1/actor_loss")]
    assert "critic/critic_loss" not in watcher.metrics and watcher.traffic.totals() == {}
    # Each wildcard put reaches both subscriptions it intersects (agent/*/metrics and agent/*/traffic).
    assert dict(bad.counts) == {"metrics_foreign_name": 1, "key_not_parsed": 2 * 2}
    own.undeclare()
    reports.undeclare()


def test_metric_names_of_each_role() -> None:
    def key(stream: keys.Stream, entity: str) -> str:
        return keys.data_key(RUN, stream, entity)

    assert metrics_problem(key(keys.CRITIC_METRICS, "main"), ["critic/q_mean", "train/success_rate"]) is None
    assert metrics_problem(key(keys.SIM_METRICS, keys.ENV_ID), ["env/episodes"]) is None
    assert metrics_problem(key(keys.AGENT_METRICS, "uav2"), ["agent/uav2/transitions"]) is None
    assert metrics_problem(key(keys.AGENT_METRICS, "uav2"), ["agent/uav1/transitions"]) is not None
    assert metrics_problem(key(keys.SIM_METRICS, keys.ENV_ID), ["critic/q_mean"]) is not None


# ------------------------------------------------------------------ finding 8: access-control denials
ACL_LINES = [  # Zenoh 1.10's trace lines (ANSI colours removed): a cache fill for a declared prefix, then two puts
    "2026-12-20T20:17:18.938760Z TRACE ThreadId(01) zenoh::net::routing::interceptor::access_control: ACL (ingress): "
    f"caching permissions for `l2c/{RUN}/agent` ...",
    *(f"2026-12-20T20:17:18.938766Z TRACE ThreadId(01) zenoh::net::routing::interceptor::access_control: b2ec on "
      f"Interface(lo)+CertCommonName(uav2)+Transport(Tls)+b2ec is {verdict} to {action} (ingress) on l2c/{RUN}/agent"
      for action, verdict in [("Query", "unauthorized"), ("Reply", "unauthorized"), ("Put", "unauthorized"),
                              ("Delete", "unauthorized"), ("Declare/Undeclare Subscriber", "authorized"),
                              ("Declare/Undeclare Queryable", "unauthorized"),
                              ("Declare/Undeclare Liveliness Token", "unauthorized"),
                              ("Liveliness Query", "authorized"), ("Declare Liveliness Subscriber", "authorized")]),
    *(f"2026-12-20T20:17:18.942649Z TRACE rx-0 ThreadId(10) zenoh::net::routing::interceptor::access_control: b2ec "
      f"on Interface(lo)+CertCommonName(uav2)+Transport(Tls)+b2ec is unauthorized to Put (ingress) on "
      f"l2c/{RUN}/agent/uav1/command" for _ in range(2)),
    f"2026-12-20T20:17:18.942700Z TRACE rx-0 ThreadId(10) zenoh::net::routing::interceptor::access_control: b2ec on "
    f"Interface(lo)+CertCommonName(uav2)+Transport(Tls)+b2ec is authorized to Put (ingress) on l2c/{RUN}/agent/uav2/x",
    f"2026-12-20T20:17:18.942800Z TRACE rx-0 ThreadId(10) zenoh::net::routing::interceptor::access_control: b2ec on "
    f"Interface(lo)+CertCommonName(uav2)+Transport(Tls)+b2ec is unauthorized to Put (egress) on l2c/{RUN}/agent/x",
    f"2026-12-20T20:17:18.942900Z TRACE rx-0 ThreadId(10) zenoh::net::routing::interceptor::access_control: b2ec on "
    f"Interface(lo)+CertCommonName(uav2)+Transport(Tls)+b2ec is unauthorized to Query (ingress) on l2c/{RUN}/sim/x",
    "2026-12-20T20:17:18.943000Z TRACE rx-0 ThreadId(10) zenoh::net::routing::interceptor::access_control: b2ec on "
    "Interface(lo)+CertCommonName(uav2)+Transport(Tls)+b2ec is unauthorized to Put (ingress) on l2c/other/agent/x",
]


def test_denial_log_counts_ingress_denials_and_skips_permission_cache_fills() -> None:
    denials, bad = DenialLog(), BadInputLog("sim")
    denials.watch(RUN, bad)
    for line in ACL_LINES:
        denials.feed(line)
    assert dict(bad.counts) == {"access_denied": 3}  # the two puts and the query of this run, not the cache fill


def command(sender: str, value: float) -> CommandMessage:
    return CommandMessage(run=RUN, sender=sender, episode=0, step=0, command=np.full(2, value, np.float32))


def test_secure_denials_on_other_roles_keys_are_counted_and_logged_once(tmp_path: Path,
                                                                       caplog: pytest.LogCaptureFixture) -> None:
    folder = make_credentials(tmp_path / "secure", RUN, TEAM)
    hub = f"tls/127.0.0.1:{free_port()}"
    sim_bus = BusConfig(listen=[hub], zenoh_config_file=config_path(folder, "sim"))
    with caplog.at_level(logging.WARNING, logger="protocol.bus"), \
            NodeRuntime(RUN, Role.SIM, keys.ENV_ID, sim_bus, handle_signals=False) as sim, \
            open_session(BusConfig(listen=[], connect=[hub], zenoh_config_file=config_path(folder, "uav2"))) as uav2, \
            open_session(BusConfig(listen=[], connect=[hub], zenoh_config_file=config_path(folder, "supervisor"))) \
            as supervisor:
        commands = sim.inbox(keys.COMMAND)
        own_key = keys.data_key(RUN, keys.COMMAND, "uav2")
        own, forged = MeteredPublisher(uav2, own_key), MeteredPublisher(uav2, keys.data_key(RUN, keys.COMMAND, "uav1"))
        assert own.wait_matched(20)
        for _ in range(5):
            forged.put(command("uav1", -1.0))  # uav2's certificate on uav1's exact key: denied by the sim's ACL
        own.put(command("uav2", 0.5))
        got = _until(commands, own_key, timeout=20)
        deadline = time.monotonic() + 10
        while sim.bad.counts["access_denied"] < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        counts = dict(sim.bad.counts)
        metrics = sim.publisher(keys.SIM_METRICS, keys.ENV_ID, must_arrive=False)
        reports = Inbox(supervisor, keys.data_key(RUN, keys.SIM_METRICS, keys.ENV_ID), MetricsMessage,
                        BadInputLog("supervisor"), RUN)
        assert metrics.wait_matched(20)
        sim.publish_metrics(metrics, step=1, episode=0, values={"env/episodes": 0.0})
        report = reports.get(timeout=10)
        for thing in (own, forged, reports):
            thing.undeclare()
    assert [g.key for g in got] == [own_key]
    assert counts == {"access_denied": 5}
    assert report is not None and report.message.values["env/access_denied"] == 5.0
    warnings = [r.getMessage() for r in caplog.records
                if r.name == "protocol.bus" and "access_denied" in r.getMessage()]
    assert len(warnings) == 1 and "'uav2'" in warnings[0] and "agent/uav1/command" in warnings[0]
