"""``l2c``: one command line for every role.

Each subcommand is a module of this package that exports ``COMMAND``, a ``deploy.cli.command.Command``: its
Config dataclass (a docstring per field: those become the flags and their help) and its ``run``. Modules are
imported only when their subcommand runs, so ``l2c --help`` stays fast and a role never loads another role's
code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from deploy.build import presets
from deploy.cli.command import Command
from deploy.config import ConfigError, add_arguments, from_args

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "up": ("deploy.cli.up", "start every role of a run on this machine (supervised), with a live status"),
    "train": ("deploy.cli.train", "train in one process (the serial trainer) on the urban task"),
    "sim": ("deploy.cli.sim", "run the simulator node on the bus"),
    "agent": ("deploy.cli.agent", "run one agent's node on the bus (encoder, actor, image buffer)"),
    "critic": ("deploy.cli.critic", "run the central critic's node on the bus (critic, replay buffer)"),
    "router": ("deploy.cli.router", "a Zenoh router (for roles on several hosts), no zenohd needed"),
    "eval": ("deploy.cli.evaluate", "evaluate a trained team (l2c up or l2c train run): success with its interval, "
             "message ablations, videos"),
    "sweep": ("deploy.cli.sweep", "train seeds x presets (serial, resumable); curves and final success with 95% "
              "intervals"),
    "bw": ("deploy.cli.bw", "live bandwidth per topic of a running system, and an end-of-run report"),
    "smoke": ("deploy.cli.smoke", "bus smoke test: every message type over loopback Zenoh"),
    "secure": ("deploy.cli.secure", "per-run certificates (mTLS) and access-control configs for roles started "
               "by hand"),
}
"""name -> (module exporting COMMAND, one-line help)."""


def load_command(name: str) -> Command:
    """The ``COMMAND`` of subcommand ``name`` (imports its module)."""
    command = importlib.import_module(SUBCOMMANDS[name][0]).COMMAND
    if not isinstance(command, Command):
        raise TypeError(f"{SUBCOMMANDS[name][0]}.COMMAND is not a deploy.cli.command.Command")
    return command


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="l2c",
        description="learn2comm: robots that learn what to say to each other. "
        "Run `l2c COMMAND --help` for the flags of a command.",
    )
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="logging verbosity (default: INFO)")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # Only the chosen subcommand's module is imported (its flags come from its Config).
    chosen = next((a for a in argv if a in SUBCOMMANDS), None)
    for name, (_, summary) in SUBCOMMANDS.items():
        # argparse %-formats every help text: a literal % must be doubled
        sub = commands.add_parser(name, help=summary.replace("%", "%%"), description=summary)
        if name == chosen:
            command = load_command(name)
            _add_command_arguments(sub, command)
            sub.set_defaults(chosen_command=command)
    return parser


def _add_command_arguments(sub: argparse.ArgumentParser, command: Command) -> None:
    sub.add_argument("--config", metavar="FILE", default=None,
                     help="TOML file with values for the flags below; flags override it")
    defaults = None
    if command.takes_preset:
        sub.add_argument("--preset", metavar="NAME", default=None,
                         help=f"learning preset deploy/build/presets/NAME.toml ({', '.join(presets.names())}): the "
                         f"--train-* values, under --config and the flags (default: {presets.COMMANDS_DEFAULT})")
        # the help shows what a run without --preset gets
        defaults = from_args(command.config, argparse.Namespace(), _preset_base(command, presets.COMMANDS_DEFAULT))
    for name, text in command.positionals:
        sub.add_argument(name, nargs="?", default=argparse.SUPPRESS, help=text)
    add_arguments(sub, command.config, defaults=defaults)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command, config = command_config(argv)
    return int(command.run(config) or 0)


def command_config(argv: Sequence[str]) -> tuple[Command, Any]:
    """The chosen command and the Config its flags, --config file and preset make (exits with a message naming
    the flag on a bad one)."""
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    name, command = args.command, args.chosen_command
    for parsed_only in ("log_level", "command", "chosen_command"):
        delattr(args, parsed_only)
    preset_name = getattr(args, "preset", None)
    if command.takes_preset:
        del args.preset
    given = {k for k in vars(args) if k != "config"}
    from_file_or_preset = bool(args.config or preset_name)
    try:
        base = _preset_base(command, preset_name or presets.COMMANDS_DEFAULT) if command.takes_preset else None
        config = from_args(command.config, args, base, command.read_config)
        if command.resolve is not None:
            config = command.resolve(config, given, from_file_or_preset)
    except (ConfigError, ValueError) as err:
        parser.exit(2, f"l2c {name}: error: {err}\n")
    return command, config


def _preset_base(command: Command, name: str) -> dict:
    """Preset ``name``'s values, nested where the command's Config keeps its learning settings."""
    base = presets.values(name)
    for part in reversed(command.preset_section or ()):
        base = {part: base}
    return base


if __name__ == "__main__":
    sys.exit(main())
