"""What an agent sent to the critic, kept by step id, so the critic can ask by step id.

With rollout groups the id is ``protocol.keys.frame_key(group, step, groups)`` (= step * groups +
group); a capacity that is a multiple of ``groups`` gives every group its own slots (a key's slot
keeps its group's residue), so the groups never overwrite each other's observations.

Sending a batch's step ids instead of its observations is the big bandwidth win
of the update round: 16 bytes per sampled transition instead of 8 bytes per
observation value. The store keeps each part in the dtype the critic's replay
uses for it (``AgentLayout.segments``: vector float32, image features and messages float16 by default),
so a looked-up batch is bit for bit the batch the critic would have sent.
"""

from __future__ import annotations

import numpy as np


class SentObservations:
    """A ring of the last ``capacity`` observations, addressed by step id."""

    def __init__(self, capacity: int, segments: list[tuple[int, str]]) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.segments = segments
        self.steps = np.full(capacity, -1, np.int64)
        self.parts = [np.zeros((capacity, d), t) for d, t in segments]
        self.size = sum(d for d, _ in segments)

    def put(self, step: int, observation: np.ndarray) -> None:
        if observation.shape != (self.size,):
            raise ValueError(f"observation has shape {observation.shape}, expected ({self.size},)")
        slot = step % self.capacity
        start = 0
        for part, (d, _) in zip(self.parts, self.segments, strict=True):
            part[slot] = observation[start:start + d]
            start += d
        self.steps[slot] = step

    def get(self, steps: np.ndarray) -> np.ndarray | None:
        """Observations (M, size) float32 of these step ids, or None if any is no longer held."""
        steps = np.asarray(steps, np.int64)
        slots = steps % self.capacity
        if not np.array_equal(self.steps[slots], steps):
            return None
        if not self.parts:
            return np.zeros((len(steps), 0), np.float32)
        return np.concatenate([part[slots].astype(np.float32) for part in self.parts], axis=1)

    def clear(self) -> None:
        """Forget everything (the simulator restarted: its step ids start again)."""
        self.steps[:] = -1

    def clear_group(self, group: int, groups: int) -> None:
        """Forget what was sent in one rollout group of ``groups`` (its simulator restarted): the frames whose
        ``protocol.keys.frame_key`` is of that group. With one group, everything."""
        self.steps[(self.steps >= 0) & (self.steps % groups == group)] = -1

    def nbytes(self) -> int:
        return int(self.steps.nbytes + sum(p.nbytes for p in self.parts))
