"""The fault rules every node follows (protocol.faults): one timeout, gradient counts, strict continuity."""

from __future__ import annotations

import pytest

from protocol.faults import GradientCount, Timeouts, transition_continues


def test_every_wait_derives_from_one_timeout_and_nests_inside_the_simulators() -> None:
    t = Timeouts(30.0)
    assert t.command_s == 30.0
    # An agent waits for a message, then for the critic (whose rounds wait for replies): all within the sim's wait.
    assert t.message_s + t.critic_s < t.command_s and t.reply_s < t.critic_s
    assert t.resend_s < t.message_s and Timeouts(2.0).resend_s == 0.5 and Timeouts(600).resend_s == 5.0
    with pytest.raises(ValueError, match="timeout_s"):
        Timeouts(0)


def test_gradient_count_adopts_the_critics_count_after_a_loss_or_a_restart() -> None:
    count = GradientCount()
    assert not count.ready(1)
    count.on_count(5)  # first contact: adopted
    assert count.applied == 5 and count.ready(5) and not count.ready(6)
    count.on_gradient()
    assert count.ready(6)
    count.give_up(8)  # two gradients never came
    assert (count.applied, count.lost) == (8, 2)
    count.on_request(3)  # the critic restarted from an older checkpoint: its count wins
    assert (count.applied, count.resyncs) == (3, 1)
    count.give_up(2)  # never backwards
    assert count.applied == 3


def test_a_transition_is_stored_only_when_it_happened_as_reported() -> None:
    base = dict(episode_start=False, open_episode=True, step=8, previous_step=7, episode=2, previous_episode=2,
                actions_complete=True, commands_executed=True)
    assert transition_continues(**base)
    for change in (dict(episode_start=True), dict(open_episode=False), dict(previous_step=6),
                   dict(previous_step=None), dict(previous_step=8), dict(episode=3), dict(actions_complete=False),
                   dict(commands_executed=False)):
        assert not transition_continues(**{**base, **change}), change


def test_the_supervisor_counts_a_republished_step_once(tmp_path) -> None:
    from deploy.up_command import RunWatcher
    from protocol.schemas import OutcomeMessage

    def outcome(step: int, episode: int = 0, start: bool = False, end: bool = False) -> OutcomeMessage:
        return OutcomeMessage(run="r", sender="sim", episode=episode, step=step, episode_start=start, reward=1.0,
                              terminated=end, truncated=False, distance=1.0, success=end, collision=None,
                              reason="success" if end else None)

    watcher = RunWatcher(tmp_path)
    for message in (outcome(0, start=True), outcome(0, start=True), outcome(1), outcome(1), outcome(2, end=True),
                    outcome(2, end=True), outcome(3, 1, start=True), outcome(4, 1)):
        watcher.on_outcome(message)
    assert (watcher.env_steps, watcher.episodes) == (3, 1)
    watcher.on_outcome(outcome(0, 0, start=True))  # a simulator restarted without its counters file
    watcher.on_outcome(outcome(1, 0))
    assert watcher.env_steps == 4
    watcher.close()
