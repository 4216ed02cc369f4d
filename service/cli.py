"""The `mcop-edge` command line: one entry point, a subcommand per job. Each command's flags sit
beside its handler, in the module of its part:

- service/data_cli.py: synth, view;
- service/model_cli.py: train, eval, export;
- service/swarm_cli.py: serve, sim-autopilot, demo;
- service/profile_cli.py: profile.

Subcommands that need the training side import it inside the handler, so the drone-side install
(`pip install mcop-edge`) never imports torch, onnx, numba, `mcop_edge.models` or
`mcop_edge.export`, and says which extra to install instead.
"""

from __future__ import annotations

import argparse
import sys

from . import data_cli, model_cli, profile_cli, swarm_cli
from .cli_util import PROG, CliError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Multi-UAV collaborative 3D occupancy prediction "
                                     "(MCOP) on the edge.")
    from mcop_edge import __version__

    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for part in (data_cli, model_cli, swarm_cli, profile_cli):
        part.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if rest and not getattr(args, "passthrough", False):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest  # a passthrough command (export) parses these itself
    try:
        return args.func(args)
    except CliError as e:
        print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted; nothing partial was left behind", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
