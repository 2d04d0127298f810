"""Episode statistics and metric means, computed the same way by every role and the trainer."""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class Episode:
    """One finished episode."""

    ret: float
    length: int
    success: bool
    reason: str | None = None
    """Why it ended, as the simulator says (``simulator.rewards``: success, collision, ...); None: not told."""


class EpisodeTally:
    """The episodes in flight (return and length so far) and the finished ones.

    ``step`` adds one transition's reward; when the episode ends it returns the finished
    ``Episode`` and starts the next. Several streams of episodes (rollout groups) each have
    their own episode in flight and share the finished ones. Means are over the last
    ``window`` episodes.
    """

    def __init__(self, window: int = 20) -> None:
        self.in_flight: dict[int, tuple[float, int]] = {}
        """Per stream: (return, length) of its episode so far."""
        self.episodes = 0
        self.successes = 0
        self.last: Episode | None = None
        self.recent: deque[Episode] = deque(maxlen=window)

    @property
    def ret(self) -> float:
        """Stream 0's return so far."""
        return self.in_flight.get(0, (0.0, 0))[0]

    @property
    def length(self) -> int:
        """Stream 0's length so far."""
        return self.in_flight.get(0, (0.0, 0))[1]

    def start(self, stream: int = 0) -> None:
        """A new episode of ``stream`` begins (a reset, or a break in the data: what was in flight is dropped)."""
        self.in_flight[stream] = (0.0, 0)

    def step(self, reward: float, ended: bool = False, success: bool = False, stream: int = 0,
             reason: str | None = None) -> Episode | None:
        ret, length = self.in_flight.get(stream, (0.0, 0))
        ret, length = ret + float(reward), length + 1
        self.in_flight[stream] = (ret, length)
        if not ended:
            return None
        episode = Episode(ret, length, bool(success), reason)
        self.episodes += 1
        self.successes += episode.success
        self.recent.append(episode)
        self.last = episode
        self.start(stream)
        return episode

    def means(self) -> dict[str, float]:
        """Mean return, length and success rate of the recent episodes (empty before the first)."""
        if not self.recent:
            return {}
        n = len(self.recent)
        return {"episode_return": sum(e.ret for e in self.recent) / n,
                "episode_length": sum(e.length for e in self.recent) / n,
                "success_rate": sum(e.success for e in self.recent) / n}


class MetricMeans:
    """Means of named figures since the last ``pop``: every metrics row holds such means."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: Mapping[str, float], prefix: str = "") -> None:
        for k, v in values.items():
            key = f"{prefix}{k}"
            self.sums[key] = self.sums.get(key, 0.0) + float(v)
            self.counts[key] = self.counts.get(key, 0) + 1

    def pop(self) -> dict[str, float]:
        out = {k: s / self.counts[k] for k, s in self.sums.items()}
        self.sums, self.counts = {}, {}
        return out
