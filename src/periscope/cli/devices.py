"""``periscope devices``: list OpenCL devices."""

from __future__ import annotations

import argparse

from periscope.engine.model.opencl import get_state, list_devices


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "devices",
        help="list OpenCL devices and the default choice",
        description="List the OpenCL devices found and the one periscope would use.",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for line in list_devices():
        print(line)
    print(f"default: {get_state().describe()}")
    return 0
