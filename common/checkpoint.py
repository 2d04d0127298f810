"""Checkpoint files, written atomically (a crash mid-save never leaves a torn checkpoint) and
read without running code: ``torch.load(weights_only=True)`` with only the numpy types our
checkpoints hold allowed, so a file planted in a run folder cannot execute anything.

A checkpoint also records the layout it was made for (``layout_record``); a role refuses
one made for other sizes (``checkpoint_problem``) and then never overwrites it.

A role may also keep its last few saves, each named by the transitions it was saved at
(``<stem>@<transitions>.pt`` beside ``<stem>.pt``, which is a hard link to the newest): the agents
do, so that the team's checkpoints of one step exist on disk, though each agent saves at its own
moment (``kept_checkpoints``; ``deploy.build.policies`` evaluates the newest such set).
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

KEPT_MARK = "@"
"""Between a checkpoint's stem and the transitions of a kept save (no role id may hold it: ``NAME_PATTERN``)."""
KEPT_SAVES = 2
"""How many saves a role that keeps them keeps (the agents: a team's set of one step exists though one agent has
saved the next step already and the other not yet)."""


def kept_path(path: str | Path, transitions: int) -> Path:
    """Where the save of ``path`` made after ``transitions`` transitions is kept: ``<stem>@<transitions>.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}{KEPT_MARK}{int(transitions)}{path.suffix}")


def kept_checkpoints(path: str | Path) -> dict[int, Path]:
    """The kept saves of ``path`` by their transitions (none for a checkpoint written before saves were kept)."""
    path = Path(path)
    found = {}
    for kept in path.parent.glob(f"{glob.escape(path.stem + KEPT_MARK)}*{path.suffix}"):
        tail = kept.stem[len(path.stem) + len(KEPT_MARK):]
        if tail.isdigit():
            found[int(tail)] = kept
    return found


ARRAY_AS_TENSOR_BYTES = 64 * 1024
"""numpy arrays of at least this many bytes are saved as tensors and read back as arrays (``_arrays_as_tensors``):
``torch.save`` pickles an array's bytes through several copies, so saving an agent's 750 warm-up images (21 MB)
took 129 MB more memory while it lasted and loading them 109 MB, where a tensor's storage goes to and comes from the
file as it is (under 1 MB)."""

_ARRAY = "numpy_array_as_tensor"
"""The one key of the dict that stands for a numpy array in a saved state."""

_TENSOR_DTYPES = frozenset(np.dtype(name) for name in ("bool", "uint8", "int8", "int16", "int32", "int64", "float16",
                                                        "float32", "float64"))


def _arrays_as_tensors(tree: Any) -> Any:
    """``tree`` (nested dicts, lists, tuples) with every large numpy array as ``{_ARRAY: tensor}`` (no copy)."""
    if isinstance(tree, np.ndarray) and tree.nbytes >= ARRAY_AS_TENSOR_BYTES and tree.dtype in _TENSOR_DTYPES:
        import torch

        return {_ARRAY: torch.from_numpy(np.require(tree, requirements=["C", "W"]))}
    if isinstance(tree, dict):
        return type(tree)((k, _arrays_as_tensors(v)) for k, v in tree.items())
    if isinstance(tree, list | tuple):
        return type(tree)(_arrays_as_tensors(v) for v in tree)
    return tree


def _tensors_as_arrays(tree: Any) -> Any:
    """The inverse of ``_arrays_as_tensors`` (the arrays share the loaded tensors' memory)."""
    if isinstance(tree, dict):
        if len(tree) == 1 and _ARRAY in tree:
            return tree[_ARRAY].numpy()
        return type(tree)((k, _tensors_as_arrays(v)) for k, v in tree.items())
    if isinstance(tree, list | tuple):
        return type(tree)(_tensors_as_arrays(v) for v in tree)
    return tree


def _write(path: Path, state: dict[str, Any]) -> None:
    import torch  # here, not at the top: the supervisor reads this module's names and runs no torch

    tmp = path.with_suffix(".tmp")
    torch.save(_arrays_as_tensors(state), tmp)
    tmp.replace(path)


def link_or_copy(source: Path, path: Path) -> None:
    """``path`` becomes the file ``source`` is, atomically (a hard link, or a copy where links fail)."""
    tmp = path.with_suffix(".tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(source, tmp)
    except OSError:
        shutil.copyfile(source, tmp)
    tmp.replace(path)


def save_checkpoint(path: str | Path, state: dict[str, Any], keep: int = 0) -> Path:
    """Write ``state`` with ``torch.save`` to a temporary file beside ``path``, then rename it. ``keep`` > 0: the
    state is saved as ``kept_path(path, state["transitions"])``, ``path`` is made a hard link to it (the same
    bytes, written once), and only the ``keep`` newest kept saves stay. Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if keep <= 0:
        _write(path, state)
        return path
    kept = kept_path(path, state["transitions"])
    _write(kept, state)
    link_or_copy(kept, path)
    for _, old in sorted(kept_checkpoints(path).items())[:-keep]:
        if old != kept:
            old.unlink(missing_ok=True)
    return path


class CheckpointError(Exception):
    """A checkpoint that cannot be used (truncated, corrupt, or of another run's sizes); names the file."""


FATAL_EXIT = 78
"""Exit code of a role that would fail the same way on every restart (EX_CONFIG), a ``CheckpointError`` for one:
the supervisor does not restart it."""


def _numpy_globals() -> list[Any]:
    """What pickled numpy arrays and RNG states need, and nothing that can run code."""
    reconstruct = np._core.multiarray._reconstruct if hasattr(np, "_core") else np.core.multiarray._reconstruct
    dtypes = [type(np.dtype(name)) for name in ("uint8", "int8", "int16", "int32", "int64", "uint16", "uint32",
                                                 "uint64", "float16", "float32", "float64", "bool")]
    return [reconstruct, np.ndarray, np.dtype, np.random.PCG64, bytes, *dtypes,
            np._core.multiarray.scalar if hasattr(np, "_core") else np.core.multiarray.scalar]


def safe_load(path: str | Path) -> Any:
    """``torch.load`` that cannot run code (weights_only) but reads our numpy arrays (pickled, or saved as tensors:
    ``ARRAY_AS_TENSOR_BYTES``) and RNG states."""
    import torch
    with torch.serialization.safe_globals(_numpy_globals()):
        return _tensors_as_arrays(torch.load(path, weights_only=True, map_location="cpu"))


def load_checkpoint(path: str | Path | None) -> dict[str, Any] | None:
    """The state saved at ``path``, or None when there is no path or no file; ``CheckpointError`` if unreadable."""
    if not path or not Path(path).exists():
        return None
    try:
        state = safe_load(path)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(state).__name__}, not a saved state")
    return state


def restore(path: str | Path | None, apply: Callable[[dict[str, Any]], None]) -> dict[str, Any] | None:
    """Load the checkpoint at ``path`` and ``apply`` it; any failure (a foreign file: other sizes,
    missing entries) becomes one ``CheckpointError`` that names the file. None when there is none."""
    state = load_checkpoint(path)
    if state is None:
        return None
    try:
        apply(state)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} does not fit this run ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''})") from err
    return state


def layout_record(layout: Any) -> dict[str, Any]:
    """A layout dataclass (``protocol.layout.AgentLayout``) as plain values for a checkpoint. A field marked
    ``omitted_at_default`` is left out while it holds its default: it came after checkpoints were written, and
    theirs, which lack it, still fit a layout that does not use it."""
    record = dataclasses.asdict(layout)
    for f in dataclasses.fields(layout):
        if f.metadata.get("omitted_at_default") and record[f.name] == f.default:
            del record[f.name]
    return {k: list(v) if isinstance(v, tuple) else v for k, v in record.items()}


def checkpoint_problem(saved: Any, current: Any) -> str | None:
    """Why a checkpoint made for layout(s) ``saved`` does not fit ``current`` (None: it fits;
    a checkpoint without a record is judged by its tensors' shapes when loaded)."""
    if saved is None or saved == current:
        return None
    return f"made for {saved}, this run has {current}"


class CheckpointFile:
    """One role's checkpoint file: resumed from if there is one, saved over atomically, and once refused (it cannot
    be read, or was made for other spaces or layouts) neither loaded nor ever overwritten: the role exits with the
    ``CheckpointError`` (code 78, no restart) and the file stays for a person to look at."""

    def __init__(self, path: str | Path | None, keep: int = 0) -> None:
        self.path = str(path or "")
        self.refused = False
        self.keep = keep
        """Also keep the last ``keep`` saves, by the state's ``transitions`` (``save_checkpoint``); 0: none."""

    @property
    def writable(self) -> bool:
        """A path is set and what is there was not refused."""
        return bool(self.path) and not self.refused

    @contextlib.contextmanager
    def judging(self) -> Iterator[None]:
        """A ``CheckpointError`` raised inside (reading the file, or what is saved beside it) refuses the file."""
        try:
            yield
        except CheckpointError:
            self.refused = True
            raise

    def load(self, apply: Callable[[dict[str, Any]], None]) -> dict[str, Any] | None:
        """``restore`` the file into the role (``apply``); None when there is none."""
        with self.judging():
            return restore(self.path, apply)

    def save(self, state: dict[str, Any]) -> Path | None:
        """Write ``state`` unless there is no path or the file was refused (then None)."""
        return save_checkpoint(self.path, state, self.keep) if self.writable else None
