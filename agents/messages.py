"""What an agent hears: the other agents' messages of the previous step, in team order.

The message part of agent j's extended action at step t is part of every other agent's
observation at t+1; zeros stand for a message not heard (at an episode start, a peer
that timed out, or a message the link lost: ``agents.link``). The serial trainer, evaluation and
the agent node all build it here (``Hearing``).

With ``AgentConfig.message_age_steps`` = A > 0 the observation also holds, after the messages, the age of each
speaking peer's last heard message: the steps since it was last heard, min(age, A) / A in [0, 1] (1 before
anything was heard in the episode), so a policy can tell a fresh message from zeros that stand for a lost one.
By default a lost message stays zeros (it is not replaced by the last heard one): what a listener gets for a
message that never came is one thing everywhere.

With ``AgentConfig.message_hold`` (which needs the ages) a lost message is replaced by the last one heard from that
peer in the episode (zeros before the first): the listener keeps a memory of what it heard, and the age says how
stale it is (0: heard at this step). The memory lives in the observation, so every stored transition is Markov in
what the actor sees: the critic's replay stores it as it stores any observation, and a feed-forward actor and critic
learn from it with no sequences or burn-in (as a recurrent actor would need, R2D2). The critic's relabelling
(``critic.rounds.relabel_messages``) tells a fresh slot from a held one by its age.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def peers_of(team: Sequence[str], me: str) -> list[str]:
    """The agents ``me`` hears, in team order."""
    return [a for a in team if a != me]


def received_messages(peers: Sequence[str], heard: Mapping[str, np.ndarray], size: int) -> np.ndarray:
    """Concatenated messages of ``peers`` (each of ``size``), zeros for a peer not in ``heard``."""
    parts = [np.asarray(heard[p], np.float32) if p in heard else np.zeros(size, np.float32) for p in peers]
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def age_entries(peers: Sequence[str], size: int, age_steps: int) -> int:
    """How many age entries a listener's observation has: one per speaking peer with ages on, else none."""
    return len(peers) if age_steps > 0 and size > 0 else 0


class Hearing:
    """What one listener has heard in the current episode: the tail of its observation at each step (the received
    messages, then their ages where ``age_steps`` > 0). With ``hold`` a peer not heard at a step keeps the message
    last heard from it in the episode (``AgentConfig.message_hold``; needs ``age_steps`` > 0)."""

    def __init__(self, peers: Sequence[str], size: int, age_steps: int = 0, hold: bool = False) -> None:
        self.peers = list(peers)
        self.size = size
        self.age_steps = age_steps if age_entries(self.peers, size, age_steps) else 0
        if hold and size and self.peers and not self.age_steps:
            raise ValueError(f"Hearing: hold={hold!r} needs age_steps > 0 (is {age_steps}): the ages tell a held "
                             "message from a fresh one (AgentConfig.message_hold, message_age_steps)")
        self.hold = bool(hold)
        self.last_heard: dict[str, int] = {}
        """Peer -> the episode step at which its message was last heard."""
        self.held: dict[str, np.ndarray] = {}
        """Peer -> the message last heard from it in the episode (kept only with ``hold``)."""

    @property
    def dim(self) -> int:
        """Size of the tail: received messages and ages."""
        return self.size * len(self.peers) + (len(self.peers) if self.age_steps else 0)

    def start(self) -> np.ndarray:
        """The tail at an episode's first step: nothing heard yet."""
        self.last_heard = {}
        self.held = {}
        return self._tail(0, {})

    def hear(self, step: int, heard: Mapping[str, np.ndarray]) -> np.ndarray:
        """The tail at episode step ``step`` (>= 1) given the messages that came (peer -> message; a peer not in it
        was not heard: zeros, or with ``hold`` its last heard message)."""
        for p in self.peers:
            if p in heard:
                self.last_heard[p] = step
                if self.hold:
                    self.held[p] = np.array(heard[p], np.float32)  # a copy: the caller's array may change
        return self._tail(step, self.held if self.hold else heard)

    def _tail(self, step: int, heard: Mapping[str, np.ndarray]) -> np.ndarray:
        messages = received_messages(self.peers, heard, self.size)
        if not self.age_steps:
            return messages
        a = self.age_steps
        ages = [min(step - self.last_heard[p], a) / a if p in self.last_heard else 1.0 for p in self.peers]
        return np.concatenate([messages, np.asarray(ages, np.float32)])
