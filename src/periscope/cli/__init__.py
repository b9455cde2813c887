"""The ``periscope`` command line.

Each subcommand lives in its own module exposing ``register(subparsers)``;
this module only assembles them and turns :class:`InputError` into one line
on standard error and exit status 2. Modules for the service and client are
imported only when their subcommand runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from periscope import __version__
from periscope.cli import (
    bench,
    demo,
    devices,
    localize,
    presets,
    reconstruct,
    serve,
    simulate,
    submit,
    transport,
    video,
)
from periscope.engine.errors import InputError

COMMANDS = (
    presets,
    devices,
    simulate,
    transport,
    localize,
    reconstruct,
    video,
    demo,
    bench,
    serve,
    submit,
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="periscope",
        description=(
            "Computational periscopy: locate the occluder and reconstruct the hidden "
            "scene from one photo of a wall (Saunders, Murray-Bruce & Goyal, Nature 2019)."
        ),
    )
    parser.add_argument("--version", action="version", version=f"periscope {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except InputError as exc:
        print(f"periscope {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("periscope: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)
