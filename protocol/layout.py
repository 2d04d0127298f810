"""The agent-layout contract: the sizes of one agent, written once for every role.

An agent's abstract observation is ``o_i = (vector, f(image), received messages[, their ages])`` and its
extended action is ``a_i = (actuator command, message)``. ``AgentLayout`` holds those sizes;
the simulator, the agents, the critic and the serial trainer all derive ``obs_dim``, the
replay segments and the critic's normalisation mask from it, and it crosses the bus as an
``AgentSpecMessage`` (agent -> critic). What the simulator provides (vector size, image
shape, actuator size) crosses as a ``SpacesMessage`` (simulator -> agent), whose Dict
observations use the keys ``STATE`` and ``IMAGE``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from protocol.schemas import AgentSpecMessage

STATE = "state"
"""Key of the vector (state) part of a Dict observation, and the onboard stream that carries it."""
IMAGE = "image"
"""Key of the camera part of a Dict observation, and the onboard stream that carries it."""


def image_shape_of(shape: np.ndarray | tuple[int, ...] | None) -> tuple[int, int, int] | None:
    """(C, H, W) as a tuple of ints, or None for an empty / missing shape (no camera)."""
    if shape is None or len(shape) == 0:
        return None
    if len(shape) != 3:
        raise ValueError(f"an image shape is (C, H, W), got {tuple(shape)}")
    c, h, w = (int(d) for d in shape)
    return c, h, w


@dataclass(frozen=True)
class AgentLayout:
    """Sizes of one agent, independent of the environment API and of the bus."""

    name: str
    vector_dim: int
    """Size of the vector (state) observation, 0 if none."""
    image_shape: tuple[int, int, int] | None
    """(C, H, W) of the uint8 camera image, None without camera."""
    action_dim: int
    """Size of the actuator command (0 for an agent that only speaks)."""
    received_dim: int
    """Total size of the messages received from the other agents."""
    message_dim: int
    """Size of this agent's own message (0 disables)."""
    feature_dim: int = 32
    """Encoded image feature size D (used only with a camera)."""
    age_dim: int = field(default=0, metadata={"omitted_at_default": True})
    """Entries after the received messages: the age of each speaking peer's last heard message, in [0, 1]
    (``AgentConfig.message_age_steps``; 0: none). Left out of a checkpoint's layout record while 0, so the records
    written before it existed still match."""
    message_hold: bool = field(default=False, metadata={"omitted_at_default": True})
    """Each received-message slot keeps the message last heard from that peer in the episode while its messages are
    lost (``AgentConfig.message_hold``; needs ``age_dim``). Left out of a checkpoint's layout record while off."""

    def __post_init__(self) -> None:
        if self.message_hold and not self.age_dim:
            raise ValueError(f"AgentLayout {self.name}: message_hold={self.message_hold!r} needs age_dim > 0 (is "
                             f"{self.age_dim}): the ages tell a held message from a fresh one")

    @property
    def image_feature_dim(self) -> int:
        """Size of f(image) inside o_i: ``feature_dim`` with a camera, 0 without."""
        return self.feature_dim if self.image_shape is not None else 0

    @property
    def obs_parts(self) -> tuple[int, int, int, int]:
        """Sizes of the four parts of o_i: (vector, image features, received messages, their ages)."""
        return self.vector_dim, self.image_feature_dim, self.received_dim, self.age_dim

    @property
    def own_obs_dim(self) -> int:
        """Size of what the agent observes itself, o_i without the received messages (vector, image features)."""
        return self.vector_dim + self.image_feature_dim

    @property
    def obs_dim(self) -> int:
        """Size of the abstract observation o_i = (vector, f(v), received messages, their ages)."""
        return sum(self.obs_parts)

    @property
    def ext_action_dim(self) -> int:
        """Size of the extended action (actuator command, message)."""
        return self.action_dim + self.message_dim

    def segments(self, compact_dtype: str = "float16") -> list[tuple[int, str]]:
        """Storage of o_i's parts (replay, sent store): the vector float32, features,
        messages (bounded in [-1, 1]) and ages (in [0, 1]) in ``compact_dtype``; empty parts left out."""
        parts = zip(self.obs_parts, ("float32", compact_dtype, compact_dtype, compact_dtype), strict=True)
        return [(d, t) for d, t in parts if d > 0]

    def as_stored(self, observation: np.ndarray, compact_dtype: str = "float16") -> np.ndarray:
        """o_i (float32) with each part rounded to the dtype the critic's replay stores it in (``segments``).

        What an agent sends the critic: the replay keeps the very same values, and the codec sends the float16
        tail at 2 bytes a value (``protocol.codec.SPLIT``)."""
        stored = np.asarray(observation, np.float32).copy()
        start = 0
        for size, dtype in self.segments(compact_dtype):
            if dtype != "float32":
                stored[start:start + size] = stored[start:start + size].astype(dtype)
            start += size
        return stored

    def norm_mask(self) -> np.ndarray:
        """Which entries of o_i the critic normalises: the vector part only."""
        return np.array([True] * self.vector_dim + [False] * (self.obs_dim - self.vector_dim), bool)

    # ------------------------------------------------------------------ on the wire
    def spec_message(self, run: str, episode: int = 0, step: int = 0) -> AgentSpecMessage:
        shape = np.array(self.image_shape if self.image_shape is not None else (), np.int64)
        return AgentSpecMessage(run=run, sender=self.name, episode=episode, step=step, vector_dim=self.vector_dim,
                                image_shape=shape, feature_dim=self.image_feature_dim,
                                received_dim=self.received_dim, action_dim=self.action_dim,
                                message_dim=self.message_dim, age_dim=self.age_dim,
                                message_hold=self.message_hold)

    @classmethod
    def from_spec_message(cls, message: AgentSpecMessage) -> AgentLayout:
        return cls(name=message.sender, vector_dim=message.vector_dim, image_shape=image_shape_of(message.image_shape),
                   action_dim=message.action_dim, received_dim=message.received_dim,
                   message_dim=message.message_dim, feature_dim=message.feature_dim, age_dim=message.age_dim,
                   message_hold=message.message_hold)


def message_slots(layouts: Sequence[AgentLayout]) -> list[tuple[int, int, int, int]]:
    """Where each message is heard: (speaker j, listener i, start, size) for every pair, j's message at
    ``o_i[start:start + size]``. Listener i's received part holds its peers' messages in team order
    (``agents.messages.received_messages``; their ages, if any, follow it); ValueError for a layout whose received
    part is not that."""
    slots = []
    for i, listener in enumerate(layouts):
        start = listener.own_obs_dim
        for j, speaker in enumerate(layouts):
            if j != i and speaker.message_dim:
                slots.append((j, i, start, speaker.message_dim))
                start += speaker.message_dim
        if start != listener.own_obs_dim + listener.received_dim:
            raise ValueError(f"agent {listener.name}: received_dim {listener.received_dim} is not its peers' "
                             f"messages ({start - listener.own_obs_dim})")
    return slots


def listeners_of(layouts: Sequence[AgentLayout], speaker: int) -> list[int]:
    """The agents that hear agent ``speaker``'s message, in team order (``message_slots``)."""
    return [i for j, i, _, _ in message_slots(layouts) if j == speaker]


def age_columns(layouts: Sequence[AgentLayout]) -> list[int | None]:
    """For each of ``message_slots(layouts)``, in its order: the column of o_i that holds the age of that slot's
    message (one age per speaking peer, after the received messages, in the same order), None where the listener
    has no ages; ValueError for a listener whose ages are not one per slot."""
    slots = message_slots(layouts)
    columns: list[int | None] = []
    for i, listener in enumerate(layouts):
        mine = [s for s in slots if s[1] == i]
        if listener.age_dim and listener.age_dim != len(mine):
            raise ValueError(f"agent {listener.name}: age_dim {listener.age_dim} is not one per heard peer "
                             f"({len(mine)})")
        first = listener.own_obs_dim + listener.received_dim
        ages = iter(range(first, first + listener.age_dim))
        columns += [next(ages) if listener.age_dim else None for _ in mine]
    # message_slots lists the slots listener by listener, as this loop does
    return columns
