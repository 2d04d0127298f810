"""The roles' protocol state machines and the pieces both share, with no bus: a message in, what to send out.

``protocol.follower`` (a group's simulator lifetime), ``protocol.outbox`` (the dispatch table and the records
handed to the node), ``common.checkpoint.CheckpointFile`` (one refusal rule for both roles), then the agent's and
the critic's machines driven through a step each, and the simulator's through its lockstep: a step out, its commands
in, the republishing while it waits, the counted fallback, and the counters file that carries its ids across restarts.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from test_trust import (
    EPOCH,
    RUN,
    UAV1_COMMANDS,
    command,
    critic_step,
    head,
    make_agent,
    make_critic_node,
    make_sim,
    outcome,
    sim_step,
)

from common.checkpoint import CheckpointError, CheckpointFile
from protocol import keys
from protocol.follower import Lifetime, SimulatorLine
from protocol.lockstep import StepAssembler
from protocol.outbox import ProtocolState, PublishMetrics, Send
from protocol.schemas import (
    AgentMessage,
    CommandMessage,
    CriticProgress,
    ImageMessage,
    ObservationMessage,
    OutcomeMessage,
    StateMessage,
)
from protocol.trust import BadInputLog, EpochGate, Refusal


def test_a_line_refuses_an_older_lifetime_follows_a_newer_one_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    line = SimulatorLine(1, StepAssembler(["outcome"], anchor=40), EpochGate(EPOCH))
    assert line.take("outcome", outcome(41)) is None and line.assembler.pop()[0] == 41
    old = line.follow(outcome(3, epoch=EPOCH - 1), logging.getLogger("l2c.test"), "uav1")
    assert old == Refusal("old_epoch", f"epoch {EPOCH - 1} < {EPOCH}")
    bad = Refusal("state_bad_shape", "(3,)")
    assert line.follow(outcome(42), logging.getLogger("l2c.test"), "uav1", bad) is bad  # the role's own check
    assert line.follow(outcome(42), logging.getLogger("l2c.test"), "uav1") is Lifetime.SAME
    with caplog.at_level(logging.WARNING, "l2c.test"):
        assert line.follow(outcome(0, epoch=EPOCH + 1), logging.getLogger("l2c.test"), "uav1") is Lifetime.RESTARTED
    assert caplog.messages == [f"uav1: simulator of group 1 restarted (epoch {EPOCH + 1}, step ids from 0)"]
    assert (line.epochs.epoch, line.restarts, line.assembler.last_popped) == (EPOCH + 1, 1, -1)
    assert line.take("outcome", outcome(0, epoch=EPOCH + 1)) is None  # step ids start again
    assert line.take("outcome", outcome(0, epoch=EPOCH + 1)) == Refusal("duplicate_part", "step 0")
    assert line.other_epoch(outcome(0)) == Refusal("other_epoch", f"epoch {EPOCH}, following {EPOCH + 1}")


def test_a_state_machine_dispatches_by_type_and_hands_over_what_it_sent_once() -> None:
    state = ProtocolState(RUN, BadInputLog("test"))
    heard: list[tuple[object, int]] = []
    state.on(StateMessage, lambda message, group: heard.append((message, group)))
    message = StateMessage(vector=np.zeros(3, np.float32), **head(4, "sim"))
    assert state.handle(message, 2) == [] and heard == [(message, 2)]
    assert state.handle(outcome(4)) == [] and state.bad.total == 0  # a type it has no handler for: nothing
    state.send(keys.COMMAND, "uav1", message, group=1)
    state.publish_metrics(4, 0, {"a": 1.0})
    assert state.take() == [Send(keys.COMMAND, "uav1", message, 1), PublishMetrics(4, 0, {"a": 1.0})]
    assert state.take() == []
    assert Send(keys.COMMAND, "uav1", message, 1).topic == f"{keys.COMMAND.name}/uav1/g1"
    assert state.refuse(message, None) is False and state.refuse("batch_reply", "duplicate_reply") is True
    assert state.bad.counts == {"duplicate_reply": 1}


def test_a_refused_checkpoint_file_is_never_written_over(tmp_path: Path) -> None:
    path = tmp_path / "role.pt"
    assert not CheckpointFile("").writable and CheckpointFile("").save({"a": 1}) is None
    assert CheckpointFile(path).load(lambda state: None) is None  # no file yet: nothing to resume
    assert CheckpointFile(path).save({"a": 1}) == path
    path.write_bytes(b"torn")
    torn = CheckpointFile(path)
    with pytest.raises(CheckpointError, match="role.pt cannot be read"):
        torn.load(lambda state: None)
    assert torn.refused and torn.save({"a": 2}) is None and path.read_bytes() == b"torn"
    CheckpointFile(path).save({"a": 1})
    wrong = CheckpointFile(path)
    with pytest.raises(CheckpointError, match="role.pt does not fit this run"):
        wrong.load(lambda state: state["missing"])
    assert wrong.refused
    with pytest.raises(CheckpointError), wrong.judging():  # what a role keeps beside it is judged the same way
        raise CheckpointError("replay folder")


def test_the_agent_machine_observes_waits_for_the_critic_then_acts() -> None:
    agent = make_agent().machine
    observed = agent.handle(StateMessage(vector=np.zeros(36, np.float32), **head(0, "sim"))) + agent.handle(
        outcome(0, start=True)) + agent.advance()
    assert [(s.topic, type(s.message)) for s in observed if isinstance(s, Send)] == [
        (f"{keys.OBSERVATION.name}/uav1", ObservationMessage)]
    assert agent.advance() == []  # lockstep: the critic has not reported step 0
    sent = agent.handle(CriticProgress(transitions=0, updates=0, gradients=0, **head(0, "critic"))) + agent.advance()
    assert [(s.topic, type(s.message), s.message.step) for s in sent if isinstance(s, Send)] == [
        (f"{keys.COMMAND.name}/uav1", CommandMessage, 0), (f"{keys.MESSAGE.name}/uav1", AgentMessage, 0)]
    assert agent.groups[0].step is None and agent.bad.total == 0


def test_the_critic_machine_stores_a_step_and_reports_its_progress() -> None:
    node = make_critic_node()
    critic_step(node, 0, start=True)
    critic_step(node, 1, reward=2.0)
    progress = node.published[f"{keys.CRITIC_PROGRESS.name}/main"]
    assert [(p.step, p.transitions, p.epoch) for p in progress] == [(0, 0, EPOCH), (1, 1, EPOCH)]
    assert node.transitions == 1 and float(node.replay.reward[: node.replay.filled].sum()) == 2.0
    assert node.machine.advance() == []  # nothing more to store or report


def test_the_simulator_machine_sends_a_step_and_takes_its_commands() -> None:
    sim = make_sim()
    sent = sim_step(sim, 0, start=True)
    assert [(s.topic, type(s.message)) for s in sent] == [
        (f"{keys.STATE.name}/uav1", StateMessage), (f"{keys.STATE.name}/uav2", StateMessage),
        (f"{keys.IMAGE.name}/uav2", ImageMessage), (f"{keys.OUTCOME.name}/{keys.ENV_ID}", OutcomeMessage)]
    heads = {(s.message.step, s.message.episode, s.message.epoch, s.message.sender) for s in sent}
    assert heads == {(0, 0, EPOCH, "sim")}
    assert sent[1].message.vector.shape == (0,)  # uav2 has no vector: an empty state still tells it the step
    assert sent[-1].message.episode_start and not sent[-1].message.commands_missing
    assert not sim.complete
    sim.on_command(UAV1_COMMANDS, command(0, value=3.0))
    assert sim.complete
    assert np.array_equal(sim.take_actions()["uav1"], np.ones(2))  # clipped to [-1, 1]
    sent = sim_step(sim, 1, reward=2.0)
    assert (sent[-1].message.reward, sent[-1].message.commands_missing) == (2.0, False)
    assert (sim.stats.missing_commands, sim.bad.total) == (0, 0)


def test_the_simulator_machine_refuses_past_commands_and_keeps_early_ones_for_their_step() -> None:
    sim = make_sim()
    sim_step(sim, 3, episode=1)
    sim.on_command(UAV1_COMMANDS, command(2, episode=1))  # its step is over
    sim.on_command(UAV1_COMMANDS, command(3, episode=0))  # this step id, but of another episode
    sim.on_command(UAV1_COMMANDS, command(4, value=0.5, episode=1))  # early: kept
    sim.on_command(UAV1_COMMANDS, command(4, value=0.5, episode=1))  # early, and one is held already
    sim.on_command(UAV1_COMMANDS, command(6, episode=1))  # beyond COMMAND_WINDOW
    assert dict(sim.stats.dropped_commands) == {"command_stale": 2, "command_future": 2}
    assert sim.early_steps == [("uav1", 4)] and not sim.complete
    sim.take_actions()
    sim_step(sim, 4, episode=1)
    assert sim.complete and np.array_equal(sim.actions["uav1"], np.full(2, 0.5)) and sim.early_steps == []


def test_the_simulator_machine_republishes_while_it_waits_and_counts_the_fallback(
        caplog: pytest.LogCaptureFixture) -> None:
    sim = make_sim(timeout_s=2.0)  # a resend every 0.5 s
    sent = sim_step(sim, 0, start=True)  # waiting since time 0
    assert sim.tick(0.4) == [] and sim.stats.resends == 0
    assert sim.tick(0.5) == sent and sim.stats.resends == 1  # the very messages again
    assert sim.tick(0.9) == [] and sim.resend_at == 1.0
    with caplog.at_level(logging.WARNING, "l2c.sim"):
        actions = sim.take_actions()  # the timeout was reached with no command from uav1
        assert np.array_equal(actions["uav1"], np.zeros(2)) and sim.stats.missing_commands == 1
        assert sim_step(sim, 1)[-1].message.commands_missing  # the outcome says the fallback was executed
        sim.take_actions()
        assert sim_step(sim, 2, episode=1, start=True)[-1].message.commands_missing is False
    assert sim.stats.missing_commands == 2
    assert caplog.messages == ["sim: no command from uav1 for step 0 within the timeout; "
                               "hovering (further misses are counted silently)"]
    metrics = sim.metrics(2, 1, elapsed_s=4.0)
    assert metrics == [PublishMetrics(2, 1, {
        "env/steps_per_s": 0.5, "env/episodes": 0, "env/success_rate": 0.0, "env/last_return": 0.0,
        "env/missing_commands": 2, "env/resends": 1, "env/dropped_commands": 0, "env/bad_inputs": 0})]


def test_the_simulators_counters_file_reserves_ids_ahead_so_a_restart_never_repeats_one(tmp_path: Path) -> None:
    from simulator.counters import STEP_IDS_RESERVED, StepCounters

    path = tmp_path / "sim" / "counters.json"
    assert StepCounters("").load() == (0, 0) and StepCounters(str(path)).load() == (0, 0)
    counters = StepCounters(str(path))
    counters.reserve(0, 0)
    assert path.exists() and StepCounters(str(path)).load() == (STEP_IDS_RESERVED, 1)
    path.unlink()
    counters.reserve(STEP_IDS_RESERVED - 1, 0)  # covered already: no rewrite
    assert not path.exists()
    counters.reserve(STEP_IDS_RESERVED - 1, 1)  # a new episode is written at once
    assert StepCounters(str(path)).load() == (2 * STEP_IDS_RESERVED - 1, 2)
    path.write_text("{torn")
    with pytest.raises(SystemExit, match="cannot read the counters file"):
        StepCounters(str(path)).load()
