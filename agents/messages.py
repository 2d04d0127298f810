"""What an agent hears: the other agents' messages of the previous step, in team order.

The message part of agent j's extended action at step t is part of every other agent's
observation at t+1; zeros stand for a message not heard (at an episode start, or a peer
that timed out). The serial trainer and the agent node both build it here.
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
