"""A lossy radio link between the agents, as a pure model: which received messages are lost.

A listener hears at step k of an episode (k >= 1; k = 0 is the reset, where nothing is heard yet) the message each
peer sent at step k - 1. Under a ``Link(loss=P, outage=S)``:

- each such message is lost independently with probability P, per (listener, sender, step);
- every message is lost for S consecutive steps of each episode, from a start step drawn uniformly in
  1 .. min(OUTAGE_START_WINDOW, max(1, horizon - S)): early, so that the outage meets every episode, the short
  successful ones too (a trained team finds the person in about 40 steps of a 300-step time limit; a start drawn
  over the whole limit fell after most episodes had ended), and within an episode that runs to its time limit
  ``horizon``.

The draws depend on nothing but the episode's reset seed, the link's ``salt``, the names of listener and sender and
the step, never on the order in which they are asked: the same episode loses the same messages in the serial
trainer, in each agent node (each asks only for what it hears) and in ``l2c eval``. Several links may act on one
channel (``EpisodeLink``): the task's (``SimConfig.message_loss`` / ``message_outage``, ``l2c eval --message-loss``)
and, while training only, the message dropout (``LearnConfig.message_dropout``), each with its own salt, so their
draws are independent.

A lost message is what a node gets for a message that never came: zeros (``agents.messages``). Unlike a peer that
timed out, it does not mark the observation unheard: the listener really acted on zeros, so the critic stores the
transition.
"""

from __future__ import annotations

import hashlib
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

TASK_SALT = 0x4C494E4B
"""The salt of the task's link (``SimConfig.message_loss`` / ``message_outage``, ``l2c eval --message-loss``)."""
DROPOUT_SALT = 0x44524F50
"""The salt of the training-only message dropout (``LearnConfig.message_dropout``)."""
DEFAULT_HORIZON = 300
"""The episode time limit outages are placed within where the env does not say its own (the urban task's
default ``max_episode_steps``)."""

OUTAGE_START_WINDOW = 10
"""An outage starts at one of an episode's first this many steps (drawn per episode), while the seeker still
depends on what it hears to find the person."""

_OUTAGE = 0xFFFF_FFFF
"""Stands for the listener in the draw of an episode's outage start (which is everyone's)."""
_UNIT = 2.0 ** -53


def _name_key(name: str) -> int:
    """A stable number for an agent id (the same in every process, unlike ``hash``)."""
    return zlib.crc32(name.encode())


def _uniform(*words: int) -> float:
    """A uniform number in [0, 1) that depends on ``words`` alone (a BLAKE2 hash of them: no state, no order)."""
    data = struct.pack(f"<{len(words)}Q", *(w & 0xFFFF_FFFF_FFFF_FFFF for w in words))
    return (int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little") >> 11) * _UNIT


@dataclass(frozen=True)
class Link:
    """What one source of loss does to every message on the channel (see the module docstring)."""

    loss: float = 0.0
    """Probability that each received message is lost, independently per listener, sender and step (0..1)."""
    outage: int = 0
    """Consecutive steps of each episode in which every message is lost (>= 0; 0: no outage)."""
    horizon: int = DEFAULT_HORIZON
    """The episode time limit in steps (>= 1): the outage starts at a step drawn uniformly in
    1 .. min(OUTAGE_START_WINDOW, max(1, horizon - outage))."""
    salt: int = TASK_SALT
    """Keeps the draws of two links on one channel independent."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"message_loss={self.loss!r}: must be in [0, 1]")
        if self.outage < 0:
            raise ValueError(f"message_outage={self.outage!r}: must be >= 0 steps")
        if self.horizon < 1:
            raise ValueError(f"horizon={self.horizon!r}: an episode's time limit is >= 1 step")

    @property
    def lossless(self) -> bool:
        return self.loss == 0.0 and self.outage == 0

    def outage_steps(self, seed: int) -> range:
        """The steps of the episode reset with ``seed`` in which every message is lost (empty without an outage)."""
        if self.outage == 0:
            return range(0)
        starts = min(OUTAGE_START_WINDOW, max(1, self.horizon - self.outage))
        start = 1 + int(_uniform(self.salt, seed, _OUTAGE) * starts)
        return range(start, start + self.outage)

    def drops(self, seed: int, listener: str, sender: str, step: int) -> bool:
        """Whether ``listener`` loses ``sender``'s message heard at ``step`` of the episode reset with ``seed``,
        by the independent loss alone (``outage_steps`` is the rest)."""
        if self.loss == 0.0:
            return False
        return self.loss >= 1.0 or _uniform(self.salt, seed, _name_key(listener), _name_key(sender), step) < self.loss


def dropout(probability: float, horizon: int = DEFAULT_HORIZON) -> Link:
    """The training-only message dropout (``LearnConfig.message_dropout``): a loss with its own draws, independent of
    the task's link."""
    return Link(loss=probability, horizon=horizon, salt=DROPOUT_SALT)


class EpisodeLink:
    """The channel of one episode under ``links``: which messages it loses, drawn from the episode's reset seed."""

    def __init__(self, links: Sequence[Link], seed: int) -> None:
        self.links = [link for link in links if not link.lossless]
        self.seed = int(seed)
        self._outages = [link.outage_steps(self.seed) for link in self.links]

    @property
    def lossless(self) -> bool:
        return not self.links

    def lost(self, listener: str, sender: str, step: int) -> bool:
        """Whether ``listener`` loses the message ``sender`` sent at ``step - 1`` (heard at ``step``)."""
        if step < 1:
            return False  # nothing is heard at an episode's start
        for link, outage in zip(self.links, self._outages, strict=True):
            if step in outage or link.drops(self.seed, listener, sender, step):
                return True
        return False

    def delivered(self, listener: str, step: int, heard: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``heard`` (sender -> message) without the messages this link loses for ``listener`` at ``step``."""
        if self.lossless:
            return dict(heard)
        return {sender: m for sender, m in heard.items() if not self.lost(listener, sender, step)}


LOSSLESS = EpisodeLink((), 0)
"""A channel that delivers everything (evaluation's default, a run without loss)."""
