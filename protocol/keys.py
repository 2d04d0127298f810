"""Every Zenoh key expression of the system is built here, and nowhere else.

Data keys: ``l2c/<run>/<role>/<id>/<stream>``, where ``id`` names the agent the
data concerns (``env`` for the simulator's team-level streams). Liveliness
tokens live under the hermetic ``@l2c/<run>/alive/<role>/<id>`` (a leading ``@``
chunk is never matched by ``**``, so data subscribers never see them).

Each stream also says which link it models: ``onboard`` topics are the wire
between a UAV's camera/autopilot and its own computer and never leave the
vehicle; everything else is ``network`` and counts against the bandwidth budget.

The lockstep contract (step ids are a run-wide counter of published observations):

1. The simulator publishes, for step ``t`` of episode ``e``: each agent's
   ``STATE`` (the env's vector observation, e.g. 3 stacked 12-dim states) and,
   for agents with a camera, ``IMAGE`` (the env's uint8 image, channels
   first), on ``l2c/<run>/sim/<agent>/{state,image}``; then one ``OUTCOME`` on
   ``l2c/<run>/sim/env/outcome`` with the reward of the transition into ``t``
   (0 at a reset) and ``terminated``/``truncated`` if ``t`` ends the episode.
2. Agent ``i`` computes its abstract observation o_i(t) once it has its
   state/image for ``t`` and the other agents' ``MESSAGE`` of step ``t - 1``
   (none at an episode's first step: received messages start at zero), and
   publishes ``OBSERVATION`` (o_i(t) and the extended action a_i(t - 1) that
   led to it). In deterministic lockstep mode it then serves the critic's
   update round and waits for ``CRITIC_PROGRESS`` of step ``t``. Then, unless
   the ``OUTCOME`` of ``t`` ended the episode (agents never act on a final
   observation), it acts: ``COMMAND`` (onboard, agents with actuators only)
   and ``MESSAGE``, step ``t``.
3. If ``t`` ended the episode, the simulator resets and publishes ``t + 1`` as
   episode ``e + 1``. Otherwise it waits for the ``COMMAND`` of step ``t`` from
   every actuated agent (timeout: a counted safe fallback, zero command), then
   advances 6 physics steps and publishes ``t + 1`` in the same episode.
4. The critic turns the ``OUTCOME`` of ``t`` and every agent's ``OBSERVATION``
   of ``t`` into the start of an episode or the transition
   (o(t-1), a(t-1), r, o(t)); runs its update round(s), in which each agent
   gets a ``BATCH_REQUEST``, answers with a ``BATCH_REPLY`` and may get a
   ``Q_GRADIENT``; then publishes ``CRITIC_PROGRESS`` with step id ``t``. With the actors trained
   at the critic (``LearnConfig.actors_learn_at``) the rounds cross no network: every
   ``actor_sync_every`` transitions it sends each agent ``ACTOR_WEIGHTS`` before that progress (a delta
   against the sending before; an agent that lacks that base asks for it whole on ``WEIGHTS_WANTED``).

Rollout groups (``l2c up --groups N``): N simulators, each an independent copy of the task,
feed one critic; each agent process serves every group. The per-group streams
(``Stream.grouped``: what a simulator publishes, the agents' commands, messages and
observations, the critic's progress) carry the group as one more key chunk,
``l2c/<run>/<role>/<id>/<stream>/g<k>`` for group k >= 1; group 0's keys are the
single-group keys above, so a one-group run is exactly the layout without groups. Step
and episode ids are counted per group (each simulator numbers its own), so a step is
named by (group, step id); the key is the proof of the group, as it is of the sender
(``protocol.trust``). The update round is not per group: its batch requests name each
sampled frame by ``frame_key(group, step, groups)``. A grouped role instance's liveliness
token carries the group the same way (``@l2c/<run>/alive/sim/env/g<k>``).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from enum import StrEnum

from protocol.schemas import (
    NAME_PATTERN,
    ActorWeights,
    AgentMessage,
    AgentSpecMessage,
    BatchReply,
    BatchRequest,
    CommandMessage,
    CriticProgress,
    ImageMessage,
    MetricsMessage,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
    TrafficMessage,
    WeightsWanted,
    WireMessage,
)

PREFIX = "l2c"
ALIVE_PREFIX = "@l2c"
ENV_ID = "env"
"""The ``id`` chunk of the simulator's team-level streams."""


class Role(StrEnum):
    SIM = "sim"
    AGENT = "agent"
    CRITIC = "critic"
    SUPERVISOR = "supervisor"


class Link(StrEnum):
    ONBOARD = "onboard"
    NETWORK = "network"


@dataclass(frozen=True)
class Stream:
    """One kind of topic: who publishes it, what it carries, which link it models."""

    role: Role
    name: str
    schema: type[WireMessage]
    link: Link
    grouped: bool = False
    """One topic per rollout group (the group is a key chunk, see the module's docstring); else one for the run."""


STATE = Stream(Role.SIM, "state", StateMessage, Link.ONBOARD, grouped=True)
IMAGE = Stream(Role.SIM, "image", ImageMessage, Link.ONBOARD, grouped=True)
OUTCOME = Stream(Role.SIM, "outcome", OutcomeMessage, Link.NETWORK, grouped=True)
COMMAND = Stream(Role.AGENT, "command", CommandMessage, Link.ONBOARD, grouped=True)
MESSAGE = Stream(Role.AGENT, "message", AgentMessage, Link.NETWORK, grouped=True)
OBSERVATION = Stream(Role.AGENT, "observation", ObservationMessage, Link.NETWORK, grouped=True)
BATCH_REPLY = Stream(Role.AGENT, "batch_reply", BatchReply, Link.NETWORK)
BATCH_REQUEST = Stream(Role.CRITIC, "batch_request", BatchRequest, Link.NETWORK)
Q_GRADIENT = Stream(Role.CRITIC, "q_gradient", QGradient, Link.NETWORK)
ACTOR_WEIGHTS = Stream(Role.CRITIC, "actor_weights", ActorWeights, Link.NETWORK)
"""Actors trained at the critic: each agent's weights, instead of the update round's three streams."""
WEIGHTS_WANTED = Stream(Role.AGENT, "weights_wanted", WeightsWanted, Link.NETWORK)
"""Actors trained at the critic: an agent that cannot decode a delta sending asks for the last one whole."""
CRITIC_PROGRESS = Stream(Role.CRITIC, "progress", CriticProgress, Link.NETWORK, grouped=True)
SIM_METRICS = Stream(Role.SIM, "metrics", MetricsMessage, Link.NETWORK, grouped=True)
AGENT_METRICS = Stream(Role.AGENT, "metrics", MetricsMessage, Link.NETWORK)
CRITIC_METRICS = Stream(Role.CRITIC, "metrics", MetricsMessage, Link.NETWORK)
SIM_TRAFFIC = Stream(Role.SIM, "traffic", TrafficMessage, Link.NETWORK, grouped=True)
AGENT_TRAFFIC = Stream(Role.AGENT, "traffic", TrafficMessage, Link.NETWORK)
CRITIC_TRAFFIC = Stream(Role.CRITIC, "traffic", TrafficMessage, Link.NETWORK)
"""Each role's bytes and messages per topic it publishes (``TrafficMessage``), beside its metrics."""
TRAFFIC_OF_ROLE = {Role.SIM: SIM_TRAFFIC, Role.AGENT: AGENT_TRAFFIC, Role.CRITIC: CRITIC_TRAFFIC}
SPACES = Stream(Role.SIM, "spaces", SpacesMessage, Link.NETWORK, grouped=True)
"""Answered by the simulator's queryable (per agent), asked once by each agent at start."""
AGENT_SPEC = Stream(Role.AGENT, "spec", AgentSpecMessage, Link.NETWORK)
"""Answered by each agent's queryable, asked once by the critic at start."""

STREAMS: tuple[Stream, ...] = (
    STATE,
    IMAGE,
    OUTCOME,
    COMMAND,
    MESSAGE,
    OBSERVATION,
    BATCH_REPLY,
    BATCH_REQUEST,
    Q_GRADIENT,
    ACTOR_WEIGHTS,
    WEIGHTS_WANTED,
    CRITIC_PROGRESS,
    SIM_METRICS,
    AGENT_METRICS,
    CRITIC_METRICS,
    SIM_TRAFFIC,
    AGENT_TRAFFIC,
    CRITIC_TRAFFIC,
    SPACES,
    AGENT_SPEC,
)
_BY_ROLE_AND_NAME = {(s.role.value, s.name): s for s in STREAMS}

MAX_GROUPS = 256
"""Rollout groups a run may have (group ids 0 .. MAX_GROUPS - 1)."""

_GROUP_CHUNK = re.compile(r"^g([1-9][0-9]{0,2})$")


def check_group(group: int) -> int:
    if not isinstance(group, int) or not 0 <= group < MAX_GROUPS:
        raise ValueError(f"group {group!r} must be an integer in 0..{MAX_GROUPS - 1}")
    return group


def _group_suffix(group: int) -> str:
    """The key chunk of a group (none for group 0: its keys are the single-group keys)."""
    return f"/g{check_group(group)}" if group else ""


def _parse_group(chunk: str) -> int | None:
    match = _GROUP_CHUNK.match(chunk)
    group = int(match.group(1)) if match else None
    return group if group is not None and group < MAX_GROUPS else None


def frame_key(group: int, step: int, groups: int) -> int:
    """How a batch request names the frame of step ``step`` of ``group`` in a run of ``groups`` groups:
    ``step * groups + group`` (the step id itself with one group). Agents keep what they sent by it."""
    return step * groups + group


def frame_group_step(key: int, groups: int) -> tuple[int, int]:
    """Inverse of ``frame_key``: (group, step)."""
    return key % groups, key // groups


def check_name(kind: str, value: str) -> str:
    """Refuse ids that would break a key expression (``/``, ``*``, ``$``, empty...)."""
    if not NAME_PATTERN.match(value):
        raise ValueError(f"{kind} {value!r} must match {NAME_PATTERN.pattern}")
    return value


def data_key(run: str, stream: Stream, entity_id: str, group: int = 0) -> str:
    """The key of ``stream`` for agent ``entity_id`` (or ``ENV_ID``) in ``run`` (of rollout ``group``)."""
    if group and not stream.grouped:
        raise ValueError(f"stream {stream.name!r} is one for the run, not per group (group {group})")
    return "/".join(
        (PREFIX, check_name("run id", run), stream.role.value, check_name("id", entity_id), stream.name)
    ) + _group_suffix(group)


def stream_wildcard(run: str, stream: Stream, group: int = 0) -> str:
    """All agents' keys of one stream (of one group), e.g. every agent's observations for the critic."""
    if group and not stream.grouped:
        raise ValueError(f"stream {stream.name!r} is one for the run, not per group (group {group})")
    return "/".join((PREFIX, check_name("run id", run), stream.role.value, "*", stream.name)) + _group_suffix(group)


def run_wildcard(run: str) -> str:
    """Every data key of a run (what ``l2c bw`` listens to)."""
    return f"{PREFIX}/{check_name('run id', run)}/**"


def alive_key(run: str, role: Role, entity_id: str, group: int = 0) -> str:
    """A role instance's liveliness token (a grouped instance's, e.g. group k's simulator, ends in ``g<k>``)."""
    return "/".join(
        (ALIVE_PREFIX, check_name("run id", run), "alive", role.value, check_name("id", entity_id))
    ) + _group_suffix(group)


def instance_id(entity_id: str, group: int = 0) -> str:
    """How ``protocol.bus.Liveliness`` names a role instance of ``group``: ``env`` for group 0's simulator,
    ``env/g1`` for group 1's (what ``parse_alive_key`` returns for its token)."""
    return entity_id + _group_suffix(group)


def alive_wildcard(run: str) -> str:
    return f"{ALIVE_PREFIX}/{check_name('run id', run)}/alive/**"


@dataclass(frozen=True)
class ParsedKey:
    run: str
    stream: Stream
    entity_id: str
    group: int = 0
    """The rollout group (0 for a key without a group chunk)."""


@functools.lru_cache(maxsize=4096)  # every received message's key: a run has a few dozen (bounded against floods)
def parse_data_key(key: str) -> ParsedKey | None:
    """Inverse of ``data_key``; None for keys that are not ours (a group chunk on a stream that has none too)."""
    parts = key.split("/")
    if len(parts) not in (5, 6) or parts[0] != PREFIX:
        return None
    group = 0
    if len(parts) == 6:
        group = _parse_group(parts[5])
        if group is None:
            return None
    _, run, role, entity_id, name = parts[:5]
    stream = _BY_ROLE_AND_NAME.get((role, name))
    if stream is None or not NAME_PATTERN.match(run) or not NAME_PATTERN.match(entity_id):
        return None
    if group and not stream.grouped:
        return None
    return ParsedKey(run, stream, entity_id, group)


def parse_alive_key(key: str) -> tuple[Role, str] | None:
    """``(role, instance_id)`` of a liveliness token key; None for keys that are not ours."""
    parts = key.split("/")
    if len(parts) not in (5, 6) or parts[0] != ALIVE_PREFIX or parts[2] != "alive":
        return None
    try:
        role = Role(parts[3])
    except ValueError:
        return None
    if not NAME_PATTERN.match(parts[4]):
        return None
    if len(parts) == 6:
        group = _parse_group(parts[5])
        return None if group is None else (role, instance_id(parts[4], group))
    return role, parts[4]


def link_of(key: str) -> Link:
    """Which link a key models; unknown keys count as network (the safe side)."""
    parsed = parse_data_key(key)
    return parsed.stream.link if parsed else Link.NETWORK
