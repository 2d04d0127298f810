"""The supervisor's view of an ``l2c up`` run: env steps and episodes from the simulators' outcomes, the roles'
metrics and byte counts, the latest evaluation, and the live status table drawn from them."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import threading
import time
from pathlib import Path

from rich.console import Group
from rich.table import Table

from common.tally import EpisodeTally
from deploy.orchestrate.supervisor import RoleProcess
from deploy.report.metrics import EpisodeLog, MetricsWriter
from protocol.bus import BadInputLog, Received
from protocol.meter import BandwidthMeter, TrafficTotals
from protocol.schemas import MetricsMessage, OutcomeMessage, TrafficMessage
from protocol.trust import Refusal, metrics_problem

log = logging.getLogger("l2c.up")


class RunWatcher:
    """The supervisor's view of the run: env steps and episodes from outcomes, roles' metrics and traffic."""

    def __init__(self, folder: Path, run: str) -> None:
        self.traffic = TrafficTotals(run)
        """Key -> (bytes, messages), as each key's sender reported them (``TrafficMessage``)."""
        self.env_steps = 0
        self.started_steps = 0
        self.started_episodes = 0
        """Episodes the run's earlier parts finished (a resumed run): ``episodes.csv`` holds them, and this part's."""
        self._last_outcome: dict[int, tuple[int, int]] = {}  # per rollout group: its last (step, episode)
        self.tally = EpisodeTally(window=50)
        self.metrics: dict[str, float] = {}
        self.last_eval: dict | None = None
        self.started = time.monotonic()
        self._lock = threading.Lock()
        self._episodes = EpisodeLog(folder)
        self._metrics = MetricsWriter(folder)

    @property
    def episodes(self) -> int:
        """Episodes this part of the run finished."""
        return self.tally.episodes

    @property
    def run_episodes(self) -> int:
        """Episodes the whole run finished, a resumed run's earlier parts included."""
        return self.started_episodes + self.tally.episodes

    def on_outcome(self, outcome: OutcomeMessage, group: int = 0) -> None:
        """An outcome of rollout ``group`` (env steps count every group's)."""
        with self._lock:
            last = self._last_outcome.get(group)
            if last is not None and outcome.step <= last[0] \
                    and not (outcome.episode_start and outcome.episode != last[1]):
                return  # republished by the simulator while it waits for commands: seen already
            self._last_outcome[group] = (outcome.step, outcome.episode)
            if outcome.episode_start:
                self.tally.start(group)
                return
            self.env_steps += 1
            finished = self.tally.step(outcome.reward, outcome.terminated or outcome.truncated, outcome.success,
                                       stream=group, reason=outcome.reason)
            if finished is not None:
                self._episodes.write(self.env_steps, outcome.episode, finished, group)

    def on_metrics(self, message: MetricsMessage, source: str) -> None:
        """Figures of ``source`` (who sent them, as their key says: ``Received.sender``, never a field of theirs)."""
        with self._lock:
            self.metrics.update(message.values)
            if message.values:  # step: the env steps seen so far, as in l2c train's rows
                self._metrics.write(self.env_steps, source, message.values)

    def on_traffic(self, message: TrafficMessage, source: str) -> Refusal | None:
        """``source``'s byte counts per topic; refused (and returned) if it names topics of another role."""
        with self._lock:
            return self.traffic.add(source, message.sent)

    def on_report(self, received: Received, bad: BadInputLog) -> None:
        """A message of the roles' metrics-and-traffic inbox, believed as coming from the owner of its key: a report
        of another role's topics, or figures under another role's names, is refused and counted in ``bad``."""
        if isinstance(received.message, TrafficMessage):
            refusal = self.on_traffic(received.message, received.sender)
        elif (refusal := metrics_problem(received.key, received.message.values)) is None:
            self.on_metrics(received.message, received.sender)
        if refusal is not None:
            bad.refuse(received.key, refusal.reason, refusal.detail)

    def on_eval(self, entry: dict) -> None:
        """An evaluation of the agents' checkpoints (deploy.orchestrate.in_run_eval) into metrics.csv and the status."""
        with self._lock:
            self.last_eval = entry
            self._metrics.write(int(entry["env_step"]), "eval",
                                {name: value for name, value in entry.items() if "/" in name})

    def meter(self) -> BandwidthMeter:
        with self._lock:
            return self.traffic.meter(self.env_steps)

    def steps_per_s(self) -> float:
        return (self.env_steps - self.started_steps) / max(time.monotonic() - self.started, 1e-9)

    def status(self, roles: list[RoleProcess]) -> Group:
        with self._lock:
            recent = self.tally.means()
            success, returns = recent.get("success_rate", 0.0), recent.get("episode_return", 0.0)
            metrics = dict(self.metrics)
        summary = Table(title="l2c up", show_header=False)
        summary.add_row("env steps", f"{self.env_steps:,}  ({self.steps_per_s():.1f}/s)")
        summary.add_row("episodes", f"{self.episodes:,}  success {success:.0%} / return {returns:.1f} "
                        f"(last {len(self.tally.recent)})")
        if self.last_eval is not None:
            summary.add_row(f"eval at {self.last_eval['env_step']:,}", _eval_text(self.last_eval))
        for name in ("critic/critic_loss", "critic/q_mean", "critic/replay_size"):
            if name in metrics:
                summary.add_row(name, f"{metrics[name]:.4g}")
        figures = self.meter().summary()
        summary.add_row("network", f"{figures['network_bytes_per_step']:,.0f} B/step")
        summary.add_row("onboard", f"{figures['onboard_bytes_per_step']:,.0f} B/step")
        processes = Table(title="roles")
        for column in ("role", "pid", "state", "restarts"):
            processes.add_column(column)
        for role in roles:
            state = "running" if role.running else ("finished" if role.finished else "stopped")
            processes.add_row(role.name, str(role.process.pid if role.process else "-"), state, str(role.restarts))
        return Group(summary, processes)

    def go_on_from_earlier_parts(self, folder: Path) -> None:
        """A resumed run: env steps, episodes and bytes count on from its earlier parts (``earlier_parts``)."""
        steps, episodes, sent = earlier_parts(folder)
        self.env_steps = self.started_steps = steps
        self.started_episodes = episodes
        self.traffic.carry(sent)

    def close(self) -> None:
        self._episodes.close()
        self._metrics.close()


def earlier_parts(folder: Path) -> tuple[int, int, dict[str, tuple[int, int]]]:
    """What a resumed run's earlier parts left: (env steps, episodes, key -> (bytes, messages) sent). Env steps are
    the last summary's count or the last finished episode's, episodes the rows of episodes.csv, the bytes the
    totals of the last bandwidth report."""
    steps = 0
    summary = folder / "report" / "summary.json"
    if summary.exists():
        with contextlib.suppress(ValueError, KeyError, TypeError):
            steps = int(json.loads(summary.read_text())["env_steps"])
    rows: list[dict[str, str]] = []
    if (episodes := folder / "episodes.csv").exists():
        with open(episodes) as f:
            rows = list(csv.DictReader(f))
    if rows:
        steps = max(steps, int(rows[-1]["env_step"]))
    sent: dict[str, tuple[int, int]] = {}
    if (report := folder / "report" / "bandwidth.json").exists():
        try:
            sent = {key: (int(t["total_bytes"]), int(t["messages"]))
                    for key, t in json.loads(report.read_text())["topics"].items()}
        except (ValueError, KeyError, TypeError):
            log.warning("%s cannot be read: the report counts only this part's bytes", report)
    return steps, len(rows), sent


def _eval_text(entry: dict) -> str:
    if "eval/success_rate" not in entry:
        return f"return {entry.get('eval/mean_return', float('nan')):.1f}"
    text = (f"success {entry['eval/success_rate']:.0%} [{entry['eval/success_rate_ci95_low']:.0%}-"
            f"{entry['eval/success_rate_ci95_high']:.0%}] ({entry['episodes']} episodes)")
    if "eval_zero_messages/success_rate" in entry:
        text += f", messages zeroed {entry['eval_zero_messages/success_rate']:.0%}"
    return text
