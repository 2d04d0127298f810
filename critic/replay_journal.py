"""The critic's replay on disk: every stored step journaled as it is stored, compacted at checkpoints.

A critic may be killed at any moment, and what it stored must survive it: a restart loses at most the
steps it had not yet acknowledged. The folder (``<checkpoint>.replay/``) holds

- ``inc-<end>.npz``: an increment, the ring slots changed since the previous one (``end``: frames ever
  written when it was saved), written at each checkpoint. Increments apply in order of ``end``, so a
  slot's later write wins; one whose every frame was overwritten since is deleted.
- ``journal-<start>.bin``: since the increment ending at ``start``, one record per ``flush``: the slots the
  steps stored since the last flush changed (each step's new frame, and the frame whose transition it
  completed) with their values, and the counters. The critic flushes before it reports its progress, and
  writes are unbuffered, so every step it has acknowledged is in the kernel and survives the process; a
  record torn by a kill inside the write fails its CRC and is dropped.

Each increment and record carries the caller's per-frame arrays (the critic's step id, epoch and group of
each frame) and counters (transitions, ...) with the replay's own, so the newest one describes the whole
replay: no other file has to be kept in step with it, and the critic's network checkpoint may be older.
"""

from __future__ import annotations

import json
import logging
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import BinaryIO

import numpy as np

from critic.replay import ReplayBuffer

log = logging.getLogger("l2c.critic")

REPLAY_COUNTERS = ("written", "head", "filled", "num_valid")
"""The replay's own counters, kept with every increment and record (``written``: frames ever written)."""
_RECORD_HEADER = struct.Struct("<II")  # payload length, CRC-32 of the payload
JOURNAL_MAX_SLOTS = 50_000
"""A journal holding this many slots is compacted into an increment, whatever the checkpoint cadence (a run
checkpointing only on exit would otherwise grow one journal without bound, and a restart would read it all)."""


def replay_arrays(replay: ReplayBuffer) -> dict[str, np.ndarray]:
    """Every per-frame array of ``replay`` by the name it has on disk."""
    out = {"reward": replay.reward, "terminated": replay.terminated, "valid": replay.valid, "next": replay.next}
    for i, segs in enumerate(replay.obs):
        for j, a in enumerate(segs):
            out[f"obs_{i}_{j}"] = a
    for i, a in enumerate(replay.actions):
        out[f"act_{i}"] = a
    if replay.agent_rewards is not None:
        out["agent_rewards"] = replay.agent_rewards
    return out


class ReplayFolderError(ValueError):
    """A replay folder that cannot be read or does not fit the replay it is loaded into; names the file."""


def _end(path: Path) -> int:
    return int(path.name.split("-")[1].split(".")[0])


def _records(path: Path) -> Iterator[bytes]:
    """The intact records of a journal, in order (reading stops at the first torn or corrupt one)."""
    data = path.read_bytes()
    at = 0
    while at + _RECORD_HEADER.size <= len(data):
        length, crc = _RECORD_HEADER.unpack_from(data, at)
        payload = data[at + _RECORD_HEADER.size:at + _RECORD_HEADER.size + length]
        if len(payload) < length or zlib.crc32(payload) != crc:
            return
        yield payload
        at += _RECORD_HEADER.size + length


def _apply_folder(folder: Path, array: Callable[[str, np.dtype, tuple[int, ...]], np.ndarray]
                  ) -> tuple[dict[str, int] | None, np.ndarray]:
    """Apply every increment, then the live journal, through ``array(name, dtype, row shape)`` (the array to
    write that name's rows into); the newest counters (None: nothing saved) and the slots the journal wrote."""
    counters: dict[str, int] | None = None
    touched: list[np.ndarray] = []
    for path in sorted(folder.glob("inc-*.npz"), key=_end):
        try:
            with np.load(path) as inc:
                slots = inc["slots"]
                for name in inc.files:
                    if name not in ("slots", "counter_names", "counter_values"):
                        values = inc[name]
                        array(name, values.dtype, values.shape[1:])[slots] = values
                counters = dict(zip(inc["counter_names"].tolist(), inc["counter_values"].tolist(), strict=True))
        except Exception as err:
            raise ReplayFolderError(f"replay increment {path} cannot be used ({type(err).__name__}: {err})") from err
    journal = folder / f"journal-{(counters or {}).get('written', 0):012d}.bin"
    if journal.exists():
        records = _records(journal)
        try:
            schema = json.loads(next(records))
            names = schema["counters"]
            columns = [(name, np.dtype(dtype), tuple(shape)) for name, dtype, shape in schema["arrays"]]
            for payload in records:
                head = np.frombuffer(payload, np.int64, count=1 + len(names))
                values = dict(zip(names, head[1:].tolist(), strict=True))
                if counters is not None and values["written"] <= counters["written"]:
                    continue
                slots = np.frombuffer(payload, np.int64, count=int(head[0]), offset=head.nbytes)
                at = head.nbytes + slots.nbytes
                for name, dtype, shape in columns:
                    rows = np.frombuffer(payload, dtype, count=len(slots) * int(np.prod(shape, dtype=np.int64)),
                                         offset=at).reshape(len(slots), *shape)
                    array(name, dtype, shape)[slots] = rows
                    at += rows.nbytes
                counters = values
                touched.append(slots)
        except StopIteration:  # killed before the schema was complete: an empty journal
            pass
        except Exception as err:
            raise ReplayFolderError(f"replay journal {journal} cannot be used ({type(err).__name__}: {err})") from err
    journal_slots = np.unique(np.concatenate(touched)) if touched else np.zeros(0, np.int64)
    return counters, journal_slots


def read_replay_folder(folder: str | Path) -> tuple[dict[str, np.ndarray], dict[str, int] | None]:
    """A saved replay's arrays (sized by the highest slot written) and newest counters, read from the files
    alone (benches and audits; a critic restores into its buffer with ``ReplayStore.load``)."""
    arrays: dict[str, np.ndarray] = {}
    counters, _ = _apply_folder(Path(folder), lambda name, dtype, shape: _Growing(name, dtype, shape, arrays))
    return arrays, counters


class _Growing:
    """An array in ``read_replay_folder`` that grows to the slots written into it."""

    def __init__(self, name: str, dtype: np.dtype, shape: tuple[int, ...], arrays: dict[str, np.ndarray]) -> None:
        self.name, self.dtype, self.shape, self.arrays = name, dtype, shape, arrays

    def __setitem__(self, slots: np.ndarray, values: np.ndarray) -> None:
        array = self.arrays.get(self.name, np.zeros((0, *self.shape), self.dtype))
        size = int(slots.max()) + 1 if len(slots) else 0
        if size > len(array):
            grown = np.zeros((size, *self.shape), self.dtype)
            grown[:len(array)] = array
            array = grown
        self.arrays[self.name] = array
        array[slots] = values


class ReplayStore:
    """``replay``'s folder on disk, with the caller's per-frame arrays ``frames`` (saved as ``frame_<name>``)."""

    def __init__(self, folder: str | Path, replay: ReplayBuffer, frames: Mapping[str, np.ndarray]) -> None:
        self.folder = Path(folder)
        self.replay = replay
        self.arrays = {**replay_arrays(replay), **{f"frame_{name}": a for name, a in frames.items()}}
        self.changed = np.zeros(replay.capacity, bool)
        """Slots changed since the last increment (what the next one saves)."""
        self.compacted = 0
        """Frames ever written when the last increment was saved (its journal is ``journal-<compacted>.bin``)."""
        self._columns = list(self.arrays.values())
        self._journal: BinaryIO | None = None
        self._unflushed: list[int] = []
        """Slots marked since the last flush."""
        self._journaled = 0
        """Slots written to the live journal."""
        self._counter_names: tuple[str, ...] = ()
        self.dropped_rows = 0
        """Frames the last ``load`` found holding values that are not finite, and dropped (``drop_non_finite``)."""

    # ------------------------------------------------------------------ reading
    def load(self) -> dict[str, int] | None:
        """Rebuild the replay and frame arrays from the folder (any episode in flight is not continued) and
        compact what the journal held; the newest counters, None when nothing was saved. ``ReplayFolderError``
        (naming the file) for a folder that cannot be read or was saved for other sizes."""
        if not self.folder.is_dir():
            return None
        replay = self.replay

        def array(name: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
            a = self.arrays.get(name)
            if a is None or a.dtype != dtype or a.shape[1:] != shape:
                here = "nothing of that name" if a is None else f"{a.dtype}{list(a.shape[1:])}"
                raise ValueError(f"{name} saved as {dtype}{list(shape)}, this replay has {here}")
            return a

        counters, journal_slots = _apply_folder(self.folder, array)
        if counters is None:
            return None
        replay.head, replay.filled = int(counters["head"]), int(counters["filled"])
        replay.num_valid = int(replay.valid[:replay.filled].sum())
        replay.rebuild_previous()
        replay.open = {}  # no stream's episode in flight is continued
        self.compacted = max((_end(p) for p in self.folder.glob("inc-*.npz")), default=0)
        poisoned = replay.drop_non_finite()
        self.dropped_rows = len(poisoned)
        if len(poisoned):  # saved before the critic refused such values, or damaged: never trained on
            log.warning("replay %s: %d frames hold values that are not finite (NaN or Inf); dropped, with the "
                        "transitions into and out of them (%d left)", self.folder, len(poisoned), replay.num_valid)
            # The whole replay as one increment: with nothing journaled it has the newest one's name, which it
            # replaces, so it must hold every slot (what the critic keeps now, the zeroed rows included).
            self.changed[:replay.filled] = True
        if len(journal_slots) or len(poisoned):  # saved as an increment, and a fresh journal started
            self.changed[journal_slots] = True
            self.compact(counters)
        return counters

    # ------------------------------------------------------------------ writing
    def mark(self, slots: Sequence[int]) -> None:
        """Note the ``slots`` a stored step changed (the next ``flush`` journals them)."""
        self._unflushed.extend(slots)

    def flush(self, counters: Mapping[str, int]) -> None:
        """Journal the slots marked since the last flush, with their values now and the ``counters`` (``written``:
        frames ever written, and the caller's own; every flush must give the same names), in one write: from
        then on they survive the process."""
        if not self._unflushed:
            return
        slots = np.fromiter(sorted(set(self._unflushed)), np.int64)  # a few slots: cheaper than np.unique
        self._unflushed.clear()
        self.changed[slots] = True
        if self._journal is None:
            self._open_journal(tuple(counters))
        values = [len(slots), *(self._counter(counters, name) for name in self._counter_names)]
        # One stream's steps since the last flush are consecutive slots: a slice is a view, no gather per column.
        rows = slice(int(slots[0]), int(slots[-1]) + 1) if slots[-1] - slots[0] + 1 == len(slots) else slots
        parts = [np.asarray(values, np.int64).tobytes(), slots.tobytes(), *(a[rows].tobytes() for a in self._columns)]
        self._write(b"".join(parts))
        self._journaled += len(slots)
        if self._journaled >= JOURNAL_MAX_SLOTS:
            self.compact(counters)

    def compact(self, counters: Mapping[str, int]) -> Path | None:
        """Save the slots changed since the last increment as one, start a new journal and delete the files it
        makes redundant (the old journal, increments overwritten since); the increment's path, if any."""
        written = self._counter(counters, "written")
        self.changed[np.asarray(self._unflushed, np.int64)] = True
        self._unflushed.clear()
        path = None
        if written > self.compacted or self.changed.any():
            self.folder.mkdir(parents=True, exist_ok=True)
            slots = np.flatnonzero(self.changed)
            names = list(REPLAY_COUNTERS) + [n for n in counters if n not in REPLAY_COUNTERS]
            path = self.folder / f"inc-{written:012d}.npz"
            tmp = self.folder / f"inc-{written:012d}.tmp.npz"
            np.savez(tmp, slots=slots, counter_names=np.array(names),
                     counter_values=np.array([self._counter(counters, n) for n in names], np.int64),
                     **{name: a[slots] for name, a in self.arrays.items()})
            tmp.replace(path)
            self.changed[:] = False
        self.close()
        self.compacted = written
        for old in self.folder.glob("journal-*.bin"):
            if _end(old) != written:
                old.unlink()
        for old in self.folder.glob("inc-*.npz"):
            if _end(old) <= written - self.replay.capacity:
                old.unlink()
        return path

    def close(self) -> None:
        """Close the journal (a later ``flush`` opens it again); what was marked since the last flush is not kept."""
        if self._journal is not None:
            self._journal.close()
            self._journal = None
            self._journaled = 0

    def _counter(self, counters: Mapping[str, int], name: str) -> int:
        if name in counters:
            return int(counters[name])
        return int(getattr(self.replay, name))  # head, filled, num_valid

    def _open_journal(self, names: tuple[str, ...]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        self._counter_names = tuple(REPLAY_COUNTERS) + tuple(n for n in names if n not in REPLAY_COUNTERS)
        self._journal = open(self.folder / f"journal-{self.compacted:012d}.bin", "wb", buffering=0)  # noqa: SIM115
        schema = {"counters": list(self._counter_names),
                  "arrays": [[name, a.dtype.str, list(a.shape[1:])] for name, a in self.arrays.items()]}
        self._write(json.dumps(schema).encode())

    def _write(self, payload: bytes) -> None:
        self._journal.write(_RECORD_HEADER.pack(len(payload), zlib.crc32(payload)) + payload)
