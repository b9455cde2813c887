"""``periscope video``: reconstruct a sequence of captures with the occluder known."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from periscope.cli._common import (
    add_device_argument,
    add_scheduler_argument,
    add_setup_argument,
    apply_device,
    cluster_client,
    occluder_position,
    setup_from_args,
)
from periscope.engine.errors import InputError

if TYPE_CHECKING:
    from periscope.engine.inverse.video import VideoResult
    from periscope.engine.model.setup import Setup

#: Frames per batch on a cluster unless --batch-frames is given.
CLUSTER_BATCH = 16


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "video",
        help="reconstruct a sequence of frames for a known occluder position",
        description="Reconstruct every frame of a sequence against one cached transport "
        "matrix and normal system (the occluder does not move), each frame warm-started "
        "from the previous one; lambda is chosen on the first frame unless given. Writes "
        "scenes.npy (frames, rows, cols, 3), one PNG per frame, a contact sheet and "
        "video.json with the frames per second.",
    )
    p.add_argument("frames", nargs="+", type=Path, metavar="FRAME", help="one capture per frame")
    add_setup_argument(p)
    p.add_argument(
        "--occluder",
        metavar="X,Y,Z",
        help="anchor position in metres (default: the setup's position)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--lambda",
        dest="lam",
        type=float,
        default=None,
        metavar="L",
        help="TV weight for every frame (default: chosen automatically on the first frame)",
    )
    p.add_argument(
        "--batch-frames",
        type=int,
        metavar="N",
        help="cut the sequence into batches of N frames, each starting cold (default: one "
        f"batch; {CLUSTER_BATCH} with --scheduler, whose workers take batches side by side)",
    )
    add_scheduler_argument(p)
    add_device_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from periscope import __version__
    from periscope.engine.capture.ingest import load_capture
    from periscope.engine.inverse.reconstruct import to_display
    from periscope.engine.report import save_png

    setup = setup_from_args(args)
    if setup.scene.margin > 0:
        raise InputError(
            "video reconstructs the window alone: set [scene] margin to 0 for a sequence"
        )
    if setup.emitter.fit_falloff:
        raise InputError(
            "video keeps the setup's fall-off: fit it on one frame with periscope reconstruct, "
            "then set the exponents and drop [emitter] fit_falloff"
        )
    position = occluder_position(args, setup)
    if args.lam is not None and not args.lam >= 0:
        raise InputError("--lambda must be a non-negative number")
    missing = [str(p) for p in args.frames if not p.is_file()]
    if missing:
        raise InputError(f"{missing[0]}: no such file")
    if args.batch_frames is not None and args.batch_frames < 1:
        raise InputError("--batch-frames must be at least 1")
    if not args.scheduler:
        apply_device(args)

    # every frame is read and checked before any work: a bad one costs nothing
    load_s: list[float] = []
    frames = []
    for path in tqdm(args.frames, desc="reading", unit="frame", file=sys.stderr, disable=None):
        t = time.perf_counter()
        frames.append(load_capture(path, setup).data)
        load_s.append(time.perf_counter() - t)

    bar = tqdm(
        total=len(frames), desc="video", unit="frame", file=sys.stderr, leave=False, disable=None
    )
    try:
        if args.scheduler:
            result = _on_cluster(args, setup, position, frames, bar)
        else:
            result = _here(args, setup, position, frames, bar)
    finally:
        bar.close()

    args.out.mkdir(parents=True, exist_ok=True)
    np.save(args.out / "scenes.npy", result.frames)
    display = to_display(result.frames.transpose(1, 0, 2, 3).reshape(setup.scene.shape[0], -1, 3))
    display = display.reshape(setup.scene.shape[0], len(args.frames), setup.scene.shape[1], 3)
    frame_dir = args.out / "frames"
    frame_dir.mkdir(exist_ok=True)
    for i in range(len(args.frames)):
        save_png(frame_dir / f"frame_{i:04d}.png", display[:, i])
    save_png(args.out / "contact.png", _contact_sheet(display))
    summary = {
        "version": __version__,
        "setup": setup.name,
        "occluder_position": list(position),
        "frames": [str(p) for p in args.frames],
        "lambda": result.lam,
        "setup_s": result.setup_s,
        "first_frame_s": result.first_frame_s,
        "seconds_per_frame": result.seconds_per_frame,
        "frames_per_second": result.frames_per_second,
        "load_s": load_s,
        "per_frame": [
            {"rhs_s": t.rhs_s, "solve_s": t.solve_s, "iterations": t.iterations}
            for t in result.timings
        ],
    }
    (args.out / "video.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"{len(args.frames)} frames: {result.frames_per_second:.1f} frames per second "
        f"({1e3 * result.seconds_per_frame:.0f} ms per RGB frame after the first; set-up "
        f"{result.setup_s:.1f} s, first frame with lambda {result.first_frame_s:.1f} s, "
        f"reading {sum(load_s):.1f} s) -> {args.out}"
    )
    return 0


def _here(
    args: argparse.Namespace,
    setup: Setup,
    position: tuple[float, float, float],
    frames: list[np.ndarray],
    bar: tqdm,
) -> VideoResult:
    """The frames in this process (in batches with --batch-frames)."""
    from periscope.engine.distributed.video import reconstruct_in_batches
    from periscope.engine.inverse.difference_scale import reconstruction_system
    from periscope.engine.inverse.video import reconstruct_frames
    from periscope.engine.model.transport import TransportModel

    t0 = time.perf_counter()
    system = reconstruction_system(TransportModel(setup).matrix(position), setup, position)
    setup_s = time.perf_counter() - t0
    progress = lambda done: bar.update(done - bar.n)  # noqa: E731
    if args.batch_frames is None:
        return reconstruct_frames(
            system,
            frames,
            scene_shape=setup.scene.shape,
            lam=args.lam,
            setup_s=setup_s,
            progress=progress,
        )
    return reconstruct_in_batches(
        system,
        frames,
        scene_shape=setup.scene.shape,
        lam=args.lam,
        batch=args.batch_frames,
        setup_s=setup_s,
        progress=progress,
    )


def _on_cluster(
    args: argparse.Namespace,
    setup: Setup,
    position: tuple[float, float, float],
    frames: list[np.ndarray],
    bar: tqdm,
) -> VideoResult:
    """The frames in batches on the Dask cluster of ``--scheduler``."""
    from periscope.engine.distributed.video import reconstruct_on_cluster

    with cluster_client(args) as client:
        return reconstruct_on_cluster(
            client,
            setup,
            position,
            frames,
            lam=args.lam,
            batch=args.batch_frames or CLUSTER_BATCH,
            progress=lambda done: bar.update(done - bar.n),
        )


def _contact_sheet(display: np.ndarray, *, columns: int = 8, zoom: int = 4) -> np.ndarray:
    """Frames (rows, F, cols, 3) tiled ``columns`` across, each enlarged ``zoom``×."""
    rows, n, cols, _ = display.shape
    grid_rows = -(-n // columns)
    sheet = np.zeros((grid_rows * (rows + 2), min(n, columns) * (cols + 2), 3), np.uint8)
    for i in range(n):
        r, c = divmod(i, columns)
        sheet[r * (rows + 2) : r * (rows + 2) + rows, c * (cols + 2) : c * (cols + 2) + cols] = (
            display[:, i]
        )
    return np.repeat(np.repeat(sheet, zoom, axis=0), zoom, axis=1)
