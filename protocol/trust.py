"""What a node believes of a message that decoded cleanly (pure: no bus, no learner).

The codec (``protocol.codec``) refuses what is malformed; these rules refuse what is
well-formed but cannot be true in this run. Every node applies them and counts each
refusal by its reason (``BadInputLog``, kept here so that the protocol machines load no Zenoh), and leaves its
state as it was.

- **Identity comes from the key**, never from a field the sender writes: a message on
  ``l2c/<run>/agent/uav1/...`` is uav1's (``key_sender``), and one whose ``sender``
  field says otherwise is refused. In open mode any session can publish on any key;
  under ``l2c up --secure`` the access-control config lets only uav1's certificate
  publish on uav1's keys, so the key is then the proof.
- **One episode epoch** (``EpochGate``): the simulator stamps every message of one
  lifetime with an epoch (its start time in nanoseconds) and every role copies it into
  what it sends. A message of an older epoch is a replayed capture and is refused; only a
  newer epoch (a restarted simulator) takes the restart path.
- **Step ids within a window** of the node's current step (``in_window``); what a node
  keeps for later (steps being assembled, early commands, peer messages, waiting batch
  requests) is bounded and evicts the furthest future first, never the live step
  (``protocol.lockstep.StepAssembler``).
- **Shapes** of every batch slice, reply and gradient checked against the run's layout
  (``batch_request_problem``, ``reply_problem``).
- **Gradients finite and bounded** (``gradient_problem``): refused beyond a configured norm.
- **Traffic reports only about the sender's own topics** (``traffic_problem``): a role cannot
  inflate or hide another role's bytes.

Every check runs on decoded values: update traffic that travelled as float16 is float32 by then
(``protocol.codec``), so shapes, finiteness and norms are those the learner will use.

A copy of a message a node already holds or handled lately is not hostile: the resynchronisation
of ``protocol.faults`` sends things again on purpose (the simulator republishes the step it waits
on, agents resend their observations, replies and messages). ``repeats`` tells such a copy (the
same bytes on the wire) from a second, different message for the same slot, which is refused.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from protocol.codec import encode
from protocol.keys import PREFIX, Role, parse_data_key

# The name its refusal warnings have always carried (the log line of a refusal is unchanged since it moved here).
log = logging.getLogger("protocol.bus")

STEP_WINDOW = 256
"""How far ahead of a node's current step a step id may be (the simulator, waiting for
commands with a timeout, may run a few steps ahead of a slow role; never millions)."""

MAX_PENDING_STEPS = 64
"""Steps a node assembles at once; beyond it the furthest future step is dropped."""

MAX_WAITING_REQUESTS = 16
"""Batch requests an agent holds while it waits for earlier Q-gradients."""

ACTION_BOUND = 1.0 + 1e-4
"""Actions, commands and messages are tanh outputs in [-1, 1] (plus float noise)."""

SENDER_OF_ROLE = {Role.SIM: "sim", Role.CRITIC: "critic", Role.SUPERVISOR: "supervisor"}
"""The sender field of a role's messages; an agent's is its own id."""


def key_sender(key: str) -> str | None:
    """The role instance a data key belongs to (what its messages' ``sender`` must be), or None."""
    parsed = parse_data_key(key)
    if parsed is None:
        return None
    role = parsed.stream.role
    return parsed.entity_id if role is Role.AGENT else SENDER_OF_ROLE[role]


def sender_problem(key: str, sender: str) -> str | None:
    """``sender_mismatch`` when the message's own sender field is not the key's owner."""
    owner = key_sender(key)
    if owner is not None and sender != owner:
        return "sender_mismatch"
    return None


def traffic_problem(run: str, sender: str, sent: dict[str, tuple[int, int]]) -> Refusal | None:
    """A traffic report (``TrafficMessage.sent``) may name only data keys of ``run`` that ``sender`` owns."""
    for topic in sent:
        owner = key_sender(f"{PREFIX}/{run}/{topic}")
        if owner is None:
            return Refusal("traffic_unknown_topic", f"{topic!r} is no data key of this run")
        if owner != sender:
            return Refusal("traffic_foreign_topic", f"{sender!r} reported {topic!r}, which is {owner!r}'s")
    return None


def in_window(step: int, current: int, window: int = STEP_WINDOW, behind: int | None = None) -> bool:
    """``step`` is at most ``window`` ahead of ``current`` (and at most ``behind`` before it, if given)."""
    if step > current + window:
        return False
    return behind is None or step >= current - behind


class EpochGate:
    """The run's current episode epoch, as one node knows it.

    ``check(epoch)``: ``"same"`` (accept), ``"new"`` (a restarted simulator: the caller takes
    the restart path, then ``adopt``s it) or ``"old"`` (a replay of an older lifetime: refuse).
    Until the first epoch is known, any epoch is adopted."""

    def __init__(self, epoch: int | None = None) -> None:
        self.epoch = epoch

    def check(self, epoch: int) -> str:
        if self.epoch is None or epoch == self.epoch:
            return "same"
        return "new" if epoch > self.epoch else "old"

    def adopt(self, epoch: int) -> None:
        if self.epoch is None or epoch > self.epoch:
            self.epoch = epoch


def repeats(held: object | None, message: object) -> bool:
    """``message`` is a copy of ``held`` (both decoded wire messages): sent again, not a forgery."""
    return held is not None and encode(held) == encode(message)


@dataclass(frozen=True)
class Refusal:
    """Why a message was refused: a counter name and a line for the log."""

    reason: str
    detail: str


class BadInputLog:
    """Counts refused messages per kind and logs the first of each kind only."""

    def __init__(self, node: str) -> None:
        self.node = node
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def refuse(self, key: str, reason: str, detail: str) -> None:
        with self._lock:
            self.counts[reason] += 1
            first = self.counts[reason] == 1
        if first:
            log.warning("%s: dropped a message on %s (%s: %s); counting further ones silently",
                        self.node, key, reason, detail)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def batch_request_problem(steps: np.ndarray, next_steps: np.ndarray, observations: np.ndarray,
                          next_observations: np.ndarray, obs_dim: int) -> Refusal | None:
    """A batch request an agent can answer: as many next steps as steps, and slices that are
    either empty (look them up by step id) or exactly (M, obs_dim)."""
    m = len(steps)
    if len(next_steps) != m:
        return Refusal("batch_bad_shape", f"{m} steps but {len(next_steps)} next steps")
    for name, part in (("observations", observations), ("next_observations", next_observations)):
        if part.shape[0] not in (0, m) or part.shape[1] != obs_dim:
            return Refusal("batch_bad_shape", f"{name} {part.shape}, expected ({m}, {obs_dim}) or (0, {obs_dim})")
    if (observations.shape[0] == 0) != (next_observations.shape[0] == 0):
        return Refusal("batch_bad_shape", "only one of observations / next_observations sent")
    if (steps < 0).any() or (next_steps < 0).any():
        return Refusal("batch_bad_step", "negative step id")
    return None


def gradient_problem(dq_da: np.ndarray, rows: int, width: int, max_norm: float) -> Refusal | None:
    """A Q-gradient for a batch of ``rows`` samples and an action of ``width``: right shape,
    finite, and no sample's gradient longer than ``max_norm``."""
    if dq_da.shape != (rows, width):
        return Refusal("gradient_bad_shape", f"shape {dq_da.shape}, expected ({rows}, {width})")
    if not np.isfinite(dq_da).all():
        return Refusal("gradient_not_finite", "NaN or Inf")
    if rows and width:
        norm = float(np.sqrt((dq_da.astype(np.float64) ** 2).sum(axis=1)).max())
        if norm > max_norm:
            return Refusal("gradient_too_large", f"per-sample norm {norm:.3g} > {max_norm:.3g}")
    return None


def weights_problem(weights: np.ndarray, size: int) -> Refusal | None:
    """An actor's flat weights for an actor of ``size`` floats: the right length (the codec has refused any that
    are not finite; what values an actor can have, ``AgentLearner.load_actor_weights`` checks)."""
    if weights.shape != (size,):
        return Refusal("weights_bad_size", f"shape {weights.shape}, expected ({size},)")
    return None


def actions_problem(name: str, actions: np.ndarray, rows: int, width: int) -> Refusal | None:
    """Actions an actor could have produced: shape (rows, width), inside [-1, 1]."""
    if actions.shape != (rows, width):
        return Refusal("reply_bad_shape", f"{name} {actions.shape}, expected ({rows}, {width})")
    if actions.size and float(np.abs(actions).max()) > ACTION_BOUND:
        return Refusal("reply_out_of_range", f"{name} outside [-1, 1]")
    return None
