"""One test per trust rule (protocol/trust.py): a forged message in, its refusal counted, the node's state unchanged.

The roles' protocol state machines (``agents.protocol``, ``critic.protocol``) run here without a bus (what they
hand over to send is recorded by topic), so each rule is checked in milliseconds; tests/test_secure.py checks what
only the bus can (mTLS, ACL).
"""

from __future__ import annotations

import pickle
import time
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch

from agents.config import AgentConfig
from agents.node import AgentNodeSettings
from agents.protocol import AgentProtocol
from common.checkpoint import CheckpointError, CheckpointFile, load_checkpoint, save_checkpoint
from critic.config import CriticConfig
from critic.node import CriticNodeSettings
from critic.protocol import CriticProtocol
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import make_agent_learner, make_critic, make_sent_store
from protocol import keys
from protocol.bus import Inbox
from protocol.codec import encode
from protocol.faults import Timeouts
from protocol.layout import AgentLayout
from protocol.lockstep import StepAssembler
from protocol.schemas import (
    AgentMessage,
    BatchReply,
    BatchRequest,
    CommandMessage,
    CriticProgress,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
)
from protocol.trust import MAX_WAITING_REQUESTS, BadInputLog, EpochGate, gradient_problem, in_window, key_sender

if TYPE_CHECKING:
    from simulator.protocol import SimProtocol

RUN = "trust"
EPOCH = 1_000
TEAM = ["uav1", "uav2"]


class Recorded:
    """A role's protocol state machine with no bus: what it hands over to send is recorded by topic
    (``<stream>/<entity>[/g<group>]``) in ``published``; everything else is the machine's own."""

    def __init__(self, machine: AgentProtocol | CriticProtocol) -> None:
        object.__setattr__(self, "machine", machine)
        object.__setattr__(self, "published", {})

    def _record(self, outgoing: list) -> None:
        for item in outgoing:
            if hasattr(item, "topic"):
                self.published.setdefault(item.topic, []).append(item.message)

    def handle(self, message: object, group: int = 0) -> None:
        self._record(self.machine.handle(message, group))

    def advance(self) -> None:
        self._record(self.machine.advance())

    def give_up_lost_gradients(self, now: float) -> None:
        self._record(self.machine.give_up_lost_gradients(now))

    def __getattr__(self, name: str):
        return getattr(self.machine, name)

    def __setattr__(self, name: str, value: object) -> None:
        setattr(self.machine, name, value)


def head(step: int, sender: str, episode: int = 0, epoch: int = EPOCH) -> dict:
    return {"run": RUN, "sender": sender, "episode": episode, "step": step, "epoch": epoch}


def outcome(step: int, start: bool = False, reward: float = 0.0, epoch: int = EPOCH) -> OutcomeMessage:
    return OutcomeMessage(episode_start=start, reward=reward, terminated=False, truncated=False, distance=5.0,
                          success=False, collision=None, reason=None, **head(step, "sim", epoch=epoch))


# ------------------------------------------------------------------ pure rules
def test_identity_comes_from_the_key() -> None:
    assert key_sender(keys.data_key(RUN, keys.COMMAND, "uav1")) == "uav1"
    assert key_sender(keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID)) == "sim"
    assert key_sender(keys.data_key(RUN, keys.Q_GRADIENT, "uav1")) == "critic"


def test_epoch_gate_refuses_older_epochs_and_adopts_newer_ones() -> None:
    gate = EpochGate(EPOCH)
    assert [gate.check(e) for e in (EPOCH, EPOCH - 1, EPOCH + 1)] == ["same", "old", "new"]
    gate.adopt(EPOCH - 5)
    assert gate.epoch == EPOCH
    assert EpochGate().check(123) == "same"  # unknown yet: the first one is taken


def test_step_window() -> None:
    assert in_window(10, 5, window=5) and not in_window(11, 5, window=5)
    assert not in_window(2, 5, window=5, behind=2) and in_window(3, 5, window=5, behind=2)


def test_assembler_refuses_far_future_steps_and_never_evicts_the_live_step() -> None:
    assembler = StepAssembler(["state", "outcome"], max_pending=8, window=100, anchor=0)
    assert assembler.add(0, "state", "real") is None
    # 70 outcomes at step 2^40 (the hang): refused, nothing held.
    assert {assembler.add(2**40 + i, "outcome", "forged") for i in range(70)} == {"step_outside_window"}
    # A flood inside the window: bounded, the furthest future goes first, the live step 0 stays.
    reasons = [assembler.add(step, "outcome", "forged") for step in range(1, 60)]
    assert len(assembler.pending_steps) == 8 and 0 in assembler.pending_steps
    assert "pending_full" in reasons
    assert assembler.add(0, "state", "replayed") == "duplicate_part"
    assert assembler.add(0, "outcome", "real") is None
    assert assembler.pop() == (0, {"state": "real", "outcome": "real"})


def test_gradients_must_be_finite_bounded_and_of_the_batch_shape() -> None:
    assert gradient_problem(np.ones((4, 3), np.float32), 4, 3, 10.0) is None
    assert gradient_problem(np.full((4, 3), 1e6, np.float32), 4, 3, 10.0).reason == "gradient_too_large"
    assert gradient_problem(np.full((4, 3), np.nan, np.float32), 4, 3, 10.0).reason == "gradient_not_finite"
    assert gradient_problem(np.ones((4, 2), np.float32), 4, 3, 10.0).reason == "gradient_bad_shape"


def _sample(key: str, message) -> SimpleNamespace:
    payload = encode(message)
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))


def _offline_inbox(bad: BadInputLog, **kwargs) -> Inbox:
    session = SimpleNamespace(declare_subscriber=lambda key, callback: SimpleNamespace(undeclare=lambda: None))
    return Inbox(session, "l2c/trust/**", CommandMessage, bad, RUN, **kwargs)


def test_inbox_refuses_a_sender_field_that_is_not_the_keys_owner() -> None:
    bad = BadInputLog("test")
    inbox = _offline_inbox(bad)
    command = CommandMessage(command=np.zeros(2, np.float32), **head(3, "uav1"))
    inbox.offer(_sample(keys.data_key(RUN, keys.COMMAND, "uav2"), command), CommandMessage)
    assert bad.counts["sender_mismatch"] == 1 and inbox.get(timeout=0) is None
    inbox.offer(_sample(keys.data_key(RUN, keys.COMMAND, "uav1"), command), CommandMessage)
    assert inbox.get(timeout=0).message == command


def test_inbox_is_bounded_per_key_so_a_flood_cannot_crowd_out_other_keys() -> None:
    bad = BadInputLog("test")
    inbox = _offline_inbox(bad, maxsize=100, per_key=10)
    flood = keys.data_key(RUN, keys.COMMAND, "uav2")
    for step in range(1000):
        inbox.offer(_sample(flood, CommandMessage(command=np.zeros(2, np.float32), **head(step, "uav2"))),
                    CommandMessage)
    assert bad.counts["inbox_full"] == 990
    real = CommandMessage(command=np.zeros(2, np.float32), **head(0, "uav1"))
    inbox.offer(_sample(keys.data_key(RUN, keys.COMMAND, "uav1"), real), CommandMessage)
    got = inbox.drain()
    assert len(got) == 11 and got[-1].message == real
    assert inbox.queued_per_key == {}  # the per-key counts go back to zero as messages are taken


def test_inbox_is_bounded_in_all_too() -> None:
    bad = BadInputLog("test")
    inbox = _offline_inbox(bad, maxsize=15, per_key=10)
    for agent in ("uav1", "uav2"):
        for step in range(20):
            inbox.offer(_sample(keys.data_key(RUN, keys.COMMAND, agent),
                                CommandMessage(command=np.zeros(2, np.float32), **head(step, agent))),
                        CommandMessage)
    assert bad.counts["inbox_full"] == 25 and len(inbox.drain()) == 15
    inbox.offer(_sample(keys.data_key(RUN, keys.COMMAND, "uav1"),
                        CommandMessage(command=np.zeros(2, np.float32), **head(99, "uav1"))), CommandMessage)
    assert inbox.get(timeout=0).message.step == 99  # room again once taken


# ------------------------------------------------------------------ the agent node
def small_training() -> LearnConfig:
    agent = AgentConfig(message_size=4, feature_dim=8, conv_channels=4, conv_layers=2, hidden=16, hidden_layers=1,
                        image_buffer_size=64, encoder_batch=4)
    return LearnConfig(learning_starts=1, encoder_every=1, agent=agent)


SPACES = SpacesMessage(vector_dim=36, image_shape=np.zeros(0, np.int64), action_dim=2, **head(0, "sim"))


def make_agent(tmp_path: Path | None = None, spaces: SpacesMessage = SPACES, max_norm: float = 100.0,
               lockstep: bool = True) -> Recorded:
    config = small_training()
    settings = AgentNodeSettings(agent_id="uav1", team=TEAM, learning_starts=1, encoder_every=1,
                                 max_q_gradient_norm=max_norm, lockstep=lockstep,
                                 checkpoint_path=str(tmp_path / "agent.pt") if tmp_path else "")
    learner = make_agent_learner(config, TEAM, "uav1", spaces)
    agent = AgentProtocol(settings, RUN, BadInputLog("uav1"), learner, make_sent_store(config, learner), [spaces])
    agent.load_checkpoint()
    return Recorded(agent)


def feed_step(agent: Recorded, step: int, start: bool = False) -> None:
    """The simulator's step, the peer's message of the step before, then the critic's progress."""
    if not start:
        agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(step - 1, "uav2")))
    agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(step, "sim")))
    agent.handle(outcome(step, start))
    agent.advance()
    agent.handle(CriticProgress(transitions=step, updates=0, gradients=0, **head(step, "critic")))
    agent.advance()
    assert agent.assembler.last_popped == step and agent.groups[0].step is None


def request(batch_id: int, width: int = 40, rows: int = 4, gradients_before: int = 0) -> BatchRequest:
    obs = np.zeros((rows, width), np.float32)
    return BatchRequest(batch_id=batch_id, gradients_before=gradients_before, steps=np.arange(rows),
                        next_steps=np.arange(rows) + 1, observations=obs, next_observations=obs,
                        want_policy_actions=True, **head(0, "critic"))


def snapshot(agent: Recorded) -> dict:
    return {"actor": [p.detach().clone() for p in agent.learner.actor.parameters()],
            # The very messages held (messages compare by identity): a replaced or added part shows.
            "pending": {s: agent.assembler.parts(s) for s in agent.assembler.pending_steps},
            "last_popped": agent.assembler.last_popped,
            "peer_messages": dict(agent.groups[0].peer_messages),
            "progress": (agent.groups[0].progress_step, agent.groups[0].progress_gradients),
            "batches": list(agent.rounds.batches), "waiting": len(agent.rounds.waiting_requests),
            "sent_steps": agent.sent.steps.copy(), "replies": len(agent.published.get("batch_reply/uav1", []))}


def assert_unchanged(before: dict, after: dict) -> None:
    assert all(torch.equal(a, b) for a, b in zip(before.pop("actor"), after.pop("actor"), strict=True))
    assert np.array_equal(before.pop("sent_steps"), after.pop("sent_steps"))
    assert before == after


def test_agent_refuses_far_future_steps_and_keeps_its_live_step() -> None:
    agent = make_agent()
    feed_step(agent, 0, start=True)
    agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(1, "sim")))  # live step 1, incomplete
    before = snapshot(agent)
    for i in range(70):
        agent.handle(outcome(2**40 + i))
    agent.handle(CriticProgress(transitions=0, updates=0, gradients=0, **head(5_000_000, "critic")))
    assert agent.bad.counts["step_outside_window"] == 70 and agent.bad.counts["progress_ahead"] == 1
    assert_unchanged(before, snapshot(agent))


def test_agent_refuses_a_replayed_episode_start_of_an_older_epoch() -> None:
    agent = make_agent()
    for t in range(3):
        feed_step(agent, t, start=t == 0)
    before = snapshot(agent)
    agent.handle(outcome(0, start=True, epoch=EPOCH - 1))  # a capture of the previous simulator
    agent.handle(outcome(1, start=True))  # a capture of this one: a step already handled
    assert agent.bad.counts["old_epoch"] == 1 and agent.bad.counts["step_stale"] == 1
    assert_unchanged(before, snapshot(agent))  # no restart path: the sent-observation store is intact


def test_agent_takes_copies_sent_again_by_the_resynchronisation_for_what_they_are() -> None:
    # protocol.faults sends things again on purpose: no refusal for an identical copy, a refusal for a different one.
    agent = make_agent()
    for t in range(3):
        feed_step(agent, t, start=t == 0)
    commands = len(agent.published["command/uav1"])
    agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(2, "sim")))  # the simulator republishes 2
    agent.handle(outcome(2))
    assert agent.bad.total == 0 and agent.counters["resends"] == 1
    assert agent.published["command/uav1"][-1].step == 2 and len(agent.published["command/uav1"]) == commands + 1
    agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(2, "uav2")))
    agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(2, "uav2")))  # resent by uav2
    agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(3, "sim")))  # step 3 waits for its outcome
    agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(3, "sim")))  # republished
    assert agent.bad.total == 0
    agent.handle(StateMessage(vector=np.ones(36, np.float32), **head(3, "sim")))  # another state for step 3
    agent.handle(AgentMessage(message=np.ones(4, np.float32), **head(2, "uav2")))  # another message of step 2
    counts = agent.bad.counts
    assert counts["duplicate_part"] == 1 and counts["duplicate_message"] == 1 and agent.bad.total == 2
    assert np.array_equal(agent.assembler.held(3, "state").vector, np.zeros(36, np.float32))  # the first stays


def test_agent_refuses_batch_slices_of_the_wrong_width_without_crashing() -> None:
    agent = make_agent()
    before = snapshot(agent)
    for batch_id in range(1, 4):
        agent.handle(request(batch_id, width=41))
    assert agent.bad.counts["batch_bad_shape"] == 3
    assert_unchanged(before, snapshot(agent))
    agent.handle(request(4))  # a right one is still answered
    assert agent.published["batch_reply/uav1"][-1].batch_id == 4


def test_agent_refuses_a_huge_q_gradient_and_still_applies_the_real_one() -> None:
    agent = make_agent()
    agent.handle(request(1))
    before = snapshot(agent)
    agent.handle(QGradient(batch_id=1, dq_da=np.full((4, 6), 1e6, np.float32), **head(0, "critic")))
    assert agent.bad.counts["gradient_too_large"] == 1
    assert_unchanged(before, snapshot(agent))
    agent.handle(QGradient(batch_id=1, dq_da=np.ones((4, 6), np.float32), **head(0, "critic")))
    assert agent.gradients_applied == 1 and agent.counters["unknown_batches"] == 0


def test_agent_bounds_peer_messages_and_requests() -> None:
    agent = make_agent()
    feed_step(agent, 0, start=True)
    before = snapshot(agent)
    for step in range(1_000, 2_000):
        agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(step, "uav2")))
    agent.handle(AgentMessage(message=np.zeros(3, np.float32), **head(0, "uav2")))
    agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(0, "uav2", epoch=EPOCH - 1)))
    for i in range(100):  # requests that wait for gradients that will never come
        agent.handle(request(10 + i, gradients_before=10_000))
    counts = agent.bad.counts
    assert counts["message_outside_window"] == 1_000 and counts["message_bad_size"] == 1
    assert counts["other_epoch"] == 1 and counts["requests_full"] == 100 - MAX_WAITING_REQUESTS
    after = snapshot(agent)
    assert after.pop("waiting") == MAX_WAITING_REQUESTS and before.pop("waiting") == 0
    assert_unchanged(before, after)


def test_agent_is_answering_again_a_resend_interval_after_a_burst_of_lost_gradients() -> None:
    # A flood that fills the inbox can drop dozens of the critic's Q-gradients in a row. The agent's count
    # then lags the critic's by any amount: the request waits, and a resend interval later it is answered.
    agent = make_agent()
    agent.handle(request(1, gradients_before=0))
    assert agent.published["batch_reply/uav1"][-1].batch_id == 1 and agent.gradients_applied == 0
    agent.handle(request(60, gradients_before=50))  # gradients 0..49 (batches 1..50) never came
    assert agent.published["batch_reply/uav1"][-1].batch_id == 1 and len(agent.rounds.waiting_requests) == 1
    agent.give_up_lost_gradients(now=time.monotonic() + agent.timeouts.resend_s + 1)  # a resend interval later
    assert agent.published["batch_reply/uav1"][-1].batch_id == 60 and agent.rounds.gradients.lost == 50
    # A gradient for a batch this agent no longer holds moves the count only when it is one the critic could send.
    agent.handle(QGradient(batch_id=7, dq_da=np.full((4, 6), 1e6, np.float32), **head(0, "critic")))
    assert agent.bad.counts["gradient_too_large"] == 1 and agent.gradients_applied == 50
    agent.handle(QGradient(batch_id=7, dq_da=np.ones((4, 6), np.float32), **head(0, "critic")))
    assert agent.counters["unknown_batches"] == 1 and agent.gradients_applied == 51


def test_agent_checkpoint_of_other_spaces_is_refused_and_never_overwritten(tmp_path: Path) -> None:
    agent = make_agent(tmp_path)
    agent.transitions = 7
    agent.save_checkpoint()
    saved = (tmp_path / "agent.pt").read_bytes()
    other = SpacesMessage(vector_dim=12, image_shape=np.zeros(0, np.int64), action_dim=2, **head(0, "sim"))
    impostor = make_agent(spaces=other)
    impostor.checkpoint = CheckpointFile(tmp_path / "agent.pt")
    with pytest.raises(CheckpointError, match="agent.pt does not fit"):  # joined a different run's spaces
        impostor.load_checkpoint()  # the role exits on it (code 78, no restart)
    assert impostor.checkpoint.refused and impostor.transitions == 0
    impostor.save_checkpoint()
    assert (tmp_path / "agent.pt").read_bytes() == saved
    assert make_agent(tmp_path).transitions == 7  # the right spaces still resume from it


@pytest.mark.parametrize("saved,critic_count,adopted", [(7, 12, 12), (7, 50, 7), (7, 5, 5), (100, 5, 100)])
def test_a_resumed_agent_counts_from_the_critics_transitions_once(tmp_path: Path, saved: int, critic_count: int,
                                                                   adopted: int) -> None:
    """Its checkpoint's count lags the run's (its last save was older) or leads it (it observed steps the critic
    never stored before both stopped: one step ahead, every later kept save of it was one weight sending early and
    no set of the team was of one round); the critic's (kept exactly) is adopted if the gap is plausible (at most
    checkpoint_every + the free-running lead: 10 + 32 here), and only once."""
    agent = make_agent(tmp_path)
    agent.transitions = saved
    agent.save_checkpoint()
    again = make_agent(tmp_path)
    again.s.checkpoint_every = 10
    again.handle(StateMessage(vector=np.zeros(36, np.float32), **head(0, "sim")))
    again.handle(outcome(0, True))
    again.advance()
    again.handle(CriticProgress(transitions=critic_count, updates=0, gradients=0, **head(0, "critic")))
    assert again.transitions == adopted
    again.handle(CriticProgress(transitions=critic_count + 5, updates=0, gradients=0, **head(0, "critic")))
    assert again.transitions == adopted


class _Exploit:
    def __reduce__(self):
        return (Path.write_text, (Path(self.target), "owned"))


def test_a_checkpoint_cannot_run_code(tmp_path: Path) -> None:
    exploit = _Exploit()
    exploit.target = str(tmp_path / "ran")
    path = tmp_path / "planted.pt"
    torch.save({"learner": exploit}, path)
    with pytest.raises(CheckpointError, match="planted.pt cannot be read") as refused:
        load_checkpoint(path)
    assert isinstance(refused.value.__cause__, pickle.UnpicklingError)
    assert not (tmp_path / "ran").exists()
    save_checkpoint(tmp_path / "ok.pt", {"a": np.arange(3), "rng": np.random.default_rng(0).bit_generator.state})
    assert list(load_checkpoint(tmp_path / "ok.pt")["a"]) == [0, 1, 2]


# ------------------------------------------------------------------ the critic node
LAYOUTS = [AgentLayout(name="uav1", vector_dim=4, image_shape=None, action_dim=2, received_dim=2, message_dim=2,
                       feature_dim=0),
           AgentLayout(name="uav2", vector_dim=3, image_shape=None, action_dim=0, received_dim=2, message_dim=2,
                       feature_dim=0)]


def make_critic_node(tmp_path: Path | None = None, layouts: list[AgentLayout] = LAYOUTS, groups: int = 1
                     ) -> Recorded:
    config = LearnConfig(critic=CriticConfig(hidden=16, hidden_layers=1, policy_delay=1, batch_size=4,
                                             replay_capacity=100))
    settings = CriticNodeSettings(team=TEAM, seed=0, learning_starts=1000, timeout_s=8.0, groups=groups,
                                  checkpoint_path=str(tmp_path / "critic.pt") if tmp_path else "")
    critic, replay = make_critic(config, layouts)
    node = CriticProtocol(settings, RUN, BadInputLog("critic"), layouts, critic, replay, [], [(EPOCH, 0)] * groups)
    node.load_checkpoint()
    return Recorded(node)


def critic_step(node: Recorded, t: int, start: bool = False, reward: float = 0.0, epoch: int = EPOCH,
                obs_size: dict | None = None, group: int = 0) -> None:
    node.handle(outcome(t, start, reward, epoch=epoch), group)
    for layout in LAYOUTS:
        size = (obs_size or {}).get(layout.name, layout.obs_dim)
        action = np.zeros(0 if start else layout.ext_action_dim, np.float32)
        node.handle(ObservationMessage(observation=np.zeros(size, np.float32), previous_action=action,
                                          **head(t, layout.name, epoch=epoch)), group)
    node.advance()


def critic_state(node: Recorded) -> tuple:
    return (node.transitions, len(node.replay), float(node.replay.reward[: node.replay.filled].sum()), node.restarts,
            node.lines[0].assembler.last_popped, len(node.lines[0].assembler.pending_steps),
            len(node.published["progress/main"]))


def test_critic_refuses_forged_far_future_steps_and_old_epochs() -> None:
    node = make_critic_node()
    for t in range(3):
        critic_step(node, t, start=t == 0, reward=1.0)
    before = critic_state(node)
    for t in range(5_000_000, 5_000_030):  # the 30 complete forged steps with reward 12345
        critic_step(node, t, reward=12345.0)
    critic_step(node, 0, start=True, epoch=EPOCH - 1)  # a replayed episode start of an older simulator
    critic_step(node, 3, obs_size={"uav1": 5})  # wrong observation size: refused before it takes a slot
    counts = node.bad.counts
    assert counts["step_outside_window"] == 30 * 3 and counts["old_epoch"] == 3
    assert counts["observation_bad_size"] == 1
    assert critic_state(node)[:5] == before[:5]  # no transition, no reward, no restart
    assert 12345.0 not in node.replay.reward


def test_critic_takes_republished_steps_and_resent_replies_for_copies() -> None:
    node = make_critic_node()
    node.credit.learning_starts = 0
    for t in range(4):
        critic_step(node, t, start=t == 0)
    before = critic_state(node)[:6]
    node.handle(outcome(3))  # the simulator republishes the step it waits on: held already
    assert node.bad.total == 0 and critic_state(node)[:6] == before
    r = node.rounds.round
    m = len(r.batch.index)
    good = BatchReply(batch_id=r.batch_id, actions=np.zeros((m if r.want_policy_actions else 0, 4), np.float32),
                      target_actions=np.zeros((m, 4), np.float32), **head(3, "uav1"))
    node.handle(good)
    node.handle(BatchReply(batch_id=r.batch_id, actions=good.actions, target_actions=good.target_actions,
                              **head(3, "uav1")))  # its copy, sent again from the agent's cache
    assert node.bad.total == 0
    stored = node.lines[0].assembler.last_popped  # the update round of that step waits for its replies
    node.handle(outcome(stored))  # a copy of the step stored last
    assert node.bad.total == 0 and critic_state(node)[:6] == before
    node.handle(outcome(3, reward=5.0))  # not a copy: a forgery of the step held
    node.handle(outcome(stored, reward=5.0))  # and of the step stored
    assert (node.bad.counts["duplicate_part"], node.bad.counts["step_stale"]) == (1, 1)


def test_critic_refuses_replies_out_of_range_and_second_replies() -> None:
    node = make_critic_node()
    node.credit.learning_starts = 0
    for t in range(4):
        critic_step(node, t, start=t == 0)
    assert node.rounds.round is not None
    r = node.rounds.round
    m = len(r.batch.index)
    good = {a.name: np.zeros((m, a.ext_action_dim), np.float32) for a in LAYOUTS}
    forged = BatchReply(batch_id=r.batch_id, actions=np.full((m if r.want_policy_actions else 0, 4), 9.0, np.float32),
                        target_actions=np.full((m, 4), 9.0, np.float32), **head(3, "uav1"))
    node.handle(forged)
    node.handle(BatchReply(batch_id=r.batch_id, actions=good["uav1"], target_actions=good["uav1"],
                              **head(3, "uav1")))
    assert node.bad.counts["duplicate_reply"] == 1
    node.handle(BatchReply(batch_id=r.batch_id, actions=good["uav2"][: m if r.want_policy_actions else 0],
                              target_actions=good["uav2"], **head(3, "uav2")))
    updates = node.critic.updates
    node.advance()
    assert node.bad.counts["reply_out_of_range"] == 1 and node.critic.updates == updates


def test_critic_checkpoint_of_other_layouts_is_refused_and_never_overwritten(tmp_path: Path) -> None:
    node = make_critic_node(tmp_path)
    for t in range(3):
        critic_step(node, t, start=t == 0)
    node.save_checkpoint()
    saved = (tmp_path / "critic.pt").read_bytes()
    wider = [LAYOUTS[0], AgentLayout(name="uav2", vector_dim=9, image_shape=None, action_dim=0, received_dim=2,
                                     message_dim=2, feature_dim=0)]
    with pytest.raises(CheckpointError, match="critic.pt does not fit"):
        make_critic_node(tmp_path, layouts=wider)  # the role exits on it (code 78, no restart)
    (tmp_path / "critic.pt").unlink()
    with pytest.raises(CheckpointError, match=r"critic.replay/inc-\d+.npz cannot be used"):
        make_critic_node(tmp_path, layouts=wider)  # the replay on disk alone is judged by its sizes too
    (tmp_path / "critic.pt").write_bytes(saved)
    impostor = make_critic_node(layouts=wider)
    impostor.checkpoint = CheckpointFile(tmp_path / "critic.pt")
    with pytest.raises(CheckpointError):
        impostor.load_checkpoint()
    assert impostor.checkpoint.refused
    impostor.save_checkpoint()
    assert (tmp_path / "critic.pt").read_bytes() == saved


def test_a_killed_critic_restarts_with_every_transition_it_stored(tmp_path: Path) -> None:
    """Killed between checkpoints (no exit save): the journal gives back every stored transition."""
    node = make_critic_node(tmp_path)
    for t in range(12):
        critic_step(node, t, start=t == 0, reward=float(t))
        if t == 4:
            node.save_checkpoint()  # a checkpoint, then 7 more steps journaled only
    assert node.transitions == 11
    node.frames.store.close()  # SIGKILL: nothing more is written
    again = make_critic_node(tmp_path)
    assert (again.transitions, len(again.replay)) == (11, 11)
    assert float(again.replay.reward[:again.replay.filled].sum()) == float(sum(range(1, 12)))
    np.testing.assert_array_equal(again.frames.steps[:12], np.arange(12))
    assert again.replay.open == {}  # the episode in flight starts again: the next step opens one
    written = again.frames.written
    critic_step(again, 11, reward=11.0)  # the last stored step, sent again by its peers after the restart
    assert (again.frames.written, again.transitions, again.bad.total) == (written, 11, 0)
    critic_step(again, 12, reward=12.0)
    assert again.transitions == 11 and again.counters["episode_breaks"] == 1
    critic_step(again, 13, reward=13.0)
    assert again.transitions == 12


def test_a_killed_critic_of_two_groups_gives_each_group_back_its_own_transitions(tmp_path: Path) -> None:
    """Two rollout groups interleaved, a kill between checkpoints: each group's transitions come back under its
    own group, each group's resent last step is recognised, and each group's episode starts again on its own."""
    node = make_critic_node(tmp_path, groups=2)
    for t in range(8):
        for g in (0, 1):
            critic_step(node, t, start=t == 0, reward=100.0 * g + t, group=g)
        if t == 3:
            node.save_checkpoint()
    assert node.transitions == 14
    node.frames.store.close()  # SIGKILL
    again = make_critic_node(tmp_path, groups=2)
    assert (again.transitions, len(again.replay), again.replay.filled) == (14, 14, 16)
    filled = again.replay.filled
    stored = {(int(g), int(t)) for g, t in zip(again.frames.groups[:filled], again.frames.steps[:filled], strict=True)}
    assert stored == {(g, t) for g in (0, 1) for t in range(8)}
    valid = again.replay.valid[:filled]
    for g in (0, 1):  # every reward is stored under the group that earned it
        mine = valid & (again.frames.groups[:filled] == g)
        assert sorted(again.replay.reward[:filled][mine].tolist()) == [100.0 * g + t for t in range(1, 8)]
    written = again.frames.written
    for g in (0, 1):
        critic_step(again, 7, reward=100.0 * g + 7, group=g)  # each group's last stored step, resent
    assert (again.frames.written, again.transitions, again.bad.total) == (written, 14, 0)
    for t in (8, 9):
        for g in (0, 1):
            critic_step(again, t, reward=100.0 * g + t, group=g)
    assert again.counters["episode_breaks"] == 2 and again.transitions == 16  # one break per group, then on


def test_a_replay_folder_without_a_network_checkpoint_is_still_resumed(tmp_path: Path) -> None:
    node = make_critic_node(tmp_path)
    for t in range(6):
        critic_step(node, t, start=t == 0)
    node.frames.store.close()  # killed before its first checkpoint
    assert not (tmp_path / "critic.pt").exists()
    assert make_critic_node(tmp_path).transitions == 5


# ------------------------------------------------------------------ the simulator
def make_sim(timeout_s: float = 2.0) -> SimProtocol:
    """A simulator's protocol state with no env and no bus: uav1 flies (a command of 2), uav2 only looks."""
    from simulator.protocol import SimProtocol  # here: the simulator package loads MuJoCo

    return SimProtocol(RUN, BadInputLog("sim/env"), epoch=EPOCH, action_shapes={"uav1": (2,), "uav2": (0,)},
                       cameras=["uav2"], timeouts=Timeouts(timeout_s))


def sim_step(sim: SimProtocol, step: int, episode: int = 0, start: bool = False, reward: float = 0.0) -> list:
    """What ``sim`` sends for step ``step``, now in flight, and the wait for its commands begun (at time 0)."""
    observations = {"uav1": np.zeros(36, np.float32), "uav2": {"image": np.zeros((3, 4, 4), np.uint8)}}
    infos = {a: {"distance": 5.0, "success": False, "collision": None, "reason": None} for a in TEAM}
    sent = sim.publish(step, episode, observations, infos, reward=reward, episode_start=start)
    sim.await_commands(0.0)
    return sent


def command(step: int, value: float = 1.0, episode: int = 0, epoch: int = EPOCH) -> CommandMessage:
    return CommandMessage(command=np.full(2, value, np.float32), **head(step, "uav1", episode, epoch))


UAV1_COMMANDS = keys.data_key(RUN, keys.COMMAND, "uav1")


def test_simulator_refuses_future_and_other_epoch_commands() -> None:
    sim = make_sim()
    sim_step(sim, 5, start=True)
    for step in range(10, 150):  # the 150 forged steps ahead
        sim.on_command(UAV1_COMMANDS, command(step))
    sim.on_command(UAV1_COMMANDS, command(5, epoch=EPOCH - 1))  # a replay of an older lifetime
    assert sim.stats.dropped_commands["command_future"] == 140
    assert sim.stats.dropped_commands["command_other_epoch"] == 1
    assert sim.bad.counts == sim.stats.dropped_commands  # counted in the node's bad-input log too
    assert sim.actions == {} and sim.early_steps == [] and not sim.complete
    sim.on_command(UAV1_COMMANDS, command(5))
    sim.on_command(UAV1_COMMANDS, command(5))  # resent by the agent (protocol.faults): no news
    assert sim.stats.dropped_commands["command_duplicate"] == 0
    sim.on_command(UAV1_COMMANDS, command(5, value=-1.0))  # a different one: refused, the first one stays
    assert np.array_equal(sim.actions["uav1"], np.ones(2)) and sim.stats.dropped_commands["command_duplicate"] == 1
    assert sim.complete


def test_simulator_judges_a_command_by_its_key() -> None:
    sim = make_sim()
    sim_step(sim, 0, start=True)
    uav2 = keys.data_key(RUN, keys.COMMAND, "uav2")
    sim.on_command(uav2, CommandMessage(command=np.zeros(0, np.float32), **head(0, "uav2")))
    sim.on_command(UAV1_COMMANDS, CommandMessage(command=np.zeros(2, np.float32), **head(0, "uav2")))
    sim.on_command(UAV1_COMMANDS, CommandMessage(command=np.zeros(3, np.float32), **head(0, "uav1")))
    assert dict(sim.stats.dropped_commands) == {"command_for_unknown_agent": 1, "command_sender_mismatch": 1,
                                                "command_bad_size": 1}
    assert sim.actions == {}


# ------------------------------------------------------------------ memory bounds
def test_a_replay_capacity_beyond_the_machines_memory_is_refused_naming_the_field() -> None:
    from common.memory import check_fits, physical_memory_bytes

    check_fits("critic.replay_capacity", 100, 100 * 64)
    with pytest.raises(ValueError, match="critic.replay_capacity=1,000,000,000 needs .* lower critic.replay_capacity"):
        check_fits("critic.replay_capacity", 10**9, 80 * 10**9, total=16 * 2**30)
    huge = LearnConfig(critic=CriticConfig(replay_capacity=physical_memory_bytes() // 8))
    with pytest.raises(ValueError, match="critic.replay_capacity"):
        make_critic(huge, LAYOUTS)


def test_conflicting_answers_to_a_query_are_both_refused() -> None:
    from protocol import bus

    real = SpacesMessage(vector_dim=36, image_shape=np.zeros(0, np.int64), action_dim=2, **head(4, "sim"))
    fake = SpacesMessage(vector_dim=7, image_shape=np.zeros(0, np.int64), action_dim=3, **head(0, "sim"))

    def session_answering(*answers):
        replies = [SimpleNamespace(ok=SimpleNamespace(key_expr=key,
                                                      payload=SimpleNamespace(to_bytes=lambda a=a: encode(a))))
                   for a in answers]
        listener = SimpleNamespace(undeclare=lambda: None)
        querier = SimpleNamespace(declare_matching_listener=lambda cb: listener, undeclare=lambda: None,
                                  matching_status=SimpleNamespace(matching=True), get=lambda: iter(replies))
        return SimpleNamespace(declare_querier=lambda key, **options: querier)

    key = keys.data_key(RUN, keys.SPACES, "uav1")
    bad = BadInputLog("test")
    assert bus.ask(session_answering(real), key, SpacesMessage, bad, RUN) == real
    assert bus.ask(session_answering(real, fake), key, SpacesMessage, bad, RUN) is None
    assert bad.counts["conflicting_replies"] == 1


def test_a_free_running_agent_stays_within_a_bounded_lead_of_the_critic() -> None:
    # Free-running, a critic slower than the simulator (or restarting behind a backlog) fell out of its step
    # window and refused every later step: the faults bench's free-running run stored nothing more after a kill.
    from protocol.faults import FREE_RUN_LEAD

    agent = make_agent(lockstep=False)

    def step(t: int) -> None:
        if t:
            agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(t - 1, "uav2")))
        agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(t, "sim")))
        agent.handle(outcome(t, start=t == 0))
        agent.advance()

    for t in range(10):  # no critic heard yet: nothing holds the team back
        step(t)
    assert agent.groups[0].step is None
    agent.handle(CriticProgress(transitions=0, updates=0, gradients=0, **head(0, "critic")))
    for t in range(10, FREE_RUN_LEAD + 1):
        step(t)
        assert agent.groups[0].step is None  # acted at once, no critic round awaited
    step(FREE_RUN_LEAD + 1)
    waiting = agent.groups[0].step
    assert waiting is not None and waiting[0] == FREE_RUN_LEAD + 1  # waits: the critic is too far behind
    agent.handle(CriticProgress(transitions=1, updates=0, gradients=0, **head(1, "critic")))
    agent.advance()
    assert agent.groups[0].step is None and agent.counters["critic_timeouts"] == 0


def test_critic_progress_heard_before_the_first_observation_is_no_refusal() -> None:
    """A restarted agent hears the critic's (resent) progress before it has observed a step: not hostile."""
    agent = make_agent()
    agent.handle(CriticProgress(transitions=999, updates=0, gradients=0, **head(1001, "critic")))
    assert agent.bad.total == 0 and agent.groups[0].progress_step < 0


def test_an_agent_catching_up_does_not_wait_for_messages_a_later_one_overtook() -> None:
    """Back from a pause, an agent's backlog of steps may miss the peer's messages its transport lost; once a
    later message of that peer has come (Zenoh keeps order per key), the earlier ones never will: it steps on
    zeros at once (counted, marked unheard), not after message_s per step. Without a later one it still waits."""
    agent = make_agent()
    feed_step(agent, 0, start=True)
    for step in (1, 2, 3):
        agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(step, "sim")))
        agent.handle(outcome(step))
    agent.handle(AgentMessage(message=np.zeros(4, np.float32), **head(9, "uav2")))
    start = time.monotonic()
    for step in (1, 2, 3):
        agent.advance()
        agent.handle(CriticProgress(transitions=step, updates=0, gradients=0, **head(step, "critic")))
        agent.advance()
    assert agent.assembler.last_popped == 3 and agent.counters["message_timeouts"] == 3
    assert time.monotonic() - start < agent.timeouts.message_s  # no wait for any of the three
    waiting = make_agent()
    feed_step(waiting, 0, start=True)
    waiting.handle(StateMessage(vector=np.zeros(36, np.float32), **head(1, "sim")))
    waiting.handle(outcome(1))
    waiting.advance()
    assert waiting.groups[0].step is not None and waiting.counters["message_timeouts"] == 0  # still waiting
