"""Typed, versioned messages: one dataclass per stream, with the rules its fields obey.

Every message carries the same header (run id, sender, episode id, step id, epoch);
the codec adds the schema version and the message type's ``CODE`` on the wire, and sends the
fields by position in the order declared here (``WireMessage.rules``): reordering, adding or
removing a field changes the wire and needs a new ``SCHEMA_VERSION``. Field rules
(`IntField`, `ArrayField`, ...) are declared once here and enforced by the codec
on every decode, so a node never sees an out-of-spec value.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

SCHEMA_VERSION = 10
"""Bumped on any change to a schema below or to the wire layout; decoders refuse other versions (3: the header's
``epoch``; the ``commands_missing`` / ``heard_all`` marks of outcomes / observations. 4: update traffic may travel as
float16 and step ids as int32; the typed ``TrafficMessage`` replaces byte counts in metric names. 5: ``ActorWeights``.
6: the compact envelope: a positional msgpack array with the type as a small int (``CODE``) and arrays as
``[dtype code, *shape, bytes]`` instead of a map with string keys, float32 arrays with a float16-exact tail sent
half-size; ``protocol.codec``). 7: the simulator's link (``SpacesMessage.message_loss`` / ``message_outage`` /
``episode_steps`` / ``seed``) and the message ages of a layout (``AgentSpecMessage.age_dim``). 8: ``ActorWeights`` as a
compressed delta against the sending the agent holds (``protocol.weights_delta``), and ``WeightsWanted``, an agent's
request for a whole sending. 9: ``AgentSpecMessage.message_hold``."""

NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
"""Run ids, sender ids and agent ids: safe as Zenoh key chunks and in file names."""

METRIC_NAME = re.compile(r"^[A-Za-z0-9_./-]{1,64}$")
"""Metric names may have ``/`` (``critic/loss``): they are map keys, never key chunks."""

TOPIC_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}/[A-Za-z0-9_.-]{1,64}/[A-Za-z0-9_.-]{1,64}(/g[0-9]{1,4})?$")
"""A data key without its ``l2c/<run>/`` prefix, ``<role>/<id>/<stream>`` and a rollout group's ``/g<k>`` (a traffic
report's map keys)."""

MAX_BATCH = 4096
"""Largest mini-batch a batch request, reply or Q-gradient may carry."""

MAX_VECTOR = 65536
"""Largest abstract observation (floats) per agent."""

MAX_TEAM = 1024
"""Largest team a per-agent field may list."""


# --- field rules ---------------------------------------------------------------------------


@dataclass(frozen=True)
class IntField:
    low: int = 0
    high: int = 2**62


@dataclass(frozen=True)
class FloatField:
    """A finite float (NaN and Inf are refused)."""


@dataclass(frozen=True)
class BoolField:
    pass


@dataclass(frozen=True)
class StrField:
    optional: bool = False
    max_len: int = 64
    pattern: re.Pattern[str] | None = None


@dataclass(frozen=True)
class ArrayField:
    """An ndarray: allowed dtypes, exact rank, a cap per dimension, a cap in bytes."""

    dtypes: tuple[str, ...]
    """Dtypes accepted on the wire."""
    ndim: int
    max_dims: tuple[int, ...]
    max_bytes: int = 16 * 2**20
    decoded_dtype: str | None = None
    """The dtype the decoder hands out whatever the wire dtype (``float32`` for update traffic that may
    travel as float16): no receiver ever computes on the compact wire form."""
    optional: bool = False
    """None is allowed too (one byte on the wire)."""


@dataclass(frozen=True)
class MetricsField:
    """A small map of metric name -> finite float (names follow NAME_PATTERN)."""

    max_entries: int = 48


@dataclass(frozen=True)
class TrafficField:
    """A map of topic (``TOPIC_NAME``) -> (bytes, messages), both non-negative ints."""

    max_entries: int = 64


FieldRule = IntField | FloatField | BoolField | StrField | ArrayField | MetricsField | TrafficField


def rule(spec: FieldRule, **kwargs: Any) -> Any:
    """A dataclass field that carries its wire rule in its metadata."""
    return field(metadata={"rule": spec}, **kwargs)


# --- messages ---------------------------------------------------------------------------


@dataclass(eq=False)
class WireMessage:
    """The header every message carries."""

    TYPE: ClassVar[str] = ""
    """The type's name (logs, errors, ``MESSAGE_TYPES``)."""
    CODE: ClassVar[int] = -1
    """The type on the wire (``MESSAGE_CODES``): fixed for good, a new type takes a new code."""

    run: str = rule(StrField(pattern=NAME_PATTERN))
    """Run id: messages of another run are never mixed in."""
    sender: str = rule(StrField(pattern=NAME_PATTERN))
    """Role instance that sent it, e.g. ``sim``, ``uav1``, ``critic``."""
    episode: int = rule(IntField())
    """Episode id, counted from 0 by the simulator."""
    step: int = rule(IntField())
    """Step id within the run (lockstep counter), counted from 0."""
    epoch: int = rule(IntField(), default=0, kw_only=True)
    """The simulator's lifetime this message belongs to (its start time in ns; every role copies the
    epoch it follows): captures of an older epoch are replays and are refused (``protocol.trust``)."""

    @classmethod
    def rules(cls) -> dict[str, FieldRule]:
        """Field name -> its wire rule (made once per class: every decode asks for them)."""
        cached = cls.__dict__.get("_rules")
        if cached is None:
            cached = {f.name: f.metadata["rule"] for f in dataclasses.fields(cls)}
            cls._rules = cached  # type: ignore[attr-defined]
        return cached

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if isinstance(mine, np.ndarray):
                same = (
                    isinstance(theirs, np.ndarray)
                    and mine.dtype == theirs.dtype
                    and mine.shape == theirs.shape
                    and np.array_equal(mine, theirs)
                )
            else:
                same = mine == theirs
            if not same:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _vector(max_len: int, dtypes: tuple[str, ...] = ("float32",)) -> ArrayField:
    return ArrayField(dtypes=dtypes, ndim=1, max_dims=(max_len,))


def _update_matrix(max_rows: int, max_cols: int) -> ArrayField:
    """Update traffic (batch slices, replies, Q-gradients): float32, or float16 when the run's
    ``update_wire_dtype`` says so (``protocol.codec.wire_floats``); always decoded as float32."""
    return ArrayField(dtypes=("float32", "float16"), ndim=2, max_dims=(max_rows, max_cols), decoded_dtype="float32")


def _step_ids() -> ArrayField:
    """Step ids of a batch: int32 on the wire while they fit (``protocol.codec.wire_ids``), decoded as int64."""
    return ArrayField(dtypes=("int64", "int32"), ndim=1, max_dims=(MAX_BATCH,), decoded_dtype="int64")


@dataclass(eq=False)
class StateMessage(WireMessage):
    """Onboard link, simulator -> agent: the vehicle's rigid-body state this step."""

    TYPE: ClassVar[str] = "state"
    CODE: ClassVar[int] = 0
    vector: np.ndarray = rule(_vector(1024))
    """State vector (UAV: position, velocity, roll-pitch-yaw, angular rates)."""


@dataclass(eq=False)
class ImageMessage(WireMessage):
    """Onboard link, simulator -> agent: a camera image, channels first."""

    TYPE: ClassVar[str] = "image"
    CODE: ClassVar[int] = 1
    image: np.ndarray = rule(ArrayField(dtypes=("uint8",), ndim=3, max_dims=(16, 2048, 2048)))
    """uint8 image (C, H, W): stacked grayscale frames or colour channels."""


@dataclass(eq=False)
class OutcomeMessage(WireMessage):
    """Network, simulator -> critic and agents: team reward, episode end and info."""

    TYPE: ClassVar[str] = "outcome"
    CODE: ClassVar[int] = 2
    episode_start: bool = rule(BoolField())
    """This step is the first observation of an episode (right after a reset; reward 0)."""
    reward: float = rule(FloatField())
    """Team reward earned by the transition into this step."""
    terminated: bool = rule(BoolField())
    """The episode ended by success or failure."""
    truncated: bool = rule(BoolField())
    """The episode ended by the time limit."""
    distance: float = rule(FloatField())
    """Distance from the closest seeker (UAV 1 in the two-agent task) to the person, metres."""
    success: bool = rule(BoolField())
    """A seeker (UAV 1 in the two-agent task) came within the success radius."""
    collision: str | None = rule(StrField(optional=True))
    """Kind of object hit (building, car, sign, ...) or None."""
    reason: str | None = rule(StrField(optional=True))
    """Why the episode ended (success, too_far, collision, time_limit) or None."""
    commands_missing: bool = rule(BoolField(), default=False)
    """Some actuated agent's command for ``step - 1`` did not come in time and the fallback (hover) was
    executed instead: the transition into this step is not the one the agents report (never stored)."""
    agent_rewards: np.ndarray | None = rule(ArrayField(dtypes=("float32",), ndim=1, max_dims=(MAX_TEAM,),
                                                       optional=True), default=None)
    """Each agent's own reward for the transition, in team order, where the task pays them apart
    (``SimConfig.reward_split = "own"``); None where every agent earns ``reward``."""


@dataclass(eq=False)
class CommandMessage(WireMessage):
    """Onboard link, agent -> simulator: the actuator command for step ``step``."""

    TYPE: ClassVar[str] = "command"
    CODE: ClassVar[int] = 3
    command: np.ndarray = rule(_vector(64))
    """Normalised actuator command in [-1, 1] (a seeker: forward speed, yaw rate)."""


@dataclass(eq=False)
class AgentMessage(WireMessage):
    """Network, agent -> other agents: the learned message sent at ``step``.

    Receivers use it as part of their observation at ``step + 1``.
    """

    TYPE: ClassVar[str] = "message"
    CODE: ClassVar[int] = 4
    message: np.ndarray = rule(_vector(256))
    """The message head's output, bounded to [-1, 1]."""


@dataclass(eq=False)
class ObservationMessage(WireMessage):
    """Network, agent -> critic: abstract observation o_i(step) and the action that led to it.

    Sent as soon as o_i(step) is known, before the agent acts on it, so that the
    critic can store the transition (o(step-1), a(step-1), r, o(step)) first.
    """

    TYPE: ClassVar[str] = "observation"
    CODE: ClassVar[int] = 5
    observation: np.ndarray = rule(_vector(MAX_VECTOR))
    """Concatenated state vector, encoded image features and received messages."""
    previous_action: np.ndarray = rule(_vector(512))
    """Extended action (actuator command, then message) taken at ``step - 1``; empty at an episode's start."""
    heard_all: bool = rule(BoolField(), default=True)
    """Every peer's message of ``step - 1`` came; False: zeros stand in for one that timed out, so no
    transition through this observation is stored. A message the link lost on purpose (``agents.link``: the
    simulator's ``message_loss`` / ``message_outage``, the training's message dropout) leaves it True: the agent
    really acted on those zeros, and the transition is stored."""


@dataclass(eq=False)
class BatchRequest(WireMessage):
    """Network, critic -> one agent: that agent's slice of a sampled mini-batch."""

    TYPE: ClassVar[str] = "batch_request"
    CODE: ClassVar[int] = 6
    batch_id: int = rule(IntField())
    """Matches replies and Q-gradients to this request."""
    gradients_before: int = rule(IntField())
    """Q-gradients sent to this agent before this request: answer only once all are applied.

    Zenoh keeps order per key, not across keys, so the order is carried in the messages."""
    steps: np.ndarray = rule(_step_ids())
    """Step ids of the sampled observations o_i (M,): an agent that kept what it sent looks them up. With rollout
    groups each names (group, step) as ``protocol.keys.frame_key`` (step * groups + group; the step id itself with
    one group, so the wire is unchanged)."""
    next_steps: np.ndarray = rule(_step_ids())
    """Step ids of the next observations o'_i (M,) (n steps later for n-step returns)."""
    observations: np.ndarray = rule(_update_matrix(MAX_BATCH, MAX_VECTOR))
    """The o_i themselves (M, n_i), or 0 rows: look them up by ``steps``."""
    next_observations: np.ndarray = rule(_update_matrix(MAX_BATCH, MAX_VECTOR))
    """The o'_i themselves (M, n_i), or 0 rows: look them up by ``next_steps``."""
    want_policy_actions: bool = rule(BoolField())
    """An actor round follows this critic update: reply mu_i(o_i) too (else only mu'_i(o'_i))."""


@dataclass(eq=False)
class BatchReply(WireMessage):
    """Network, agent -> critic: the actor's and target actor's actions on a batch."""

    TYPE: ClassVar[str] = "batch_reply"
    CODE: ClassVar[int] = 7
    batch_id: int = rule(IntField())
    """The request this answers."""
    actions: np.ndarray = rule(_update_matrix(MAX_BATCH, 512))
    """mu_i(o_i) for every sampled transition (M, k_i); 0 rows when not asked for."""
    target_actions: np.ndarray = rule(_update_matrix(MAX_BATCH, 512))
    """mu'_i(o'_i), the target actor at the next observation (M, k_i).

    0 rows: the agent no longer holds some of the observations asked for by step id
    (it restarted); the critic then asks again with the observations themselves."""


@dataclass(eq=False)
class QGradient(WireMessage):
    """Network, critic -> one agent: dQ/da_i at (o, mu_i(o_i), a_-i stored)."""

    TYPE: ClassVar[str] = "q_gradient"
    CODE: ClassVar[int] = 8
    batch_id: int = rule(IntField())
    """The request whose actions this gradient is taken at."""
    dq_da: np.ndarray = rule(_update_matrix(MAX_BATCH, 512))
    """Per-sample gradient dQ(o_m, a_m)/da_i with a_i = mu_i(o_i,m) (M, k_i)."""


MAX_WEIGHTS = 2**22
"""Most floats an actor's weights may have on the wire (16 MiB as float32)."""

MAX_WEIGHTS_PAYLOAD = 4 * MAX_WEIGHTS + 2**16
"""Most bytes of an ``ActorWeights`` payload: ``MAX_WEIGHTS`` float32 values that did not compress, and zlib's
overhead on them (5 bytes a 16 KiB block)."""


@dataclass(eq=False)
class ActorWeights(WireMessage):
    """Network, critic -> one agent (actors trained at the critic): the weights to act with from now on.

    The critic's copy of the agent's actor, parameters and running statistics in ``state_dict`` order
    (``common.nn.flat_weights``), sent every ``actor_sync_every`` transitions instead of any update round, as float16
    when the run's ``update_wire_dtype`` is (``protocol.codec.wire_floats``). They travel as a lossless delta against
    the sending the agent holds (the first against the initial weights both ends built), or whole (a key sending:
    every ``actor_sync_key_every``-th, the first after the critic resumed, and whenever the agent asks with
    ``WeightsWanted``), compressed (``protocol.weights_delta``).
    """

    TYPE: ClassVar[str] = "actor_weights"
    CODE: ClassVar[int] = 9
    version: int = rule(IntField())
    """Sendings of weights so far, this one included (the critic's progress counts them as ``gradients``)."""
    base: int = rule(IntField(low=-1))
    """The ``version`` of the sending the payload is a delta against, which the agent must hold to decode it: 0 is
    the actor as both ends built it from the agent's seed, before any update (``protocol.weights_delta.INITIAL``);
    -1: none, a key sending (the payload is the whole weights, ``WHOLE``)."""
    count: int = rule(IntField(high=MAX_WEIGHTS))
    """How many values the weights have (the decoder inflates the payload to exactly that many, never more)."""
    checksum: int = rule(IntField(high=2**32 - 1))
    """CRC-32 of the decoded weights' bytes in their wire dtype (``protocol.weights_delta.weights_checksum``): a
    delta applied to any other base than the one it was made against does not match, and is never acted on."""
    payload: np.ndarray = rule(ArrayField(dtypes=("uint8",), ndim=1, max_dims=(MAX_WEIGHTS_PAYLOAD,),
                                          max_bytes=MAX_WEIGHTS_PAYLOAD))
    """``protocol.weights_delta.encode_weights``: the wire dtype's code, the compression's, the compressed delta."""


@dataclass(eq=False)
class WeightsWanted(WireMessage):
    """Network, agent -> critic (actors trained at the critic): this agent could not decode a delta sending, as it
    does not hold its base (it restarted, or a sending was lost): send the last sending whole.

    The agent acts with the weights it holds meanwhile; the critic answers at once with its last sending as a key
    (``ActorWeights.base`` -1), at most once a resend interval per agent and sending."""

    TYPE: ClassVar[str] = "weights_wanted"
    CODE: ClassVar[int] = 15
    held: int = rule(IntField())
    """The ``version`` of the sending this agent holds (0: the initial weights it built, or none)."""
    wanted: int = rule(IntField())
    """The ``version`` of the sending it could not decode."""


@dataclass(eq=False)
class CriticProgress(WireMessage):
    """Network, critic -> all: the transition into ``step`` is stored and its updates done.

    In deterministic lockstep mode agents wait for it before acting on ``step``,
    so the distributed run makes the same updates in the same order as the serial one.
    """

    TYPE: ClassVar[str] = "critic_progress"
    CODE: ClassVar[int] = 10
    transitions: int = rule(IntField())
    """Transitions stored in the replay buffer so far."""
    updates: int = rule(IntField())
    """Critic updates made so far."""
    gradients: int = rule(IntField())
    """Q-gradients sent to each agent so far; an agent acts once it has applied them all."""


@dataclass(eq=False)
class MetricsMessage(WireMessage):
    """Network, any role -> supervisor: named figures for the live status and logs."""

    TYPE: ClassVar[str] = "metrics"
    CODE: ClassVar[int] = 11
    values: dict[str, float] = rule(MetricsField())
    """Metric name -> value, names as in the CSV logs (e.g. ``critic/loss``)."""


@dataclass(eq=False)
class TrafficMessage(WireMessage):
    """Network, any role -> supervisor and ``l2c bw``: what its sender has published so far, per topic.

    The sender counts its own payloads (``protocol.meter``), so a run's bandwidth report needs no
    listener on every topic (which would slow every publisher). Counts are totals since the sender
    started; a sender reports only topics it owns (``protocol.trust.traffic_problem``)."""

    TYPE: ClassVar[str] = "traffic"
    CODE: ClassVar[int] = 12
    sent: dict[str, tuple[int, int]] = rule(TrafficField())
    """Topic ``<role>/<id>/<stream>`` -> (payload bytes, messages) published on it since the sender started."""


@dataclass(eq=False)
class SpacesMessage(WireMessage):
    """Network, simulator -> agent, on request: one agent's observation and action sizes."""

    TYPE: ClassVar[str] = "spaces"
    CODE: ClassVar[int] = 13
    vector_dim: int = rule(IntField(high=MAX_VECTOR))
    """Size of the vector observation published on ``state`` (0: none)."""
    image_shape: np.ndarray = rule(_vector(3, dtypes=("int64", "int32")))
    """(C, H, W) of the images published on ``image``; empty: no camera."""
    action_dim: int = rule(IntField(high=64))
    """Size of the actuator command the simulator expects (0: the agent only speaks)."""
    message_loss: float = rule(FloatField(), default=0.0)
    """The task's link (``SimConfig.message_loss``): each message this agent would hear is lost with this
    probability, per sender and step (``agents.link``); the agent refuses a value outside [0, 1]."""
    message_outage: int = rule(IntField(high=2**31), default=0)
    """The task's link (``SimConfig.message_outage``): every message is lost for this many consecutive steps of
    each episode."""
    episode_steps: int = rule(IntField(high=2**31), default=0)
    """The episode time limit in steps (``SimConfig.max_episode_steps``): where an outage is placed (0: unknown)."""
    seed: int = rule(IntField(low=-(2**62)), default=0)
    """The simulator's seed, from which it derives each episode's reset seed (``deploy.build.seeds.episode_seed``):
    the link's draws follow the episode's reset seed."""


@dataclass(eq=False)
class AgentSpecMessage(WireMessage):
    """Network, agent -> critic, on request: the layout of its abstract observation and action.

    The wire form of ``protocol.layout.AgentLayout`` (build it with ``AgentLayout.spec_message``)."""

    TYPE: ClassVar[str] = "agent_spec"
    CODE: ClassVar[int] = 14
    vector_dim: int = rule(IntField(high=MAX_VECTOR))
    """Leading part of o_i: the vector observation (stored as float32, normalised)."""
    image_shape: np.ndarray = rule(_vector(3, dtypes=("int64", "int32")))
    """(C, H, W) of the agent's camera images (they stay on board); empty: no camera."""
    feature_dim: int = rule(IntField(high=MAX_VECTOR))
    """Next part of o_i: the encoded image features (0: no camera)."""
    received_dim: int = rule(IntField(high=MAX_VECTOR))
    """Last part of o_i: the messages received from the other agents."""
    action_dim: int = rule(IntField(high=64))
    """Leading part of the extended action: the actuator command."""
    message_dim: int = rule(IntField(high=256))
    """Last part of the extended action: the message sent to the others."""
    age_dim: int = rule(IntField(high=MAX_VECTOR), default=0)
    """After the received messages in o_i: the age of each speaking peer's last heard message (0: none)."""
    message_hold: bool = rule(BoolField(), default=False)
    """A lost message's slot in o_i holds the peer's last heard message rather than zeros (needs ``age_dim``)."""


MESSAGE_TYPES: dict[str, type[WireMessage]] = {
    cls.TYPE: cls
    for cls in (
        StateMessage,
        ImageMessage,
        OutcomeMessage,
        CommandMessage,
        AgentMessage,
        ObservationMessage,
        BatchRequest,
        BatchReply,
        QGradient,
        ActorWeights,
        CriticProgress,
        MetricsMessage,
        TrafficMessage,
        SpacesMessage,
        AgentSpecMessage,
        WeightsWanted,
    )
}
"""Type name -> schema."""

MESSAGE_CODES: dict[int, type[WireMessage]] = {cls.CODE: cls for cls in MESSAGE_TYPES.values()}
"""Wire type code -> schema; the codec refuses any other type."""
assert len(MESSAGE_CODES) == len(MESSAGE_TYPES) and -1 not in MESSAGE_CODES, "every message type needs its own CODE"
