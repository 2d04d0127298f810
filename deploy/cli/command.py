"""What a subcommand of ``l2c`` gives the entry point: one small typed record per command module."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Command:
    """A subcommand: its Config dataclass (whose field docstrings become its flags) and what runs it."""

    config: type
    """The dataclass the flags, ``--config FILE`` and the preset fill in."""

    run: Callable[[Any], int]
    """Runs the command with its Config; returns the exit status."""

    preset_section: tuple[str, ...] | None = None
    """Where ``--preset`` puts the learning settings in ``config`` (``("train",)`` for ``config.train``), or None
    for a command that takes no preset."""

    positionals: tuple[tuple[str, str], ...] = ()
    """(field name, help) of the positional arguments, each also a field of ``config``."""

    resolve: Callable[[Any, set[str], bool], Any] | None = None
    """Turns the parsed Config into the one to run, given the flags that were set and whether a --config file or a
    preset was named (``l2c up --resume`` reads the run's saved config here); raises ValueError naming a flag."""

    read_config: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    """Maps the values of a ``--config`` file before they are built, or None: a file written before the learning
    settings were split from the serial run's (2026-12-20) reads as it would be written now."""

    @property
    def takes_preset(self) -> bool:
        return self.preset_section is not None
