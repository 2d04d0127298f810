"""The critic's replay and what it knows of each frame beside it, journaled on disk with a checkpoint path.

Each frame has the step id it was stored at, its rollout group, and how many restarts of that group's simulator
the critic had seen then: a batch that holds a frame of an older simulator lifetime is sent to the agents as
slices (their stores hold the new lifetime's observations under the same step ids). With a checkpoint path the
replay goes beside it (``<path>.replay/``, ``critic.replay_journal``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.checkpoint import CheckpointError
from critic.replay import ReplayBuffer, TransitionBatch
from critic.replay_journal import ReplayFolderError, ReplayStore
from protocol import keys


class ReplayFrames:
    """``replay`` and its frames' step ids, simulator restarts and groups (``steps``, ``epochs``, ``groups``)."""

    def __init__(self, replay: ReplayBuffer, checkpoint_path: str = "") -> None:
        self.replay = replay
        self.written = 0
        """Frames ever written to the replay."""
        self.steps = np.full(replay.capacity, -1, np.int64)
        self.epochs = np.zeros(replay.capacity, np.int32)
        self.groups = np.zeros(replay.capacity, np.int64)
        self.store: ReplayStore | None = None
        if checkpoint_path:
            self.store = ReplayStore(Path(checkpoint_path).with_suffix(".replay"), replay,
                                     {"step": self.steps, "epoch": self.epochs, "group": self.groups})

    def wrote(self, group: int, restarts: int, step: int, changed: list[int]) -> None:
        """Note the frame just written for ``group``'s ``step`` and journal the ``changed`` slots."""
        k = self.replay.open_frame(group)
        self.written += 1
        self.steps[k], self.epochs[k], self.groups[k] = step, restarts, group
        if self.store is not None:
            self.store.mark(changed)  # journaled before the step is acknowledged (the progress report)

    def stale(self, batch: TransitionBatch, restarts: np.ndarray) -> bool:
        """Some frame of ``batch`` is of an older simulator lifetime of its group (``restarts``: per group)."""
        return any((self.epochs[i] != restarts[self.groups[i]]).any() for i in (batch.index, batch.next_index))

    def frame_keys(self, frames: np.ndarray, groups: int) -> np.ndarray:
        """How the agents know these frames (``protocol.keys.frame_key``: the step ids, with one group)."""
        return keys.frame_key(self.groups[frames], self.steps[frames], groups)

    def flush(self, counters: dict[str, int]) -> None:
        if self.store is not None:
            self.store.flush(counters)

    def compact(self, counters: dict[str, int]) -> None:
        if self.store is not None:
            self.store.compact(counters)  # the steps journaled since the last checkpoint, as one increment

    def load(self, groups: int) -> dict | None:
        """The replay on disk into ``replay`` and its counters (None: nothing there); a folder that cannot be used
        raises ``CheckpointError``. Frames of a group this run no longer has are sent as slices."""
        try:
            counters = self.store.load() if self.store is not None else None
        except ReplayFolderError as err:
            raise CheckpointError(str(err)) from err
        if counters is not None:
            self.written = int(counters["written"])
            unknown = self.groups >= groups
            self.epochs[unknown], self.groups[unknown] = -1, 0
        return counters
