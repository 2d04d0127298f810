"""Waiting on peers and resynchronising after a fault: the rules every node follows (pure, no bus).

A message can be lost (a peer restarted, a paused peer's transport was closed), so no
node waits on one for ever. Every wait derives from one setting, ``Timeouts.peer_s``:
the simulator waits longest (its fallback then makes the step happen anyway), the
waits that nest inside it are shorter, and every ``resend_s`` a waiting node sends
again what its peers may have missed, so that one lost message costs about
``resend_s``, not a timeout:

- the simulator republishes the step it is waiting on; an agent that hears a step
  again resends its recent commands and messages (and its observation, while it
  waits for the critic);
- the critic resends a batch request to the agents that have not replied, and
  republishes its last progress while it waits for the next step;
- an agent answers a request it has answered before from its cache, and adopts the
  critic's Q-gradient count when a gradient it waits for does not come
  (``GradientCount``);
- a peer's message that a later one from the same peer has overtaken is lost, and
  waited for no longer (``peer_message_lost``).

What cannot be recovered is marked, never stored as if it happened
(``transition_continues``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

FREE_RUN_LEAD = 32
"""Free-running (no lockstep), an agent still waits while the critic's last stored step is more than this
many steps behind its own: a critic slower than the simulator, or one restarting behind a backlog, would
otherwise fall out of its step window (``protocol.trust.STEP_WINDOW``) and its bounded pending steps,
refuse every later step as too far ahead, and never store again."""

RECONNECT_RETRY_MS = {"period_init_ms": 100, "period_max_ms": 1_000, "period_increase_factor": 2}
"""How often a session retries a connect endpoint that is gone (Zenoh's ``connect/retry``): every role connects to
the simulator's hub, so a restarted simulator is only heard again once each role retries. Zenoh's own back-off
(1 s growing to 4 s) added 1.5-3 s to a simulator's restart (``bench/faults.py``); on loopback a retry costs
nothing."""

PROGRESS_BATCH_STEPS = 8
"""Free-running, the critic reports its progress after this many stored steps (well below ``FREE_RUN_LEAD``),
or once it has caught up with its inbox and ``PROGRESS_BATCH_S`` has passed since its last report: one
message per burst instead of one per step, and never a step reported before it is journaled."""
PROGRESS_BATCH_S = 0.002


@dataclass(frozen=True)
class Timeouts:
    """Every wait on a peer, derived from one setting (``peer_s``)."""

    peer_s: float = 30.0

    def __post_init__(self) -> None:
        if not self.peer_s > 0:
            raise ValueError(f"timeout_s={self.peer_s!r} must be > 0")

    @property
    def command_s(self) -> float:
        """The simulator's wait for a step's commands before the fallback (hover, marked in the outcome)."""
        return self.peer_s

    @property
    def critic_s(self) -> float:
        """An agent's wait (lockstep) for the critic's progress before it acts anyway."""
        return self.peer_s / 2

    @property
    def message_s(self) -> float:
        """An agent's wait for a peer's message before it observes without it (zeros, marked unheard)."""
        return self.peer_s / 4

    @property
    def reply_s(self) -> float:
        """The critic's wait for batch replies before it abandons the round."""
        return self.peer_s / 4

    @property
    def resend_s(self) -> float:
        """How often a waiting node sends again what its peers may have missed."""
        return min(5.0, max(0.5, self.peer_s / 20))


class GradientCount:
    """Q-gradients an agent has applied, kept in step with the critic's count (``gradients_before``).

    Zenoh keeps order per key only, so a batch request may overtake the Q-gradient sent
    before it: the agent answers a request only once it has applied every gradient sent
    before the request. A lost gradient would stall that rule for ever, so the agent gives
    up on it after a while (``give_up``); a critic that restarted from an older checkpoint
    counts lower, and its count is adopted at once. So whatever was lost (a flood that fills
    the inbox can drop dozens of gradients) or forged, the count is the critic's again within
    a resend interval: no count is ever refused for being too far ahead, which would stall
    every later request for good.
    """

    def __init__(self) -> None:
        self.applied: int | None = None
        """None until the first contact with the critic (then its count is adopted)."""
        self.lost = 0
        """Gradients given up on (lost in transit)."""
        self.resyncs = 0
        """Times the critic's count was adopted after a restart of either side."""

    def on_count(self, critic_count: int) -> None:
        """The critic's count from its progress or a request: adopted on first contact."""
        if self.applied is None:
            self.applied = critic_count

    def on_request(self, gradients_before: int) -> None:
        """A batch request. The critic never asks with fewer gradients than this agent has applied,
        unless it restarted from a checkpoint: then its count is adopted."""
        self.on_count(gradients_before)
        if gradients_before < self.applied:
            self.applied = gradients_before
            self.resyncs += 1

    def ready(self, gradients_before: int) -> bool:
        return gradients_before <= (self.applied or 0)

    def on_gradient(self) -> None:
        """A gradient arrived (applied, or for a batch this agent no longer knows: the critic counted it)."""
        if self.applied is not None:
            self.applied += 1

    def on_numbered(self, number: int) -> None:
        """What the critic counts arrived with its own number (actor weights carry theirs): adopted, and what was
        numbered before it and never came is counted lost."""
        if self.applied is not None and number - 1 > self.applied:
            self.lost += number - 1 - self.applied
        if self.applied is None or number > self.applied:
            self.applied = number

    def give_up(self, critic_count: int) -> None:
        """The gradients up to ``critic_count`` did not come within the resend interval: count them lost."""
        applied = self.applied or 0
        if critic_count > applied:
            self.lost += critic_count - applied
            self.applied = critic_count


def peer_message_lost(step: int, heard_steps: Iterable[int]) -> bool:
    """Whether a peer's message of ``step``, not heard, will never come: one of a later step from the same peer has
    been heard. Zenoh keeps order per key, so the earlier one was lost on the way (the transport of a paused peer
    closes after its lease with what was sent to it) or refused, and a resend brings only a peer's latest
    messages. An agent waits no longer for it than for one ``Timeouts.message_s`` has given up (zeros, marked
    unheard): back from a pause, it catches up with its backlog of steps at once, not ``message_s`` per step."""
    return any(heard > step for heard in heard_steps)


def transition_continues(*, episode_start: bool, open_episode: bool, step: int, previous_step: int | None,
                         episode: int, previous_episode: int | None, actions_complete: bool,
                         commands_executed: bool) -> bool:
    """Whether the critic may store the transition (o_{t-1}, a_{t-1}, r_t, o_t) into step ``step``.

    Only when it happened exactly as reported: the same episode, the step right after the
    previous one stored (nothing missed in between: no stitching over a gap), every agent's
    action known, and every command of step t-1 executed by the simulator (not replaced by
    its fallback). Otherwise o_t starts a fresh segment of the replay.
    """
    return (not episode_start and open_episode and previous_step is not None and step == previous_step + 1
            and episode == previous_episode and actions_complete and commands_executed)
