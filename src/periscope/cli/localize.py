"""``periscope localize``: estimate the occluder's position from a capture."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from periscope.cli._common import (
    add_capture_argument,
    add_device_argument,
    add_setup_argument,
    apply_device,
    load_capture_from_args,
    setup_from_args,
)
from periscope.cli._job import (
    add_search_arguments,
    progress_bar,
    schedule_from_args,
    warn_if_untrusted,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "localize",
        help="find the occluder's anchor position in a capture",
        description="Estimate where the occluder stands by the subspace search of the "
        "paper (coarse grid, coordinate-wise refinement per colour channel), then refine "
        "by the fit of the full model. Writes the estimate and the score landscape as JSON.",
    )
    add_capture_argument(p)
    add_setup_argument(p)
    p.add_argument("--json", type=Path, required=True, metavar="OUT.json", help="output file")
    add_search_arguments(p)
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from periscope.engine.localize import localize_occluder

    setup = setup_from_args(args)
    measurement = load_capture_from_args(args, setup)
    apply_device(args)
    schedule = schedule_from_args(args)
    update, close = progress_bar("localize")
    try:
        est = localize_occluder(
            setup,
            measurement.data,
            schedule=schedule,
            progress=lambda stage, f: update(f"localize:{stage}", f),
        )
    finally:
        close()
    uncertainty = est.uncertainty.to_dict() if est.uncertainty is not None else None
    out = {
        "occluder_position": list(est.position),
        "occluder_position_per_channel": [list(p) for p in est.per_channel],
        "occluder_position_subspace": list(est.subspace_position),
        "evaluations": est.evaluations,
        "uncertainty": uncertainty,
        "capture": measurement.metadata,
        "schedule": dataclasses.asdict(schedule),
        "landscape": est.landscape,
    }
    args.json.write_text(json.dumps(out, indent=2))
    x, y, z = est.position
    print(f"occluder at x = {x:.4f} m, y = {y:.4f} m, z = {z:.4f} m -> {args.json}")
    warn_if_untrusted(args.command, uncertainty)
    return 0
