"""``l2c``: one command line for every role.

Each subcommand lives in a module that exports ``Config`` (a dataclass with a
docstring per field: those become the flags and their help) and
``run(config) -> int``. Modules are imported only when their subcommand runs,
so ``l2c --help`` stays fast and a role never loads another role's code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from deploy import presets
from deploy.config import ConfigError, add_arguments, from_args, load_toml

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "up": ("deploy.up_command", "start every role of a run on this machine (supervised), with a live status"),
    "train": ("deploy.train_command", "train in one process (the serial trainer) on the urban task"),
    "sim": ("deploy.sim_command", "run the simulator node on the bus"),
    "agent": ("deploy.agent_command", "run one agent's node on the bus (encoder, actor, image buffer)"),
    "critic": ("deploy.critic_command", "run the central critic's node on the bus (critic, replay buffer)"),
    "router": ("deploy.router_command", "a Zenoh router (for roles on several hosts), no zenohd needed"),
    "eval": ("deploy.eval_command", "evaluate a trained team (l2c up or l2c train run): success with its interval, "
             "message ablations, videos"),
    "sweep": ("deploy.sweep", "train seeds x presets (serial, resumable); curves and final success with 95% intervals"),
    "bw": ("deploy.bw_command", "live bandwidth per topic of a running system, and an end-of-run report"),
    "smoke": ("deploy.smoke_command", "bus smoke test: every message type over loopback Zenoh"),
    "secure": ("deploy.secure_command", "per-run certificates (mTLS) and access-control configs for roles started "
               "by hand"),
}
"""name -> (module, one-line help)."""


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
    for name, (module_name, summary) in SUBCOMMANDS.items():
        sub = commands.add_parser(name, help=summary, description=summary)
        if name == chosen:
            module = importlib.import_module(module_name)
            sub.add_argument("--config", metavar="FILE", default=None,
                             help="TOML file with values for the flags below; flags override it")
            defaults = None
            if hasattr(module, "PRESET_SECTION"):
                sub.add_argument("--preset", metavar="NAME", default=None,
                                 help=f"learning preset deploy/presets/NAME.toml ({', '.join(presets.names())}), under "
                                 f"--config and the flags (default: {presets.COMMANDS_DEFAULT})")
                # the help shows what a run without --preset gets
                defaults = from_args(module.Config, argparse.Namespace(),
                                     _preset_base(module, presets.COMMANDS_DEFAULT))
            for name, text in getattr(module, "POSITIONALS", ()):
                sub.add_argument(name, nargs="?", default=argparse.SUPPRESS, help=text)
            add_arguments(sub, module.Config, defaults=defaults, hidden=frozenset(getattr(module, "NOT_USED", {})))
            sub.set_defaults(func=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    module, config = command_config(argv)
    return int(module.run(config) or 0)


def command_config(argv: Sequence[str]) -> tuple[Any, Any]:
    """The chosen command's module and the Config its flags, --config file and preset make (exits with a message
    naming the flag on a bad one)."""
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    module = args.func
    del args.log_level
    given = {k for k in vars(args) if k not in ("config", "command", "func", "preset")}
    from_file_or_preset = bool(getattr(args, "config", None) or getattr(args, "preset", None))
    try:
        base = None
        if hasattr(module, "PRESET_SECTION"):
            base = _preset_base(module, args.preset or presets.COMMANDS_DEFAULT)
            del args.preset
        _refuse_not_used(module, given, load_toml(args.config) if getattr(args, "config", None) else {})
        config = from_args(module.Config, args, base)
        if hasattr(module, "resolve"):  # e.g. l2c up --resume: the run's saved config, flags checked against it
            config = module.resolve(config, given, from_file_or_preset)
    except (ConfigError, ValueError) as err:
        parser.exit(2, f"l2c {args.command}: error: {err}\n")
    return module, config


def _preset_base(module: object, name: str) -> dict:
    """Preset ``name``'s values, nested where ``module``'s Config keeps its TrainConfig."""
    base = presets.values(name)
    for part in reversed(module.PRESET_SECTION):
        base = {part: base}
    return base


def _refuse_not_used(module: object, given: set[str], from_file: dict) -> None:
    """A field this command does not use (``module.NOT_USED``), set by a flag or the --config file: say which
    and what to use instead, rather than run without it."""
    not_used: dict[str, str] = getattr(module, "NOT_USED", {})
    named = sorted((given | set(_dotted(from_file))) & set(not_used))
    if named:
        raise ConfigError("; ".join(f"--{n.replace('.', '-').replace('_', '-')} is not used here: {not_used[n]}"
                                    for n in named))


def _dotted(table: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in table.items():
        out += _dotted(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"]
    return out


if __name__ == "__main__":
    sys.exit(main())
