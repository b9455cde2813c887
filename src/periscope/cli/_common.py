"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse

from periscope.engine.errors import InputError
from periscope.engine.opencl import select_device
from periscope.engine.setup import Setup, load_setup


def add_setup_argument(parser: argparse.ArgumentParser, *, required: bool = True) -> None:
    """``--setup S``: a TOML file or a preset name."""
    parser.add_argument(
        "--setup",
        required=required,
        metavar="S",
        help="setup TOML file or built-in preset name (see 'periscope presets')",
    )


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """``--device SPEC``: the OpenCL device."""
    parser.add_argument(
        "--device",
        metavar="SPEC",
        help="OpenCL device: 'P:D' indices or a name substring such as 'nvidia' "
        "(default: PERISCOPE_DEVICE, PYOPENCL_CTX, else PoCL's CPU device)",
    )


def apply_device(args: argparse.Namespace) -> None:
    """Honour ``--device`` before any OpenCL work."""
    if getattr(args, "device", None):
        select_device(args.device)


def setup_from_args(args: argparse.Namespace) -> Setup:
    """Load the setup named by ``--setup``."""
    return load_setup(args.setup)


def parse_xyz(text: str, *, name: str = "--occluder") -> tuple[float, float, float]:
    """Parse ``x,y,z`` (metres) into three floats."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise InputError(f"{name}: expected x,y,z in metres, got '{text}'")
    return (values[0], values[1], values[2])


def occluder_position(args: argparse.Namespace, setup: Setup) -> tuple[float, float, float]:
    """``--occluder`` if given, else the setup's ``[occluder] position``."""
    if getattr(args, "occluder", None):
        return parse_xyz(args.occluder)
    if setup.occluder.position is None:
        raise InputError("no occluder position: pass --occluder x,y,z or set [occluder] position")
    return setup.occluder.position
