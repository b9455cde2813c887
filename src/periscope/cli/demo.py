"""``periscope demo``: simulate the paper's experiment and run the whole job on it."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from periscope.cli._common import add_device_argument, apply_device
from periscope.cli._job import progress_bar
from periscope.engine.sim.scenes import BUILTIN_SCENES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="simulate the nature2019 experiment and run the whole pipeline on it",
        description="Simulate a capture of a built-in scene with the nature2019 preset (finer "
        "model than the inversion, photon noise, 20 %% ambient light), localize the occluder, "
        "reconstruct the scene, print the errors against the truth and write the report.",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("periscope-demo"),
        help="output folder (default ./periscope-demo)",
    )
    p.add_argument(
        "--scene",
        default="mushroom",
        choices=list(BUILTIN_SCENES),
        help="built-in scene (default mushroom)",
    )
    p.add_argument(
        "--photons",
        type=float,
        default=1e6,
        help="photo-electrons at the brightest pixel (default 1e6)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from periscope.engine.capture.measurement import Measurement
    from periscope.engine.model.setup import load_setup
    from periscope.engine.pipeline import JobOptions, run_job
    from periscope.engine.report import write_result
    from periscope.engine.sim.simulate import CaptureModel, draw_builtin_scene, simulate_capture

    apply_device(args)
    setup = load_setup("nature2019")
    # drawn with 2 x 2 pixels per reconstruction patch: no inverse crime in the scene grid
    drawn, truth = draw_builtin_scene(args.scene, setup)
    true_position = setup.occluder.position
    assert true_position is not None
    print(
        f"simulating {setup.name}: scene '{args.scene}', occluder at {true_position} m, "
        f"{args.photons:.0e} photo-electrons, 20 % ambient light"
    )
    y = simulate_capture(
        setup,
        drawn,
        true_position,
        model=CaptureModel(photons=args.photons, ambient=0.2),
        seed=args.seed,
    )
    measurement = Measurement(
        y.astype(np.float64),
        sources=[f"simulated:{args.scene}"],
        metadata={"simulated": True, "photons": args.photons, "ambient": 0.2},
        ground_truth=truth,
    )
    update, close = progress_bar("demo")
    try:
        result = run_job(setup, measurement, JobOptions(localize=True), progress=update)
    finally:
        close()
    summary = write_result(result, args.out)
    err = np.linalg.norm(np.subtract(result.position, true_position))
    q = summary.get("quality", {})
    x, yy, z = result.position
    print(f"occluder estimate ({x:.4f}, {yy:.4f}, {z:.4f}) m: error {100 * err:.2f} cm")
    print(
        f"reconstruction: PSNR {q.get('psnr_db', float('nan')):.2f} dB, "
        f"SSIM {q.get('ssim', float('nan')):.3f}; lambda {summary['lambda']}"
    )
    t = result.timings
    print(
        f"time: localize {t.get('localize', 0):.1f} s, reconstruct "
        f"{t.get('transport', 0) + t.get('reconstruct', 0):.1f} s"
    )
    print(f"report: {args.out}/report.png, result.json, scene.png, scene.npy")
    return 0
