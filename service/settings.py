"""Settings written once: a frozen dataclass whose fields are declared with `setting(default,
help)`. From each field come its TOML key (the field name), its environment variable
(`MCOP_EDGE_<NAME>`), its command-line flag (`--kebab-name`, help with the default) and the one
conversion from text that the variable and the flag share. The type annotation says how to read
the text:

| annotation | text |
|---|---|
| `int`, `float`, `str` | the value |
| `bool` | `true`/`false` (also 1/0, yes/no, on/off); the flag is `--name` / `--no-name` |
| `tuple[str, ...]` | comma-separated; a flag may also be repeated |
| `tuple[float, float, float]` | three comma-separated numbers |
| `X | None` | as X |

A field with `text=False` (a list of tables, such as cameras) is read from the TOML file only; one
with `flag=False` (a secret) has no flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Mapping

ENV_PREFIX = "MCOP_EDGE_"
TRUE, FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


class SettingError(ValueError):
    """A setting's text that does not convert to its type."""


def setting(default=dataclasses.MISSING, help: str = "", *, default_factory=dataclasses.MISSING,
            choices: tuple | None = None, aliases: tuple[str, ...] = (), metavar: str | None = None,
            text: bool = True, flag: bool = True) -> dataclasses.Field:
    """A dataclass field with what its flag and environment variable need. `flag=False`: no
    command-line flag (a secret, which /proc/PID/cmdline would show); file and environment only."""
    meta = {"help": help, "choices": choices, "aliases": aliases, "metavar": metavar, "text": text, "flag": flag}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def text_fields(cls) -> list[tuple[dataclasses.Field, object]]:
    """(field, resolved type) of each setting that can be given as text."""
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.metadata.get("text", True)]


def from_text(hint, text: str):
    """`text` as a value of type `hint` (SettingError if it is not one)."""
    hint = _optional_of(hint)
    if hint is bool:
        if text.lower() not in TRUE + FALSE:
            raise SettingError(f"must be true or false, got {text!r}")
        return text.lower() in TRUE
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise SettingError(f"must be an integer, got {text!r}") from None
    if hint is float:
        return _number(text)
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        return _tuple(args, [t.strip() for t in text.split(",") if t.strip()], from_text)
    return text


def from_value(hint, value):
    """A TOML value (or a Python one) as type `hint`: lists become tuples; SettingError on a wrong type."""
    base = _optional_of(hint)
    if value is None and base is not hint:
        return None
    if base is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return _number(str(value))
    if base in (int, bool, str):
        if type(value) is not base:
            raise SettingError(f"must be {'an' if base is int else 'a'} {_type_name(base)}, got {value!r}")
        return value
    if typing.get_origin(base) is tuple:
        if isinstance(value, str):
            return from_text(base, value)
        if not isinstance(value, (list, tuple)):
            raise SettingError(f"must be a list, got {value!r}")
        return _tuple(typing.get_args(base), value, from_value)
    return value


def _tuple(args: tuple, items, convert) -> tuple:
    """`items` converted to `tuple[X, ...]` (any length) or `tuple[X, Y, Z]` (that many)."""
    if args[-1] is Ellipsis:
        return tuple(convert(args[0], v) for v in items)
    if len(items) != len(args):
        raise SettingError(f"must have {len(args)} items (comma-separated as text), got {len(items)}")
    return tuple(convert(a, v) for a, v in zip(args, items))


def values_of(cls, given: Mapping[str, object], source: str) -> dict:
    """`given` settings of `cls` checked by name and converted by type; `source` names them in errors."""
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(given) - set(hints))
    if unknown:
        raise SettingError(f"{source}: unknown setting(s) {unknown}; known: {sorted(hints)}")
    out = {}
    for name, value in given.items():
        try:
            out[name] = from_value(hints[name], value)
        except SettingError as e:
            raise SettingError(f"{source}: {name} {e}") from None
    return out


def from_env(cls, environ: Mapping[str, str]) -> dict:
    """The settings of `cls` given as MCOP_EDGE_<NAME> variables."""
    values = {}
    for f, hint in text_fields(cls):
        name = ENV_PREFIX + f.name.upper()
        if name in environ:
            try:
                values[f.name] = from_text(hint, environ[name])
            except SettingError as e:
                raise SettingError(f"{name} {e}") from None
    return values


def add_flags(parser: argparse.ArgumentParser, cls) -> None:
    """One flag per text setting of `cls`; each defaults to None (not given)."""
    for f, hint in text_fields(cls):
        meta, flag = f.metadata, "--" + f.name.replace("_", "-")
        if not meta.get("flag", True):
            continue
        help_text = meta["help"] + _default_note(f)
        if _optional_of(hint) is bool:
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                                help=help_text)
            continue
        repeatable = typing.get_origin(_optional_of(hint)) is tuple and typing.get_args(_optional_of(hint))[-1] is \
            Ellipsis
        parser.add_argument(flag, *meta["aliases"], dest=f.name, type=_argparse_type(hint), default=None,
                            action="append" if repeatable else "store", metavar=meta["metavar"],
                            choices=meta["choices"], help=help_text)


def from_args(cls, args: argparse.Namespace) -> dict:
    """The settings given as flags (repeated list flags joined)."""
    values = {}
    for f, _ in text_fields(cls):
        v = getattr(args, f.name, None) if f.metadata.get("flag", True) else None
        if v is not None:
            values[f.name] = tuple(x for part in v for x in part) if isinstance(v, list) else v
    return values


def check_choices(obj) -> None:
    """SettingError for a field whose value is not one of its declared choices."""
    for f in dataclasses.fields(obj):
        choices = f.metadata.get("choices")
        if choices and getattr(obj, f.name) not in choices:
            raise SettingError(f"{f.name} must be one of {', '.join(map(str, choices))}, got {getattr(obj, f.name)!r}")


def _optional_of(hint):
    """X for `X | None`, else the hint itself."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _type_name(t) -> str:
    return {int: "integer", bool: "boolean (true or false)", str: "string"}.get(t, getattr(t, "__name__", str(t)))


def _argparse_type(hint):
    def parse(text: str):
        try:
            return from_text(hint, text)
        except SettingError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parse.__name__ = getattr(_optional_of(hint), "__name__", "value")  # argparse names it in errors
    return parse


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise SettingError(f"must be a finite number, got {text!r}")
    return v


def _default_note(f: dataclasses.Field) -> str:
    if f.default is dataclasses.MISSING or f.default is None or f.default == ():
        return ""
    d = f.default
    shown = ",".join(map(str, d)) if isinstance(d, tuple) else str(d).lower() if isinstance(d, bool) else d
    return f" (default: {shown})"
