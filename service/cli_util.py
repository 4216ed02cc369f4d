"""What every `mcop-edge` subcommand shares: the program name, the user-error type (printed as
`mcop-edge <cmd>: error: <message>`, exit 2), the import of an extra's module, output-file checks
and integer types. A module of its own, so that handlers in other modules raise the very class
`cli.main` catches (also when the CLI runs as `python -m`)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

PROG = "mcop-edge"


class CliError(Exception):
    """A user error: printed as `mcop-edge <cmd>: error: <message>`, exit code 2."""


def need_extra(module: str, extra: str):
    """Import `module`, or explain which extra provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] in ("numba", "torch", "onnx", "onnxslim"):
            raise CliError(f"this command needs {e.name}: pip install \"mcop-edge[{extra}]\"") from None
        raise


def check_writable_file(path: str | Path) -> None:
    """Refuse early a file that could not be written later (missing parents are created then)."""
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{p} is a folder; give a file name")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise CliError(f"cannot write {p}: {parent} is not a writable folder")


def write_text(path: str | Path, text: str) -> None:
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    except OSError as e:
        raise CliError(f"could not write {p}: {e.strerror or e}") from None


def _int_at_least(minimum: int, what: str):
    """An argparse type: an integer >= `minimum`, else an error naming `what` it must be."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"must be a {what} integer, got {text!r}")
        return value

    return parse


positive_int = _int_at_least(1, "positive")
non_negative_int = _int_at_least(0, "non-negative")


def whole_numbers(layout: str, least: int = 1):
    """An argparse type: len(layout.split(",")) whole numbers of at least `least`, as a tuple."""
    n = len(layout.split(","))

    def parse(text: str) -> tuple[int, ...]:
        parts = text.split(",")
        if len(parts) != n or not all(x.strip().isdigit() and int(x) >= least for x in parts):
            raise argparse.ArgumentTypeError(f"must be {['two', 'three'][n - 2]} whole numbers of {least} or more, "
                                             f"{layout}, got {text!r}")
        return tuple(int(x) for x in parts)

    return parse
