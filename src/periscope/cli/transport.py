"""``periscope transport``: write the light-transport matrix A(p_o)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from periscope.cli._common import (
    add_device_argument,
    add_setup_argument,
    apply_device,
    occluder_position,
    setup_from_args,
)
from periscope.engine.model.setup import check_occluder_position
from periscope.engine.model.transport import TransportModel


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "transport",
        help="compute A(p_o) and save it as .npy",
        description="Compute the light-transport matrix A for an occluder position and write "
        "it as float32 .npy of shape (M, N): rows are wall pixels (row-major measurement "
        "image), columns scene pixels (row-major scene image).",
    )
    add_setup_argument(p)
    p.add_argument(
        "--occluder",
        metavar="X,Y,Z",
        help="anchor position in metres (default: the setup's [occluder] position)",
    )
    p.add_argument("--out", required=True, type=Path, help="output .npy file")
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    setup = setup_from_args(args)
    position = occluder_position(args, setup)
    check_occluder_position(setup, position)
    apply_device(args)
    a = TransportModel(setup).matrix(position)
    np.save(args.out, a)
    print(f"wrote {args.out}: A of shape {a.shape}, float32")
    return 0
