"""What the agent keeps of one rollout group's lockstep (``AgentLine``), as ``agents.protocol`` steps it."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from agents.link import LOSSLESS, EpisodeLink
from agents.messages import Hearing
from protocol.follower import SimulatorLine
from protocol.layout import IMAGE, STATE
from protocol.schemas import (
    AgentMessage,
    CommandMessage,
    ImageMessage,
    ObservationMessage,
    OutcomeMessage,
    StateMessage,
)

OUTCOME = "outcome"
"""The step assembler's name for the simulator's outcome of a step (beside ``STATE`` and ``IMAGE``)."""

PART_OF = {StateMessage: STATE, ImageMessage: IMAGE, OutcomeMessage: OUTCOME}


class Phase(Enum):
    OBSERVE = "observe"
    WAIT_CRITIC = "wait_critic"
    ACT = "act"


@dataclass
class AgentLine(SimulatorLine):
    """What the agent keeps of one rollout group's lockstep."""

    phase: Phase = Phase.OBSERVE
    step: tuple[int, dict] | None = None
    count: int = 0
    """The agent's transition count (all groups) when this group's step was observed: the schedules' clock."""
    previous_action: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    observation: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    peer_messages: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    progress_step: int = -1
    progress_gradients: int = 0
    progress_at: float = 0.0
    waiting_since: float = 0.0
    heard_all: bool = True
    hearing: Hearing | None = None
    """What this agent heard in the group's current episode (its observation's received part and ages)."""
    link: EpisodeLink = LOSSLESS
    """The link of the group's current episode (``agents.link``): which of the messages that came it loses."""
    link_episode: int | None = None
    """The episode ``link`` and ``hearing`` are for."""
    episode_first_step: int = 0
    """The step id of that episode's first observation: a step of the episode is counted from it."""
    recent_actions: list[CommandMessage | AgentMessage] = field(default_factory=list)
    """What the agent sent lately in this group, sent again when a peer shows it missed it (protocol.faults)."""
    observation_message: ObservationMessage | None = None
    last_resend: float = 0.0
    handled: dict[int, OutcomeMessage] = field(default_factory=dict)
    """The outcomes of the last steps taken from the assembler: the simulator republishing one of
    them (the very same outcome) is a step heard again, answered by resending, not a stale or hostile input."""
