"""``periscope reconstruct`` and ``periscope run``: the hidden scene from a capture."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from periscope.cli._common import (
    add_capture_argument,
    add_device_argument,
    add_scheduler_argument,
    add_setup_argument,
    apply_device,
    cluster_client,
    load_capture_from_args,
    parse_xyz,
    setup_from_args,
)
from periscope.cli._job import (
    add_search_arguments,
    progress_bar,
    schedule_from_args,
    warn_if_untrusted,
)
from periscope.engine.errors import InputError


def _common(p: argparse.ArgumentParser) -> None:
    add_capture_argument(p)
    add_setup_argument(p)
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="output folder (result.json, scene.npy, scene.png, report.png)",
    )
    p.add_argument(
        "--ensemble",
        action="store_true",
        help="49-position ensemble with trimmed-mean combination (equation 8)",
    )
    p.add_argument(
        "--lambda",
        dest="lam",
        type=float,
        default=None,
        metavar="L",
        help="TV weight (dimensionless); chosen automatically when omitted",
    )
    p.add_argument(
        "--difference-scale",
        dest="difference_scale",
        type=float,
        default=None,
        metavar="ROWS",
        help="sigma, in wall rows, of the vertical difference's Gaussian (0: the paper's "
        "difference of neighbouring rows); from the setup's geometry when omitted",
    )
    add_scheduler_argument(p)
    add_device_argument(p)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reconstruct",
        help="reconstruct the hidden scene for a known occluder position",
        description="Reconstruct the hidden scene by TV-regularized, non-negative least "
        "squares on vertically differenced data (FISTA), per colour channel.",
    )
    _common(p)
    p.add_argument(
        "--occluder",
        metavar="X,Y,Z",
        help="anchor position in metres (default: the setup's position)",
    )
    p.set_defaults(func=run_reconstruct)
    r = sub.add_parser(
        "run",
        help="localize the occluder, then reconstruct the hidden scene",
        description="The whole job: localize the occluder, then reconstruct the scene.",
    )
    _common(r)
    add_search_arguments(r)
    r.set_defaults(func=run_full)


def _execute(args: argparse.Namespace, *, localize: bool) -> int:
    from periscope.engine.pipeline import JobOptions, run_job
    from periscope.engine.report import write_result

    setup = setup_from_args(args)
    measurement = load_capture_from_args(args, setup)
    if args.lam is not None and not args.lam >= 0:
        raise InputError("--lambda must be a non-negative number")
    scale = args.difference_scale
    if scale is not None and not (math.isfinite(scale) and scale >= 0):
        raise InputError("--difference-scale must be a non-negative number of wall rows")
    occluder = None
    if not localize:
        if getattr(args, "occluder", None):
            occluder = parse_xyz(args.occluder)
        elif setup.occluder.position is not None:
            occluder = setup.occluder.position
        else:
            raise InputError("no occluder position: pass --occluder x,y,z or use 'periscope run'")
    schedule = schedule_from_args(args)
    options = JobOptions(
        localize=localize,
        occluder=occluder,
        ensemble=args.ensemble,
        lam=args.lam,
        schedule=schedule,
        difference_scale=scale,
    )
    if args.scheduler:
        from periscope.engine.distributed.job import run_on_cluster

        with cluster_client(args) as client:
            update, close = progress_bar("run" if localize else "reconstruct")
            try:
                result = run_on_cluster(client, setup, measurement, options, progress=update)
            finally:
                close()
    else:
        apply_device(args)
        update, close = progress_bar("run" if localize else "reconstruct")
        try:
            result = run_job(setup, measurement, options, progress=update)
        finally:
            close()
    summary = write_result(result, args.out)
    x, y, z = result.position
    print(
        f"occluder at ({x:.4f}, {y:.4f}, {z:.4f}) m; lambda {summary['lambda']}; "
        f"wrote {args.out}/result.json, scene.npy, scene.png, report.png"
    )
    model_error = summary["reconstruction"].get("model_error")
    if model_error:
        chi2 = "/".join(f"{v:.2f}" for v in model_error["heldout_chi2"])
        print(
            f"held-out misfit chi2/nu R/G/B {chi2} "
            "(1: the model explains the photo to its noise; above: model error)"
        )
    for key, fit in (summary["reconstruction"].get("calibration") or {}).items():
        if fit.get("fitted"):
            print(
                f"{key.replace('_', ' ')} exponent fitted {fit['exponent']:.2f} "
                f"+/- {fit['sigma']:.2f} (setup {fit['nominal']:g})"
            )
    warn_if_untrusted(args.command, summary.get("uncertainty"))
    return 0


def run_reconstruct(args: argparse.Namespace) -> int:
    return _execute(args, localize=False)


def run_full(args: argparse.Namespace) -> int:
    return _execute(args, localize=True)
