"""``periscope submit``: run a job on a periscope service and write its outputs.

The outputs are those of ``periscope run`` (``result.json``, ``scene.npy``,
``scene.png``, ``report.png``). Only :mod:`periscope.client` is used (HTTP,
no OpenCL).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from periscope.cli._common import parse_xyz
from periscope.cli._job import warn_if_untrusted


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "submit",
        help="run a job on a periscope service (see 'periscope serve')",
        description="Upload capture file(s) and a setup to a periscope service, wait for the "
        "job and write the same outputs as 'periscope run'.",
    )
    p.add_argument("captures", nargs="+", metavar="PHOTO", help="capture file(s): one or a burst")
    p.add_argument("--setup", required=True, metavar="S", help="setup TOML file or preset name")
    p.add_argument(
        "--server",
        default=os.environ.get("PERISCOPE_SERVER", "http://127.0.0.1:8000"),
        metavar="URL",
        help="the service (default PERISCOPE_SERVER or http://127.0.0.1:8000)",
    )
    p.add_argument(
        "--api-key",
        default=os.environ.get("PERISCOPE_API_KEY"),
        metavar="K",
        help="API key (default PERISCOPE_API_KEY)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--occluder", metavar="X,Y,Z", help="known anchor position (skip localization)")
    p.add_argument("--ensemble", action="store_true", help="49-position ensemble (equation 8)")
    p.add_argument("--lambda", dest="lam", type=float, metavar="L", help="TV weight")
    p.add_argument("--mesh", action="append", default=[], metavar="OBJ", help="mesh the setup uses")
    p.add_argument(
        "--flat-field",
        nargs="+",
        default=[],
        metavar="FLAT",
        help="capture(s) of the bare, evenly lit wall (divides out albedo and vignetting)",
    )
    p.add_argument("--timeout", type=float, default=3600.0, metavar="S", help="wait at most S s")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from periscope.client import Client, ClientError

    occluder = parse_xyz(args.occluder) if args.occluder else None
    try:
        with Client(args.server, api_key=args.api_key) as client:
            job = client.submit(
                args.captures,
                args.setup,
                occluder=occluder,
                ensemble=args.ensemble,
                lam=args.lam,
                meshes=args.mesh,
                flat_field=args.flat_field,
            )
            result = job.wait(progress=not args.quiet, timeout=args.timeout)
    except ClientError as exc:
        print(f"periscope submit: error: {exc.message} [{exc.code}]", file=sys.stderr)
        return 2 if exc.status is not None and 400 <= exc.status < 500 else 1
    result.save(args.out)
    x, y, z = result.occluder_position
    print(
        f"occluder at ({x:.4f}, {y:.4f}, {z:.4f}) m; lambda {result.raw.get('lambda')}; "
        f"job {job.id}; wrote {args.out}/result.json, scene.npy, scene.png, report.png"
    )
    warn_if_untrusted("submit", result.raw.get("uncertainty"))
    return 0
