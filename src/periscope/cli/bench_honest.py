"""Running ``periscope bench honest``: the cases chosen, a progress bar, the tables."""

from __future__ import annotations

import argparse
import sys

from periscope.cli._common import apply_device
from periscope.cli.bench_run import _finish, _run_cases


def run_honest(args: argparse.Namespace) -> int:
    from periscope.engine.bench.honest import HonestCase, bench_honest, select_cases
    from periscope.engine.errors import InputError

    # the filters checked before any OpenCL work
    specs = select_cases(
        args.split,
        geometries=args.geometry,
        scenes=args.scenes,
        photons=args.photons,
        cases=args.cases,
    )
    if not 0.0 <= args.scene_margin <= 1.0:
        raise InputError(f"--scene-margin must be between 0 and 1, got {args.scene_margin}")
    apply_device(args)
    positions = len({(s.geometry, s.position) for s in specs})
    print(
        f"bench honest: {args.split} split, {len(specs)} captures at {positions} occluder "
        "position(s)"
        + (" (--quick)" if args.quick else "")
        + (f", scene margin {args.scene_margin:g}" if args.scene_margin else "")
    )
    sys.stdout.flush()

    def line(c: HonestCase) -> str:
        return (
            f"  #{c.index} {c.geometry} {c.scene} {c.photons:.0e}: error {c.error_cm:.2f} cm, "
            f"PSNR {c.psnr_est_db:.2f} dB (true position {c.psnr_true_db:.2f} dB)"
        )

    r = _run_cases(
        args,
        "honest",
        lambda update, done: bench_honest(
            args.split,
            geometries=args.geometry,
            scenes=args.scenes,
            photons=args.photons,
            cases=args.cases,
            quick=args.quick,
            scene_margin=args.scene_margin,
            progress=update,
            on_case=done,
        ),
        line,
    )
    _finish(args, r.to_dict())
    return 0
