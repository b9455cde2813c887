"""``periscope simulate``: render a simulated capture of a hidden scene."""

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
from periscope.engine.errors import InputError
from periscope.engine.sim.scene_io import load_scene
from periscope.engine.sim.scenes import BUILTIN_SCENES
from periscope.engine.sim.simulate import (
    SCENE_OVERSAMPLE,
    CaptureModel,
    oversampled_shape,
    reference_scene,
    simulate_capture,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="render a simulated capture (.npy) of a scene image",
        description="Render the wall measurement (rows, cols, 3, float32) that a camera would "
        "record for a hidden scene, with a finer light-transport model than reconstruction "
        "uses, Poisson-Gaussian noise and an optional smooth ambient background.",
    )
    add_setup_argument(p)
    p.add_argument(
        "--scene",
        required=True,
        help=f"PNG/JPEG/NPY image or a built-in scene ({', '.join(BUILTIN_SCENES)})",
    )
    p.add_argument(
        "--occluder",
        metavar="X,Y,Z",
        help="anchor position in metres (default: the setup's position)",
    )
    p.add_argument("--out", required=True, type=Path, help="output .npy file")
    p.add_argument(
        "--photons",
        type=float,
        default=1e6,
        help="photo-electrons at the brightest pixel (default 1e6)",
    )
    p.add_argument(
        "--read-noise", type=float, default=0.0, help="read noise, electrons r.m.s. (default 0)"
    )
    p.add_argument(
        "--ambient",
        type=float,
        default=0.0,
        help="smooth ambient light as a fraction of the mean signal (default 0)",
    )
    p.add_argument(
        "--fine",
        type=int,
        default=2,
        help="subsample factor per patch axis over the setup's (default 2)",
    )
    p.add_argument(
        "--wall-oversample",
        type=int,
        default=2,
        help="points per wall-pixel axis averaged per measurement, as the camera integrates "
        "over each block of sensor pixels (default 2)",
    )
    p.add_argument(
        "--scene-oversample",
        type=int,
        default=SCENE_OVERSAMPLE,
        help="scene pixels per reconstruction-patch axis that the scene is rendered with "
        f"(default {SCENE_OVERSAMPLE}; 1 draws it on the reconstruction grid itself)",
    )
    p.add_argument("--seed", type=int, default=None, help="noise seed")
    p.add_argument(
        "--save-scene",
        type=Path,
        default=None,
        help="also save the ground-truth scene (.npy): the rendered scene area-averaged "
        "onto the setup's scene grid",
    )
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    setup = setup_from_args(args)
    position = occluder_position(args, setup)
    if not 1 <= args.fine <= 8 or not 1 <= args.wall_oversample <= 4:
        raise InputError("--fine must be 1..8 and --wall-oversample 1..4")
    if setup.scene.subsamples * args.fine > 32:
        raise InputError("--fine times the setup's subsamples must not exceed 32")
    if not 1 <= args.scene_oversample <= 4:
        raise InputError("--scene-oversample must be 1..4")
    scene = load_scene(args.scene, oversampled_shape(setup, args.scene_oversample))
    apply_device(args)
    model = CaptureModel(
        photons=args.photons,
        read_noise=args.read_noise,
        ambient=args.ambient,
        fine=args.fine,
        wall_oversample=args.wall_oversample,
    )
    y = simulate_capture(setup, scene, position, model=model, seed=args.seed)
    np.save(args.out, y)
    if args.save_scene is not None:
        np.save(args.save_scene, reference_scene(scene, setup).astype(np.float32))
    print(f"wrote {args.out}: capture {y.shape} float32, occluder at {position}")
    return 0
