"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.model.opencl import select_device
from periscope.engine.model.setup import Setup, load_setup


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


def add_scheduler_argument(parser: argparse.ArgumentParser) -> None:
    """``--scheduler ADDRESS``: run on a Dask cluster."""
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on the Dask cluster of this scheduler (tcp://HOST:8786); --device then "
        "names the workers' OpenCL device",
    )


#: Seconds ``--scheduler`` waits for a first worker.
WORKER_WAIT = 60.0


@contextmanager
def cluster_client(args: argparse.Namespace) -> Iterator[Any]:
    """A client of ``--scheduler`` with at least one worker; closed afterwards.

    InputError (one line, exit status 2) when the scheduler does not answer,
    has no worker within :data:`WORKER_WAIT` s, goes away mid-run or has its
    workers keep dying, or when dask is not installed.
    """
    import importlib.util

    if importlib.util.find_spec("distributed") is None:
        raise InputError("--scheduler needs dask's distributed: pip install 'periscope[cluster]'")
    from concurrent.futures import CancelledError

    from distributed import KilledWorker

    from periscope.engine.distributed.cluster import connect, quiet_dask_logs, wait_for_workers

    quiet_dask_logs()
    client = connect(args.scheduler, device=getattr(args, "device", None))
    try:
        wait_for_workers(client, 1, timeout=WORKER_WAIT)
        yield client
    except CancelledError:
        raise InputError(f"--scheduler {args.scheduler}: the scheduler went away") from None
    except KilledWorker as exc:
        raise InputError(f"--scheduler {args.scheduler}: workers kept dying ({exc})") from None
    finally:
        client.close()


def apply_device(args: argparse.Namespace) -> None:
    """Honour ``--device`` before any OpenCL work."""
    if getattr(args, "device", None):
        select_device(args.device)


CAPTURE_HELP = (
    "capture file(s): a camera raw file (DNG, CR2/CR3, NEF, ARW, RAF, ORF, RW2, ...), "
    "16-bit TIFF, 8/16-bit PNG, the published dataset's .mat, or .npy/.npz (rows, cols, 3); "
    "several files are a burst of one capture"
)


def add_capture_argument(parser: argparse.ArgumentParser) -> None:
    """``CAPTURE...``: one file or a burst of files of one capture; ``--flat-field FLAT...``."""
    parser.add_argument("capture", nargs="+", metavar="CAPTURE", help=CAPTURE_HELP)
    parser.add_argument(
        "--flat-field",
        nargs="+",
        metavar="FLAT",
        help="capture(s) of the bare, evenly lit wall from the same camera position "
        "(same formats as CAPTURE; a burst is averaged): the capture is divided by it, "
        "removing the wall's albedo and the lens's vignetting",
    )


def load_capture_from_args(args: argparse.Namespace, setup: Setup) -> Measurement:
    """Ingest ``args.capture`` (and ``--flat-field``) and print the ingestion's warnings."""
    from periscope.engine.capture.flatfield import load_flat_corrected

    measurement = load_flat_corrected(args.capture, getattr(args, "flat_field", None) or [], setup)
    for warning in measurement.metadata.get("warnings", []):
        print(f"periscope {args.command}: warning: {warning}", file=sys.stderr)
    rejected = measurement.metadata.get("frames_rejected") or []
    if rejected:
        print(
            f"periscope {args.command}: warning: burst frames rejected (mean off the median "
            f"by more than the tolerance): {', '.join(rejected)}",
            file=sys.stderr,
        )
    return measurement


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
