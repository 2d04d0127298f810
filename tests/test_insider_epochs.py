"""Issue 31, findings 3 and 4: a certified insider can neither move an epoch nor win a query.

Only the simulator's own messages move an epoch (``protocol.follower``): an agent's observation or a spec answer
that carries another epoch is refused by name, and the run goes on. Queries read every reply (``protocol.bus.ask``):
an impostor answering beside the real role is a conflict, refused by name, whenever it answers.

Real loopback Zenoh sessions; the faked peers (the simulator, the agents, the impostors) are plain sessions.
"""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest
import zenoh
from fakes import RUN, FakePeers, NodeThread
from test_node_critic import ACT, OBS, SPECS, TEAM
from test_trust import EPOCH, critic_step, feed_step, make_agent, make_critic_node
from test_trust import head as machine_head

from agents.config import AgentConfig
from critic.config import CriticConfig
from critic.node import CriticNode, CriticNodeSettings
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import agent_layout, make_critic
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Liveliness, ask, declare_alive, open_session, serve
from protocol.codec import encode
from protocol.keys import Role
from protocol.ports import free_port
from protocol.schemas import (
    AgentMessage,
    AgentSpecMessage,
    CriticProgress,
    ObservationMessage,
    OutcomeMessage,
    SpacesMessage,
    StateMessage,
)

pytestmark = pytest.mark.timeout(120)

SIM_EPOCH = 1_700_000_000_000_000_000
"""The simulator's lifetime in these runs (a start time in ns, as the real one's)."""


def head(step: int, sender: str, epoch: int = SIM_EPOCH) -> dict:
    return {"run": RUN, "sender": sender, "episode": 0, "step": step, "epoch": epoch}


# ------------------------------------------------------------------ the critic node, against fake peers
@pytest.fixture
def critic_with():
    """``critic_with(spec_epochs)``: a critic node whose fake agents answer their specs with these epochs (default:
    the simulator's), beside a fake simulator that answers the spaces query with ``SIM_EPOCH``."""
    started: list[tuple[NodeThread, FakePeers]] = []

    def start(spec_epochs: dict[str, int] | None = None, layouts_from_simulator: bool = False,
              impostor_spec: dict | None = None) -> tuple[NodeThread, FakePeers, object]:
        config = LearnConfig(critic=CriticConfig(hidden=16, hidden_layers=1, policy_delay=1, batch_size=4,
                                                 replay_capacity=100), agent=AgentConfig(message_size=2))
        settings = CriticNodeSettings(team=TEAM, seed=0, learning_starts=1000, timeout_s=8.0)
        layout_of = ((lambda agent, spaces: agent_layout(config, TEAM, agent, spaces.vector_dim, None,
                                                         spaces.action_dim)) if layouts_from_simulator else None)
        critic = NodeThread(Role.CRITIC, "main", lambda runtime: CriticNode(
            runtime, settings, lambda layouts: make_critic(config, layouts), layout_of=layout_of))
        fakes = FakePeers(critic.port)
        started.append((critic, fakes))
        for agent in TEAM:
            epoch = (spec_epochs or {}).get(agent, SIM_EPOCH)
            spec = AgentSpecMessage(**SPECS[agent], **head(5, agent, epoch))
            fakes.serve(keys.AGENT_SPEC, agent, lambda spec=spec: spec)
            fakes.alive(Role.AGENT, agent)
        if impostor_spec is not None:  # a second answer on uav1's spec key, as its stolen certificate may give
            forged = AgentSpecMessage(**{**SPECS["uav1"], **impostor_spec}, **head(5, "uav1"))
            fakes.serve(keys.AGENT_SPEC, "uav1", lambda: forged)
        for agent in TEAM:
            spaces = SpacesMessage(vector_dim=SPECS[agent]["vector_dim"], image_shape=np.zeros(0, np.int64),
                                   action_dim=SPECS[agent]["action_dim"], **head(0, "sim"))
            fakes.serve(keys.SPACES, agent, lambda spaces=spaces: spaces)
        fakes.alive(Role.SIM, keys.ENV_ID)
        progress = fakes.listen(keys.CRITIC_PROGRESS, "main")
        critic.start()
        assert fakes.liveliness.wait_for({(Role.CRITIC, "main")}, timeout=60)
        return critic, fakes, progress

    yield start
    for critic, fakes in started:
        critic.stop()
        fakes.close()


def publish_outcome(fakes: FakePeers, t: int) -> None:
    fakes.publish(keys.OUTCOME, keys.ENV_ID, OutcomeMessage(
        episode_start=t == 0, reward=1.0, terminated=False, truncated=False, distance=1.0, success=False,
        collision=None, reason=None, **head(t, "sim")))


def observation(t: int, agent: str, epoch: int = SIM_EPOCH) -> ObservationMessage:
    previous = np.zeros(0 if t == 0 else ACT[agent], np.float32)
    return ObservationMessage(observation=np.zeros(OBS[agent], np.float32), previous_action=previous,
                              **head(t, agent, epoch))


def progress_of(inbox, t: int, within_s: float = 20.0) -> CriticProgress:
    """The critic's progress of step ``t`` (its progress of earlier steps, resent while it waits, skipped)."""
    deadline = time.monotonic() + within_s
    while (left := deadline - time.monotonic()) > 0:
        got = inbox.get(timeout=left)
        if got is not None and got.message.step == t:
            return got.message
    raise AssertionError(f"no progress of step {t} within {within_s} s: the critic stalled")


def step(fakes: FakePeers, t: int) -> None:
    publish_outcome(fakes, t)
    for agent in TEAM:
        fakes.publish(keys.OBSERVATION, agent, observation(t, agent))


def test_an_agents_observation_with_the_next_epoch_is_refused_and_the_run_goes_on(critic_with) -> None:
    # The issue: uav1's certificate sent one observation with the simulator's epoch + 1; the critic logged
    # "simulator restarted", refused every real outcome as of an old epoch and stalled for good.
    critic, fakes, progress = critic_with()
    for t in range(2):
        step(fakes, t)
        assert progress_of(progress, t).epoch == SIM_EPOCH
    publish_outcome(fakes, 2)
    # Before the real one on the same key (Zenoh keeps a key's order): handled while step 2 is being put together.
    fakes.publish(keys.OBSERVATION, "uav1", observation(2, "uav1", epoch=SIM_EPOCH + 1))
    for agent in TEAM:
        fakes.publish(keys.OBSERVATION, agent, observation(2, agent))
    assert progress_of(progress, 2, within_s=10).transitions == 2  # stored: no restart was taken
    step(fakes, 3)
    reported = progress_of(progress, 3, within_s=10)
    assert (reported.transitions, reported.epoch) == (3, SIM_EPOCH)
    assert critic.runtime.bad.counts["epoch_ahead_of_simulator"] == 1
    assert critic.node.protocol.restarts == 0 and critic.node.protocol.lines[0].epochs.epoch == SIM_EPOCH


def test_the_critic_takes_the_epoch_from_the_simulator_not_from_an_agents_spec(critic_with) -> None:
    # The issue: at start-up an agent's spec answer carried epoch 2^61; the critic adopted it and refused every
    # real step from then on. Where the run is, it now asks of the simulator alone.
    critic, fakes, progress = critic_with({"uav2": 2**61})
    for t in range(3):
        step(fakes, t)
        reported = progress_of(progress, t, within_s=10)
        assert (reported.transitions, reported.epoch) == (t, SIM_EPOCH)
    assert critic.node.protocol.lines[0].epochs.epoch == SIM_EPOCH and critic.node.protocol.restarts == 0


def test_an_insiders_conflicting_spec_cannot_hold_the_critics_start_when_it_asks_the_simulator(critic_with) -> None:
    # The fuzz bench: uav1's stolen certificate answered uav1's spec query beside the real uav1 with another size;
    # the critic refused the conflict, asked again, and never started while it lasted. As l2c critic runs it, the
    # critic derives each agent's layout from the simulator's spaces and the run's config, and asks no agent.
    critic, fakes, progress = critic_with(layouts_from_simulator=True, impostor_spec={"vector_dim": 40})
    for t in range(3):
        step(fakes, t)
        assert progress_of(progress, t, within_s=10).transitions == t
    assert critic.node.protocol.obs_dims == [OBS[a] for a in TEAM]
    assert critic.runtime.bad.counts.get("conflicting_replies", 0) == 0  # no agent was asked


# ------------------------------------------------------------------ the protocol machines (no bus)
def test_a_restarted_simulator_is_followed_and_an_agents_part_never_announces_it() -> None:
    node = make_critic_node()
    for t in range(3):
        critic_step(node, t, start=t == 0)
    # An observation of the next lifetime that overtook the simulator's own outcome (or a forged one): refused, the
    # line keeps following the simulator it follows.
    early = ObservationMessage(observation=np.zeros(6, np.float32), previous_action=np.zeros(0, np.float32),
                               **machine_head(3, "uav1", epoch=EPOCH + 1))
    node.handle(early)
    assert node.bad.counts["epoch_ahead_of_simulator"] == 1
    assert (node.restarts, node.lines[0].epochs.epoch) == (0, EPOCH)
    # The simulator restarts: its own outcome moves the epoch; the agents follow it, and the one refused is resent.
    critic_step(node, 3, start=True, epoch=EPOCH + 1)
    node.handle(early)  # the agent's resend (protocol.faults): a copy of the part held, no refusal
    assert (node.restarts, node.lines[0].epochs.epoch, node.lines[0].assembler.last_popped) == (1, EPOCH + 1, 3)
    critic_step(node, 4, epoch=EPOCH + 1)
    assert node.transitions == 3 and node.bad.counts["old_epoch"] == 0
    assert node.bad.total == 1  # only the early part


def test_only_the_simulators_parts_move_an_agents_epoch() -> None:
    agent = make_agent()
    for t in range(2):
        feed_step(agent, t, start=t == 0)
    ahead = EPOCH + 1
    agent.handle(CriticProgress(transitions=1, updates=0, gradients=0, **machine_head(1, "critic", epoch=ahead)))
    agent.handle(AgentMessage(message=np.zeros(4, np.float32), **machine_head(1, "uav2", epoch=ahead)))
    assert agent.bad.counts["epoch_ahead_of_simulator"] == 2
    assert (agent.epochs.epoch, agent.groups[0].restarts) == (EPOCH, 0)
    agent.handle(StateMessage(vector=np.zeros(36, np.float32), **machine_head(0, "sim", epoch=ahead)))
    assert (agent.epochs.epoch, agent.groups[0].restarts) == (ahead, 1)  # the simulator's own: it restarted


# ------------------------------------------------------------------ queries, between real sessions
@pytest.fixture
def hub():
    """An asking session that listens, and ``join(name, answers)``: a peer session that connects to it and answers
    the spaces query with each of ``answers`` (``(message, delay_s, complete)``), then declares a liveliness token, so
    that once the asker sees the token it knows every queryable of that peer (one link keeps their order)."""
    port = free_port()
    with contextlib.ExitStack() as stack:
        asker = stack.enter_context(open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])))
        live = Liveliness(asker, RUN)
        stack.callback(live.undeclare)

        def join(name: str, answers: list[tuple[SpacesMessage, float, bool]]) -> None:
            peer = stack.enter_context(open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])))
            for message, delay_s, complete in answers:
                payload = encode(message)

                def on_query(query: zenoh.Query, payload: bytes = payload, delay_s: float = delay_s) -> None:
                    if delay_s:  # a late answer: the query stays open while the timer holds it
                        threading.Timer(delay_s, lambda: query.reply(SPACES_KEY, payload)).start()
                    else:
                        query.reply(SPACES_KEY, payload)

                stack.callback(peer.declare_queryable(SPACES_KEY, on_query, complete=complete).undeclare)
            stack.callback(declare_alive(peer, RUN, Role.SUPERVISOR, name).undeclare)
            assert live.wait_for({(Role.SUPERVISOR, name)}, timeout=20)

        yield asker, join


SPACES_KEY = keys.data_key(RUN, keys.SPACES, "uav1")
REAL = SpacesMessage(vector_dim=36, image_shape=np.zeros(0, np.int64), action_dim=2, **head(4, "sim"))
IMPOSTOR = SpacesMessage(vector_dim=36, image_shape=np.zeros(0, np.int64), action_dim=2, **head(4, "sim", 2**61))


@pytest.mark.parametrize(("delay_s", "complete"), [
    (0.5, False),  # the same key, after the real answer: Zenoh's default kept it alone
    # A complete queryable alone gets the query under Zenoh's default target (best matching): the real one unheard.
    (0.0, True)], ids=["a_late_impostor", "an_impostor_that_claims_to_be_complete"])
def test_an_impostors_answer_beside_the_real_one_is_a_conflict_refused_by_name(hub, delay_s: float,
                                                                               complete: bool) -> None:
    asker, join = hub
    join("real", [(REAL, 0.0, False)])
    join("impostor", [(IMPOSTOR, delay_s, complete)])
    bad = BadInputLog("asker")
    assert ask(asker, SPACES_KEY, SpacesMessage, bad, RUN, timeout=5) is None
    assert dict(bad.counts) == {"conflicting_replies": 1}


def test_copies_of_one_answer_are_one_answer(hub) -> None:
    asker, join = hub
    join("real", [(REAL, 0.0, False)])
    join("copy", [(REAL, 0.2, False)])  # the very bytes again, as through a second path
    bad = BadInputLog("asker")
    assert ask(asker, SPACES_KEY, SpacesMessage, bad, RUN, timeout=5) == REAL
    assert bad.total == 0


def test_the_served_answer_alone_is_taken() -> None:
    port = free_port()
    with (open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as asker,
          open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as sim):
        queryable = serve(sim, SPACES_KEY, lambda: REAL)
        bad = BadInputLog("asker")
        assert ask(asker, SPACES_KEY, SpacesMessage, bad, RUN, timeout=10) == REAL
        assert bad.total == 0
        queryable.undeclare()
