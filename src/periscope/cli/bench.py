"""``periscope bench``: benchmarks printed as ratios against a baseline."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (transport, ...)")
    p.add_argument("what", choices=["transport"])
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    print("benchmark not yet written")
    return 1
