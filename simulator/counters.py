"""The simulator's step and episode counters across restarts (``SimNodeConfig.state_path``; no bus).

A restarted simulator (or one resumed with ``--resume``) continues its predecessor's step and episode ids with a
fresh episode, so that no id is ever sent twice in one run: peers judge step ids by their window
(``protocol.trust``), and a repeated id would look like a replay.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from protocol.trust import STEP_WINDOW

log = logging.getLogger("l2c.sim")

STEP_IDS_RESERVED = STEP_WINDOW // 2
"""Step ids the counters file reserves at a time (``StepCounters.reserve``): a restarted simulator's first step is at
most this far past the last one its peers stored, well within their step window (``protocol.trust.STEP_WINDOW``)."""


class StepCounters:
    """The counters file: the last step id reserved and the episode in flight (an empty path: none kept)."""

    def __init__(self, path: str) -> None:
        self.path = Path(path) if path else None
        self._reserved_until = 0
        """The first step id the file does not cover yet."""
        self._episode_reserved = -1

    def load(self) -> tuple[int, int]:
        """(first step id, first episode id): after the last ones an earlier run of this simulator reserved
        (a restart or --resume starts a fresh episode), else (0, 0)."""
        if self.path is None or not self.path.exists():
            return 0, 0
        try:
            saved = json.loads(self.path.read_text())
            step, episode = int(saved["step"]), int(saved["episode"])
        except (ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"sim: cannot read the counters file {self.path}: {err} "
                             "(delete it to restart at 0)") from None
        log.info("sim: continuing after step %d, episode %d (%s)", step, episode, self.path)
        return step + 1, episode + 1

    def reserve(self, step: int, episode: int) -> None:
        """Make sure the file covers ``step`` and ``episode`` before they are sent.

        It holds the last step id reserved, ``STEP_IDS_RESERVED`` ahead, and the episode. So it is rewritten once
        per that many steps and once per episode, not every step (an atomic rewrite per step was the largest part
        of the simulator's CPU in lockstep on the ground-truth task, by py-spy), and a restarted simulator skips
        the ids its predecessor did not use. Step ids may jump at a restart (a fresh episode, of a new epoch),
        never repeat."""
        if self.path is None or (step < self._reserved_until and episode == self._episode_reserved):
            return
        last = step + STEP_IDS_RESERVED - 1
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"step": last, "episode": episode}))
        tmp.replace(self.path)
        self._reserved_until, self._episode_reserved = last + 1, episode
