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
- **Metrics only under the sender's own names** (``metrics_problem``): ``agent/<id>/...`` for an agent,
  ``critic/...`` and ``train/...`` for the critic, ``env/...`` for the simulator; a role cannot write
  another's figures into ``metrics.csv`` or the live status.
- **Values inside their bounds**: a peer's message inside the action bound (``bounded_problem``), and an
  observation the critic stores storable as it is (``stored_problem``): finite in the dtype of the column that
  keeps it (a finite float32 1e30 is inf in float16), its image features and received messages (tanh outputs)
  inside [-1, 1] and its state inside ``STATE_BOUND``. A key the protocol cannot parse (a wildcard in a
  published key) names no owner and is refused before any of these (``protocol.bus.accept_sample``).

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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from protocol.codec import encode
from protocol.errors import RefusalKind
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
        return RefusalKind.SENDER_MISMATCH.value
    return None


METRIC_NAMES_OF_ROLE = {Role.SIM: ("env/",), Role.CRITIC: ("critic/", "train/")}
"""The prefixes of the figures a role publishes (an agent's are ``agent/<its id>/``)."""


def metric_names_of(key: str) -> tuple[str, ...]:
    """The name prefixes a metrics message on ``key`` may use (none for a key that is no data key)."""
    parsed = parse_data_key(key)
    if parsed is None:
        return ()
    role = parsed.stream.role
    return (f"agent/{parsed.entity_id}/",) if role is Role.AGENT else METRIC_NAMES_OF_ROLE.get(role, ())


def metrics_problem(key: str, names: Iterable[str]) -> Refusal | None:
    """A metrics message on ``key`` may name only its owner's figures (``metric_names_of``)."""
    own = metric_names_of(key)
    for name in names:
        if not name.startswith(own) or not own:
            return Refusal(RefusalKind.METRICS_FOREIGN_NAME.value,
                           f"{key_sender(key)!r} wrote {name!r}, outside its names {list(own)}")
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


def weights_problem(count: int, size: int) -> Refusal | None:
    """A sending of ``count`` weights for an actor of ``size`` floats: the right length, checked before its payload
    is decoded (which inflates it to exactly ``count`` values; whether they are finite and values an actor can have,
    ``AgentLearner.load_actor_weights`` checks)."""
    if count != size:
        return Refusal("weights_bad_size", f"{count} values, expected {size}")
    return None


def bounded_problem(name: str, values: np.ndarray, reason: str, bound: float = ACTION_BOUND) -> Refusal | None:
    """``values`` inside [-bound, bound] (NaN and Inf are outside); else a ``reason`` refusal."""
    if values.size and not (np.abs(values) <= bound).all():
        return Refusal(reason, f"{name} outside [-{bound:g}, {bound:g}] (max |x| {float(np.abs(values).max()):.3g})")
    return None


STATE_BOUND = 1e6
"""What an entry of the vector (state) part of an observation may be at most in size: an env state (metres, m/s,
radians) is never near it, and under it the critic's float32 running mean and variance cannot overflow."""

StoredPart = tuple[int, str, float]
"""One part of an observation as a store keeps it: (size, dtype of its column, bound on its entries' size)."""


def stored_parts(obs_parts: Sequence[int], segments: Sequence[tuple[int, str]]) -> list[StoredPart]:
    """How a store keeps an observation of parts ``obs_parts`` (``AgentLayout.obs_parts``: vector, image features,
    received messages, their ages) in its ``segments`` (``AgentLayout.segments``: one column per part that is not
    empty): the vector within ``STATE_BOUND``, the image features and messages (tanh outputs) and the ages (in
    [0, 1]) within [-1, 1]. Segments laid out otherwise are bounded by finiteness in their dtype alone."""
    sizes = [d for d in obs_parts if d > 0]
    if [d for d, _ in segments] != sizes:
        return [(int(d), str(t), float("inf")) for d, t in segments]
    bounds = [b for d, b in zip(obs_parts, (STATE_BOUND, ACTION_BOUND, ACTION_BOUND, ACTION_BOUND)[:len(obs_parts)],
                                strict=True) if d > 0]
    return [(int(d), str(t), b) for (d, t), b in zip(segments, bounds, strict=True)]


def stored_problem(observation: np.ndarray, parts: Sequence[StoredPart]) -> Refusal | None:
    """An observation the critic can store as it is: each part within its bound and finite once cast to the dtype
    of its column (a finite float32 1e30 is inf in float16). ``parts`` must cover the observation."""
    start = 0
    for size, dtype, bound in parts:
        part = observation[start:start + size]
        where = f"entries {start}..{start + size - 1}"
        if bound < float("inf") and (problem := bounded_problem(
                where, part, RefusalKind.OBSERVATION_OUT_OF_RANGE.value, bound)) is not None:
            return problem
        with np.errstate(over="ignore", invalid="ignore"):
            finite = np.isfinite(part.astype(dtype, copy=False)).all()
        if not finite:
            return Refusal(RefusalKind.OBSERVATION_NOT_STORABLE.value, f"{where} are not finite as {dtype}")
        start += size
    return None


def actions_problem(name: str, actions: np.ndarray, rows: int, width: int) -> Refusal | None:
    """Actions an actor could have produced: shape (rows, width), inside [-1, 1]."""
    if actions.shape != (rows, width):
        return Refusal("reply_bad_shape", f"{name} {actions.shape}, expected ({rows}, {width})")
    if actions.size and float(np.abs(actions).max()) > ACTION_BOUND:
        return Refusal("reply_out_of_range", f"{name} outside [-1, 1]")
    return None
