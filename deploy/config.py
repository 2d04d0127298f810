"""Config dataclasses <-> command-line flags and TOML files.

Each role has one dataclass with a docstring under every field; this module
turns it into argparse flags whose help is that docstring, loads a TOML file
(refusing keys it does not know), applies flags over the file over the
defaults, lets the dataclass validate itself (``__post_init__`` raises
``ValueError`` naming the field), and writes the result next to the run.

Precedence: dataclass defaults < ``--config FILE`` < flags.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import tomllib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

C = TypeVar("C")


class ConfigError(ValueError):
    """A config file or value that cannot be used; the message names it."""


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (and its bases)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, following in zip(body, body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(following.value.value)
    return docs


def _fields(cls: type) -> list[tuple[dataclasses.Field[Any], Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.init]


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _scalar_type(tp: Any) -> tuple[Any, bool, bool]:
    """(element type, is_list, is_optional) of a field annotation."""
    optional = False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        tp = args[0] if len(args) == 1 else str
        origin = typing.get_origin(tp)
    if origin in (list, tuple):
        return typing.get_args(tp)[0], True, optional
    if origin is typing.Literal:
        return type(typing.get_args(tp)[0]), False, optional
    return tp, False, optional


def _flag(path: tuple[str, ...]) -> str:
    return "--" + "-".join(p.replace("_", "-") for p in path)


def add_arguments(parser: argparse.ArgumentParser, cls: type, path: tuple[str, ...] = (),
                  description: str | None = None, defaults: Any = None) -> None:
    """One flag per field (a nested dataclass becomes a group of prefixed flags).

    ``defaults`` is the nested section's default instance (its parent's default_factory),
    whose values the help shows, rather than the section class's own defaults."""
    docs = field_docs(cls)
    group: Any = parser.add_argument_group(f"--{'-'.join(path)}-* ({'.'.join(path)})", description) if path else parser
    for f, tp in _fields(cls):
        here = (*path, f.name)
        if _is_dataclass_type(tp):
            nested = getattr(defaults, f.name) if defaults is not None else _default_of(f)
            add_arguments(parser, tp, here, docs.get(f.name), nested)
            continue
        default = getattr(defaults, f.name) if defaults is not None else _default_of(f)
        help_text = docs.get(f.name, "")
        help_text += f" (default: {default!r})" if help_text else f"default: {default!r}"
        help_text = help_text.replace("%", "%%")
        dest = ".".join(here)
        elem, is_list, optional = _scalar_type(tp)
        choices = typing.get_args(tp) if typing.get_origin(tp) is typing.Literal else None
        if elem is bool and not is_list:
            group.add_argument(
                _flag(here), dest=dest, action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS, help=help_text,
            )
        else:
            group.add_argument(
                _flag(here), dest=dest, type=_parser_for(elem, optional),
                nargs="*" if is_list else None, choices=choices,
                default=argparse.SUPPRESS, help=help_text, metavar=elem.__name__.upper(),
            )


def _parser_for(elem: Any, optional: bool) -> Any:
    def parse(text: str) -> Any:
        if optional and text.lower() in ("none", ""):
            return None
        return elem(text)

    parse.__name__ = getattr(elem, "__name__", "value")
    return parse


def _default_of(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _unflatten(flat: dict[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = tree
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def build(cls: type[C], values: dict[str, Any], where: str = "") -> C:
    """Instantiate ``cls`` from a nested dict, naming any unknown or invalid key."""
    known = {f.name: tp for f, tp in _fields(cls)}
    fields_by_name = {f.name: f for f, _ in _fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(where + k for k in unknown)}; "
                          f"known: {', '.join(sorted(known))}")
    kwargs = {}
    for name, value in values.items():
        tp = known[name]
        if _is_dataclass_type(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}{name} must be a table of {tp.__name__} fields")
            # Unset keys keep the section's default instance values (its default_factory), not the class's.
            section_default = _default_of(fields_by_name[name])
            base = _customised(section_default, tp) if section_default is not None else {}
            kwargs[name] = build(tp, _merge(base, value), f"{where}{name}.")
        else:
            kwargs[name] = _coerce(f"{where}{name}", value, tp)
    try:
        return cls(**kwargs)
    except ValueError as err:
        raise ConfigError(f"{where or cls.__name__ + ': '}{err}") from err


def _customised(section_default: Any, cls: type) -> dict[str, Any]:
    """The values where a section's default instance differs from ``cls()``: only those are merged under
    the given keys. Values a class derives in ``__post_init__`` (the simulator's image sizes, from its
    preset) stay underived, so ``--sim-preset paper`` still derives them from the preset it names."""
    return _diff(dataclasses.asdict(section_default), dataclasses.asdict(cls()))


def _diff(mine: dict[str, Any], plain: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in mine.items():
        if isinstance(v, dict) and isinstance(plain.get(k), dict):
            if nested := _diff(v, plain[k]):
                out[k] = nested
        elif v != plain.get(k):
            out[k] = v
    return out


def _coerce(where: str, value: Any, tp: Any) -> Any:
    elem, is_list, optional = _scalar_type(tp)
    if optional and (value is None or value == "none"):
        return None
    if is_list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return [_coerce_one(where, v, elem) for v in value]
    return _coerce_one(where, value, elem)


def _coerce_one(where: str, value: Any, elem: Any) -> Any:
    if elem is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if elem in (int, float, str, bool) and not (
        isinstance(value, elem) and not (elem is int and isinstance(value, bool))
    ):
        raise ConfigError(f"{where} must be {elem.__name__}, got {value!r}")
    return value


def load_toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as err:
        raise ConfigError(f"config file {path} does not exist") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {path} is not valid TOML: {err}") from err


def from_args(cls: type[C], args: argparse.Namespace, base: dict[str, Any] | None = None,
              read_file: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> C:
    """Defaults < ``base`` (e.g. a preset) < ``args.config`` TOML file < the flags given on the command line.
    ``read_file`` maps the file's values first (an older layout read as the current one)."""
    flat = {k: v for k, v in vars(args).items() if k not in ("config", "command", "func")}
    values = load_toml(args.config) if getattr(args, "config", None) else {}
    if read_file is not None:
        values = read_file(values)
    values = _merge(base or {}, values)
    return build(cls, _merge(values, _unflatten(flat)))


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def dump_toml(config: Any) -> str:
    """TOML text for a config dataclass (tables for nested dataclasses)."""
    return _dump_table(to_dict(config), ())


def _dump_table(table: dict[str, Any], path: tuple[str, ...]) -> str:
    scalars = [f"{k} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    out = ("[" + ".".join(path) + "]\n" if path and scalars else "") + "".join(s + "\n" for s in scalars)
    for k, v in table.items():
        if isinstance(v, dict):
            out += "\n" + _dump_table(v, (*path, k))
    return out


def _toml_value(value: Any) -> str:
    if value is None:
        return '"none"'  # TOML has no null; flags and files read "none" back as None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    escaped = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{escaped}"'


def save(config: Any, path: str | Path) -> Path:
    """Write the effective config of a run (so it can be reproduced with --config)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_toml(config))
    return path
