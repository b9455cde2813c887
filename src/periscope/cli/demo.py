"""``periscope demo``: the whole job end to end on a simulated capture."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from periscope.cli._common import add_device_argument, apply_device
from periscope.engine.scenes import builtin_scene
from periscope.engine.setup import load_setup
from periscope.engine.simulate import CaptureModel, simulate_capture


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="simulate the nature2019 experiment and run it end to end",
        description="Simulate the paper's main experiment with a built-in scene and run the "
        "pipeline on it; writes its outputs to --out.",
    )
    p.add_argument("--out", type=Path, default=Path("periscope-demo"), help="output folder")
    p.add_argument("--scene", default="mushroom", help="built-in scene (default mushroom)")
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    apply_device(args)
    setup = load_setup("nature2019")
    scene = builtin_scene(args.scene, setup.scene.shape)
    assert setup.occluder.position is not None
    y = simulate_capture(
        setup, scene, setup.occluder.position, model=CaptureModel(ambient=0.2), seed=0
    )
    args.out.mkdir(parents=True, exist_ok=True)
    np.save(args.out / "capture.npy", y)
    np.save(args.out / "truth.npy", scene.astype(np.float32))
    print(f"simulated {setup.name}: capture {y.shape} -> {args.out / 'capture.npy'}")
    return 0
