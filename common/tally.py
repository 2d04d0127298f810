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


class EpisodeTally:
    """The episode in flight (return and length so far) and the finished ones.

    ``step`` adds one transition's reward; when the episode ends it returns the finished
    ``Episode`` and starts the next. Means are over the last ``window`` episodes.
    """

    def __init__(self, window: int = 20) -> None:
        self.ret = 0.0
        self.length = 0
        self.episodes = 0
        self.successes = 0
        self.last: Episode | None = None
        self.recent: deque[Episode] = deque(maxlen=window)

    def start(self) -> None:
        """A new episode begins (a reset, or a break in the data: what was in flight is dropped)."""
        self.ret, self.length = 0.0, 0

    def step(self, reward: float, ended: bool = False, success: bool = False) -> Episode | None:
        self.ret += float(reward)
        self.length += 1
        if not ended:
            return None
        episode = Episode(self.ret, self.length, bool(success))
        self.episodes += 1
        self.successes += episode.success
        self.recent.append(episode)
        self.last = episode
        self.start()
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
