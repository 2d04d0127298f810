"""The run folder's figures, written the same way by ``l2c up`` and ``l2c train``.

- ``metrics.csv``: long format, columns ``step,source,name,value,wall_time``: ``step`` is
  env steps (transitions) so far, ``source`` the process that measured it (``train`` for the
  serial trainer; ``sim``, ``critic``, ``uav1``, ... under ``l2c up``: the owner of the key the
  figures came on, which may name only its own figures, ``protocol.trust.metrics_problem``),
  ``name`` a fixed metric name, ``wall_time`` Unix seconds. Update figures (losses, step sizes, gradient
  norms) are means over the updates since the source's previous row; counters and gauges
  are their current value; ``train/*`` are means over the last 20 episodes.
- ``episodes.csv``: one row per finished training episode,
  ``env_step,episode,return,length,success,reason,group`` (group: the rollout group it ran in).
- ``tb/``: the same scalars as TensorBoard events, if tensorboard is installed.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

from common.tally import Episode

METRICS_COLUMNS = ["step", "source", "name", "value", "wall_time"]
EPISODES_COLUMNS = ["env_step", "episode", "return", "length", "success", "reason", "group"]
"""``group``: the rollout group (simulator) the episode ran in, last so that files of before it still append."""


def _open_csv(path: Path, columns: list[str]):  # noqa: ANN202
    path.parent.mkdir(parents=True, exist_ok=True)
    file = open(path, "a", newline="")  # noqa: SIM115
    writer = csv.writer(file)
    if file.tell() == 0:
        writer.writerow(columns)
    return file, writer


class ScalarEvents:
    """TensorBoard event files of scalars, written with the tensorboard package alone: torch's SummaryWriter
    would make every process that keeps metrics (the supervisor of ``l2c up`` among them) import torch, ~220 MB."""

    def __init__(self, folder: Path) -> None:
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = Event, Summary
        self._writer = EventFileWriter(str(folder))

    @classmethod
    def open(cls, folder: Path) -> ScalarEvents | None:
        """The writer, or None where tensorboard is not installed."""
        try:
            return cls(folder)
        except ImportError:
            return None

    def add(self, step: int, wall_time: float, values: dict[str, float]) -> None:
        summary = self._summary(value=[self._summary.Value(tag=k, simple_value=float(v)) for k, v in values.items()])
        self._writer.add_event(self._event(wall_time=wall_time, step=int(step), summary=summary))

    def close(self) -> None:
        self._writer.close()


class MetricsWriter:
    """``metrics.csv`` (and TensorBoard) of a run folder; see the module docstring for the columns."""

    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.path = Path(run_dir) / "metrics.csv"
        self.file, self.csv = _open_csv(self.path, METRICS_COLUMNS)
        self.tb = ScalarEvents.open(Path(run_dir) / "tb") if tensorboard else None

    def write(self, step: int, source: str, values: dict[str, float]) -> None:
        t = time.time()
        for k, v in values.items():
            self.csv.writerow([step, source, k, f"{float(v):.6g}", f"{t:.3f}"])
        if self.tb is not None:
            self.tb.add(step, t, values)
        self.file.flush()

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


class EpisodeLog:
    """``episodes.csv`` of a run folder: one row per finished episode."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / "episodes.csv"
        self.file, self.csv = _open_csv(self.path, EPISODES_COLUMNS)

    def write(self, env_step: int, episode: int, finished: Episode, group: int = 0) -> None:
        self.csv.writerow([env_step, episode, f"{finished.ret:.3f}", finished.length, int(finished.success),
                           finished.reason or "", group])
        self.file.flush()

    def close(self) -> None:
        self.file.close()
