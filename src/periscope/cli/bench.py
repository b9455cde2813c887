"""``periscope bench``: benchmarks printed as ratios against a baseline.

Each benchmark is a sub-subcommand registered in :data:`BENCHMARKS`:
``bench transport`` (kernel against oracle), ``bench pipeline`` (accuracy,
time and memory of the whole job) and ``bench mismatch`` (how far simulated
model mismatch moves the occluder estimate). The measuring lives in
:mod:`periscope.engine.bench.transport` and :mod:`periscope.engine.bench.pipeline`;
this module parses options, shows progress and formats the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from periscope.cli._common import (
    add_device_argument,
    apply_device,
    occluder_position,
    parse_xyz,
    setup_from_args,
)
from periscope.engine.errors import InputError


def parse_shape(text: str, *, name: str) -> tuple[int, int]:
    """``ROWS,COLS`` or ``ROWSxCOLS`` (positive integers)."""
    parts = re.split(r"[,x]", text.strip().lower())
    try:
        values = [int(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 2 or min(values) < 1:
        raise InputError(f"{name}: expected ROWS,COLS (positive integers), got '{text}'")
    return (values[0], values[1])


def _add_transport(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "transport",
        help="A(p_o) by the OpenCL kernel against the NumPy oracle",
        description="Compute the light-transport matrix A once with the OpenCL kernel "
        "(after one warm-up run; the median of --repeats runs) and once with the float64 "
        "NumPy oracle, in this process, and print both times, their ratio, the kernel's "
        "rays per second (M*N*L / time), the largest difference max|A_k-A_o|/max|A_o| "
        "and the peak resident memory. Default: the nature2019 preset at full size "
        "(15,876 x 1,044, L = 64); the oracle then takes several minutes.",
    )
    p.add_argument(
        "--setup",
        default="nature2019",
        metavar="S",
        help="setup TOML file or preset (default: nature2019)",
    )
    p.add_argument("--wall", metavar="ROWS,COLS", help="wall grid (default: the setup's)")
    p.add_argument("--scene", metavar="ROWS,COLS", help="scene grid (default: the setup's)")
    p.add_argument(
        "--subsamples",
        type=int,
        metavar="S",
        help="samples per patch axis, L = S*S (default: the setup's)",
    )
    p.add_argument(
        "--occluder",
        metavar="X,Y,Z",
        help="anchor position in metres (default: the setup's position)",
    )
    p.add_argument(
        "--visibility",
        choices=("auto", "rays", "area"),
        default="auto",
        help="kernel: ray casting, or the exact cell coverage of a flat plate "
        "(default auto: area for a plate, rays otherwise)",
    )
    p.add_argument(
        "--repeats", type=int, default=3, help="timed kernel runs after the warm-up (default 3)"
    )
    p.add_argument(
        "--no-oracle", action="store_true", help="time the kernel only (no ratio, no comparison)"
    )
    p.add_argument(
        "--peak-gflops",
        type=float,
        default=160.0,
        metavar="G",
        help="the device's peak single-precision GFLOP/s for the fraction of peak "
        "(default 160: two AVX2/FMA cores)",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the figures as JSON")
    add_device_argument(p)
    p.set_defaults(func=run_transport)


def _add_common_job_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--setup",
        default="nature2019",
        metavar="S",
        help="setup TOML file or preset (default: nature2019)",
    )
    p.add_argument(
        "--ambient",
        type=float,
        default=0.2,
        help="ambient light as a fraction of the mean signal (default 0.2)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed of every capture (default 0)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a fast look, not the reported figures: a 63 x 63 wall grid and fewer points "
        "per refinement axis of the search",
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the figures as JSON")
    add_device_argument(p)


def _add_pipeline(sub: argparse._SubParsersAction) -> None:
    from periscope.engine.sim.scenes import BUILTIN_SCENES, PHOTOGRAPHS, SYNTHETIC_SCENES

    p = sub.add_parser(
        "pipeline",
        help="localization error, PSNR/SSIM, auto vs swept lambda, time per stage",
        description="Simulate captures of built-in scenes with the simulator's finer model, "
        "photon noise and ambient light (no inverse crime), run the whole job on each "
        "(localize, reconstruct) and print the localization error (cm), PSNR/SSIM of the "
        "reconstruction at the estimated and at the true position, the automatic lambda "
        "against the best of a fixed-lambda sweep, seconds per stage and the peak resident "
        "memory. Default: nature2019 at full size, the four drawn scenes at 1e6 and 1e5 "
        "photo-electrons with 20 %% ambient light (tens of minutes on a few CPU cores).",
    )
    p.add_argument(
        "--scenes",
        nargs="+",
        default=list(SYNTHETIC_SCENES),
        choices=list(BUILTIN_SCENES),
        metavar="NAME",
        help=f"built-in scenes (default: the drawn ones, {', '.join(SYNTHETIC_SCENES)}; "
        f"photographs: {', '.join(PHOTOGRAPHS)})",
    )
    p.add_argument(
        "--photons",
        nargs="+",
        type=float,
        default=[1e6, 1e5],
        metavar="P",
        help="photo-electrons at the brightest pixel (default: 1e6 1e5)",
    )
    _add_common_job_options(p)
    p.set_defaults(func=run_pipeline)


def _add_mismatch(sub: argparse._SubParsersAction) -> None:
    from periscope.engine.sim.mismatch import MISMATCHES
    from periscope.engine.sim.scenes import BUILTIN_SCENES

    p = sub.add_parser(
        "mismatch",
        help="how far simulated model mismatch moves the occluder estimate",
        description="Simulate captures with each model mismatch (fall-off exponent 18, "
        "rounded plate corner, thicker stand, tilted plate, wall albedo, vignetting, a "
        "second bounce; and none), invert each with the nominal setup and print where the "
        "estimate lands, how far it moves from the no-mismatch estimate and from the truth "
        "(cm, per axis) and the reconstruction's PSNR. Kinds: "
        + "; ".join(f"{k}: {v}" for k, v in MISMATCHES.items()).replace("%", "%%"),
    )
    p.add_argument(
        "--kinds",
        nargs="+",
        default=list(MISMATCHES),
        choices=list(MISMATCHES),
        metavar="KIND",
        help="mismatch kinds (default: all; 'none' always runs first)",
    )
    p.add_argument(
        "--no-flat-field",
        action="store_true",
        help="skip the second run of albedo and vignetting with the capture divided by a "
        "simulated flat field of the bare wall (KIND+flat)",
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
    _add_common_job_options(p)
    p.set_defaults(func=run_mismatch)


def _add_video(sub: argparse._SubParsersAction) -> None:
    from periscope.engine.sim.scenes import BUILTIN_SCENES

    p = sub.add_parser(
        "video",
        help="frames per second with the occluder known, against per-frame from scratch",
        description="Simulate a built-in scene drifting by half a patch per frame (finer "
        "model, photon noise, ambient light), reconstruct the sequence with the cached "
        "transport matrix and normal system (periscope video) and, for the first frames, "
        "from scratch per frame (transport, normal system, automatic lambda, cold solve); "
        "print the seconds per RGB frame, frames per second, the ratio and the PSNR of both.",
    )
    p.add_argument("--setup", default="nature2019", metavar="S", help="default: nature2019")
    p.add_argument(
        "--scene", default="mushroom", choices=list(BUILTIN_SCENES), help="default: mushroom"
    )
    p.add_argument("--frames", type=int, default=16, help="frames of the sequence (default 16)")
    p.add_argument(
        "--baseline-frames", type=int, default=2, help="frames done from scratch (default 2)"
    )
    p.add_argument("--photons", type=float, default=1e6, help="default 1e6")
    p.add_argument("--ambient", type=float, default=0.2, help="default 0.2")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the first frame")
    p.add_argument(
        "--iterations", type=int, default=100, help="FISTA iterations per frame at most (100)"
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the figures as JSON")
    add_device_argument(p)
    p.set_defaults(func=run_video)


def _add_scaling(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "scaling",
        help="how the transport kernel's time grows with M, N and L",
        description="Time one A(p_o) on the setup's grids and on grids varied one factor at "
        "a time: wall 63x63, 126x126, 252x252; scene 15x18, 29x36, 58x72; L = 16, 64, 256 "
        "samples per patch. Prints seconds, nanoseconds per M*N*L and each time as a ratio "
        "to the base grid's beside the ratio of M*N*L.",
    )
    p.add_argument("--setup", default="nature2019", metavar="S", help="default: nature2019")
    p.add_argument(
        "--visibility",
        choices=["auto", "rays", "area"],
        default="auto",
        help="kernel (default auto: area for a plate)",
    )
    p.add_argument("--repeats", type=int, default=2, help="timed runs per grid (default 2)")
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the figures as JSON")
    add_device_argument(p)
    p.set_defaults(func=run_scaling)


#: name -> function adding that benchmark's parser.
BENCHMARKS: dict[str, Callable[[argparse._SubParsersAction], None]] = {
    "transport": _add_transport,
    "pipeline": _add_pipeline,
    "mismatch": _add_mismatch,
    "video": _add_video,
    "scaling": _add_scaling,
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmarks against a baseline run in the same process",
        description="Benchmarks; each prints its figures and a ratio against a baseline "
        "measured in the same process. Speed is reported here, never asserted by tests.",
    )
    benches = p.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    for add in BENCHMARKS.values():
        add(benches)


#: The paper's time to localize (18 min) and reconstruct (48 s), seconds.
PUBLISHED_JOB_S = 18 * 60 + 48


def _count_bar(desc: str) -> tuple[Any, Callable[[int, int], None]]:
    """A tqdm bar on stderr (off when not a terminal) and its ``progress(done, total)``."""
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, leave=False, disable=None)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    return bar, progress


def _machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


def run_transport(args: argparse.Namespace) -> int:

    from periscope.engine.bench.transport import bench_transport

    setup = setup_from_args(args)
    if args.wall:
        setup = setup.with_wall_shape(parse_shape(args.wall, name="--wall"))
    if args.scene:
        setup = setup.with_scene_shape(parse_shape(args.scene, name="--scene"))
    if args.subsamples is not None:
        if not 1 <= args.subsamples <= 64:
            raise InputError(f"--subsamples: expected 1 to 64, got {args.subsamples}")
        setup = setup.with_subsamples(args.subsamples)
    if args.repeats < 1:
        raise InputError(f"--repeats: expected at least 1, got {args.repeats}")
    if not args.peak_gflops > 0:
        raise InputError(f"--peak-gflops: expected a positive number, got {args.peak_gflops}")
    if args.occluder:
        position = parse_xyz(args.occluder)
        setup = setup.with_occluder_position(position)
    else:
        position = occluder_position(args, setup)
    if args.visibility == "area" and not setup.occluder.is_flat_plate:
        raise InputError("--visibility area needs an occluder made of one flat plate")
    apply_device(args)

    m, n, s = setup.wall.size, setup.scene.size, setup.scene.subsamples
    (wr, wc), (sr, sc) = setup.wall.shape, setup.scene.shape
    px, py, pz = position
    print(f"bench transport: {setup.name}, occluder at ({px:.3f}, {py:.3f}, {pz:.3f}) m")
    print(
        f"  A: {m:,} x {n:,} (wall {wr}x{wc}, scene {sr}x{sc}), L = {s * s}, "
        f"{setup.occluder.triangle_count} triangles -> {m * n * s * s:,} rays"
    )
    sys.stdout.flush()

    # The oracle takes minutes at full size: a bar on stderr (off when not a terminal).
    bar, progress = _count_bar("oracle")

    try:
        r = bench_transport(
            setup,
            position,
            repeats=args.repeats,
            oracle=not args.no_oracle,
            oracle_progress=progress,
            visibility=args.visibility,
            peak_gflops=args.peak_gflops,
        )
    finally:
        bar.close()

    runs = ", ".join(f"{t:.3f}" for t in r.kernel_runs_s)
    rows = [
        ("model set-up", f"{r.build_s:.3f}", "s", "once per setup: build, upload, sums W"),
        ("kernel warm-up", f"{r.warmup_s:.3f}", "s", "first run, not in the median"),
        ("kernel", f"{r.kernel_s:.3f}", "s", f"median of {len(r.kernel_runs_s)} ({runs})"),
        ("throughput", f"{r.rays_per_s:.3g}", "rays/s", "M*N*L / kernel time"),
        (
            "arithmetic",
            f"{r.gflops:.1f}",
            "GFLOP/s",
            f"{r.flop_per_ray:.0f} flop/ray of the direct evaluation; "
            f"{100 * r.peak_fraction:.0f} % of {r.peak_gflops:.0f} GFLOP/s peak",
        ),
    ]
    if r.oracle_s is not None and r.ratio is not None and r.comparison is not None:
        c = r.comparison
        rows += [
            ("oracle", f"{r.oracle_s:.3f}", "s", "NumPy, float64"),
            ("ratio", f"{r.ratio:.1f}", "x", "oracle / kernel"),
            (
                "max rel diff",
                f"{c.max_rel_diff:.1e}",
                "",
                f"max|A_k-A_o| / max|A_o|, worst at (m, n) = {c.worst_entry}, "
                f"{c.entries_over_1e4} entries over 1e-4",
            ),
        ]
    rows.append(
        (
            "peak memory",
            f"{r.peak_rss_bytes / 1024**2:.0f}",
            "MiB",
            f"ru_maxrss; {r.peak_rss_kernel_bytes / 1024**2:.0f} MiB after the kernel runs",
        )
    )
    print(f"  device: {r.device}; visibility: {r.visibility}")
    for label, value, unit, note in rows:
        print(f"  {label:<15}{value:>10} {unit:<7} {note}")
    if args.json:
        data = r.to_dict()
        data["machine"] = _machine()
        args.json.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.json}")
    if r.comparison is not None and r.comparison.max_rel_diff > 1e-4:
        print(
            "warning: kernel and oracle differ by more than 1e-4 relative",
            file=sys.stderr,
        )
    return 0


# ------------------------------------------------------- pipeline and mismatch


def _table(headers: list[str], rows: list[list[str]], *, indent: str = "  ") -> str:
    """Right-aligned columns (the first left-aligned), one header line and a rule."""
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)
    ]

    def line(cells: list[str]) -> str:
        out = [cells[0].ljust(widths[0])]
        out += [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return indent + "  ".join(out).rstrip()

    rule = indent + "  ".join("-" * w for w in widths)
    return "\n".join([line(headers), rule, *(line(r) for r in rows)])


def _xyz_cm(v: tuple[float, float, float]) -> str:
    return f"{v[0]:+.2f} {v[1]:+.2f} {v[2]:+.2f}"


def _progress(desc: str):
    from tqdm import tqdm

    bar = tqdm(
        total=1000,
        desc=desc,
        file=sys.stderr,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
    )

    def update(label: str, fraction: float) -> None:
        bar.set_description(f"{desc} [{label}]", refresh=False)
        bar.n = max(bar.n, int(1000 * min(max(fraction, 0.0), 1.0)))
        bar.refresh()

    return bar, update


def _job_setup(args: argparse.Namespace):
    if not 0 <= args.ambient < 10:
        raise InputError(f"--ambient: expected a fraction between 0 and 10, got {args.ambient}")
    setup = setup_from_args(args)
    if setup.occluder.position is None:
        raise InputError("the setup has no [occluder] position (the truth to compare with)")
    apply_device(args)
    return setup


def _write_json(path: Path | None, data: dict[str, Any]) -> None:
    if path is None:
        return
    data["partial"] = False
    data["machine"] = _machine()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {path}")


def _write_partial(path: Path | None, benchmark: str, cases: list[Any]) -> None:
    """The cases finished so far, so that a long run that is stopped leaves its figures."""
    if path is None:
        return
    from dataclasses import asdict

    data = {"benchmark": benchmark, "partial": True, "cases": [asdict(c) for c in cases]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


def run_pipeline(args: argparse.Namespace) -> int:
    from periscope.engine.bench.pipeline import QUICK_WALL, PipelineCase, bench_pipeline

    setup = _job_setup(args)
    if any(not p > 0 for p in args.photons):
        raise InputError("--photons: expected positive numbers")
    wall = QUICK_WALL if args.quick else setup.wall.shape
    px, py, pz = setup.occluder.position
    print(
        f"bench pipeline: {setup.name}, wall {wall[0]}x{wall[1]}, scene "
        f"{setup.scene.shape[0]}x{setup.scene.shape[1]}, occluder at ({px:.3f}, {py:.3f}, "
        f"{pz:.3f}) m, {100 * args.ambient:.0f} % ambient, seed {args.seed}"
        + (" (--quick)" if args.quick else "")
    )
    sys.stdout.flush()
    bar, update = _progress("pipeline")

    finished: list[PipelineCase] = []

    def done(c: PipelineCase) -> None:
        finished.append(c)
        _write_partial(args.json, "pipeline", finished)
        bar.write(
            f"  {c.scene} {c.photons:.0e}: error {c.error_cm:.2f} cm, PSNR "
            f"{c.psnr_est_db:.2f} dB (true position {c.psnr_true_db:.2f} dB)",
            file=sys.stdout,
        )

    try:
        r = bench_pipeline(
            setup,
            scenes=args.scenes,
            photons=args.photons,
            ambient=args.ambient,
            seed=args.seed,
            quick=args.quick,
            progress=update,
            on_case=done,
        )
    finally:
        bar.close()

    print("\nlocalization (anchor; error = estimate - truth) and reconstruction (automatic lambda)")
    rows = [
        [
            c.scene,
            f"{c.photons:.0e}",
            f"{c.error_cm:.2f}",
            _xyz_cm(c.error_axes_cm),
            f"{c.subspace_error_cm:.2f}",
            f"{c.psnr_est_db:.2f}",
            f"{c.psnr_true_db:.2f}",
            f"{c.psnr_est_db - c.psnr_true_db:+.2f}",
            f"{c.psnr_est_registered_db:.2f}",
            f"{c.ssim_est:.3f}",
            f"{c.ssim_true:.3f}",
        ]
        for c in r.cases
    ]
    print(
        _table(
            [
                "scene",
                "photons",
                "err cm",
                "dx dy dz cm",
                "stage-1 cm",
                "PSNR est",
                "PSNR true",
                "diff dB",
                "est regist.",
                "SSIM est",
                "SSIM true",
            ],
            rows,
        )
    )
    print(
        "(est regist.: the estimate's image moved back by the displacement its x, z error "
        "implies, against the truth; a diagnostic)"
    )
    print("\nautomatic lambda against the best of a fixed-lambda sweep (PSNR, dB)")
    rows = [
        [
            c.scene,
            f"{c.photons:.0e}",
            "/".join(f"{v:.0e}" for v in c.sweep_est.auto_lambda),
            f"{c.sweep_est.auto_psnr_db:.2f}",
            f"{c.sweep_est.best_lambda:.0e}",
            f"{c.sweep_est.best_psnr_db:.2f}",
            f"{c.sweep_est.gap_db:.2f}",
            f"{c.sweep_true.auto_psnr_db:.2f}",
            f"{c.sweep_true.best_psnr_db:.2f}",
            f"{c.sweep_true.gap_db:.2f}",
        ]
        for c in r.cases
    ]
    print(
        _table(
            [
                "scene",
                "photons",
                "auto lambda R/G/B",
                "auto",
                "best lambda",
                "best",
                "gap",
                "auto@true",
                "best@true",
                "gap@true",
            ],
            rows,
        )
    )
    print("\nseconds per stage")
    rows = [
        [
            c.scene,
            f"{c.photons:.0e}",
            f"{c.timings.get('simulate', 0):.1f}",
            f"{c.timings.get('localize', 0):.1f}",
            f"{c.timings.get('transport', 0):.1f}",
            f"{c.timings.get('reconstruct', 0):.1f}",
            f"{c.timings.get('total', 0):.1f}",
            f"{c.timings.get('sweep_est', 0) + c.timings.get('sweep_true', 0):.1f}",
            f"{c.peak_rss_bytes / 1024**2:.0f}",
        ]
        for c in r.cases
    ]
    print(
        _table(
            [
                "scene",
                "photons",
                "simulate",
                "localize",
                "transport",
                "reconstruct",
                "job total",
                "sweeps",
                "peak MiB",
            ],
            rows,
        )
    )
    print(
        f"  shared: fine transport of the simulator {r.fine_transport_s:.1f} s, A and normal "
        f"system at the true position {r.true_system_s:.1f} s; benchmark {r.total_s:.0f} s, "
        f"peak memory {r.peak_rss_bytes / 1024**2:.0f} MiB (ru_maxrss)"
    )
    jobs = [c.timings.get("total", 0.0) for c in r.cases]
    if jobs:
        median = float(sorted(jobs)[len(jobs) // 2])
        print(
            f"  job (localize + reconstruct) median {median:.1f} s: "
            f"{PUBLISHED_JOB_S / max(median, 1e-9):.0f}x the published "
            f"{PUBLISHED_JOB_S // 60:.0f} min {PUBLISHED_JOB_S % 60:.0f} s "
            "(MATLAB, 18 min + 48 s; a constant from the paper, not run here)"
        )
    _write_json(args.json, r.to_dict())
    return 0


def run_mismatch(args: argparse.Namespace) -> int:
    from periscope.engine.bench.pipeline import QUICK_WALL, MismatchCase, bench_mismatch

    setup = _job_setup(args)
    if not args.photons > 0:
        raise InputError("--photons: expected a positive number")
    wall = QUICK_WALL if args.quick else setup.wall.shape
    px, py, pz = setup.occluder.position
    print(
        f"bench mismatch: {setup.name}, wall {wall[0]}x{wall[1]}, scene '{args.scene}', "
        f"occluder at ({px:.3f}, {py:.3f}, {pz:.3f}) m, {args.photons:.0e} photo-electrons, "
        f"{100 * args.ambient:.0f} % ambient, seed {args.seed}"
        + (" (--quick)" if args.quick else "")
    )
    sys.stdout.flush()
    bar, update = _progress("mismatch")

    finished: list[MismatchCase] = []

    def done(c: MismatchCase) -> None:
        finished.append(c)
        _write_partial(args.json, "mismatch", finished)
        bar.write(
            f"  {c.kind}: moved {c.shift_norm_cm:.2f} cm, error {c.error_norm_cm:.2f} cm, "
            f"PSNR {c.psnr_est_db:.2f} dB",
            file=sys.stdout,
        )

    try:
        r = bench_mismatch(
            setup,
            kinds=args.kinds,
            scene=args.scene,
            photons=args.photons,
            ambient=args.ambient,
            seed=args.seed,
            quick=args.quick,
            progress=update,
            on_case=done,
            flat_field=not args.no_flat_field,
        )
    finally:
        bar.close()

    print("\nestimate under each mismatch (inversion with the nominal setup); offsets in cm")
    rows = [
        [
            c.kind,
            f"{c.estimate[0]:.4f} {c.estimate[1]:.4f} {c.estimate[2]:.4f}",
            _xyz_cm(c.shift_cm),
            f"{c.shift_norm_cm:.2f}",
            _xyz_cm(c.error_cm),
            f"{c.error_norm_cm:.2f}",
            f"{np.linalg.norm(c.subspace_error_cm):.2f}",
            f"{c.psnr_est_db:.2f}",
            f"{c.psnr_true_db:.2f}",
        ]
        for c in r.cases
    ]
    print(
        _table(
            [
                "mismatch",
                "estimate x y z (m)",
                "moved dx dy dz",
                "|moved|",
                "error dx dy dz",
                "|error|",
                "stage-1 |err|",
                "PSNR est",
                "PSNR true",
            ],
            rows,
        )
    )
    print(
        "  moved: from the no-mismatch estimate; error: from the truth; stage-1: the subspace "
        "search before the model-fit polish; PSNR true: reconstruction at the true position"
    )
    moved = [c.kind for c in r.cases if c.shift_norm_cm > 1.0]
    if moved:
        print(f"  note: moved by more than 1 cm: {', '.join(moved)}")
    print(f"  benchmark {r.total_s:.0f} s, peak memory {r.peak_rss_bytes / 1024**2:.0f} MiB")
    _write_json(args.json, r.to_dict())
    return 0


def run_video(args: argparse.Namespace) -> int:
    import numpy as np

    from periscope.engine.bench.video import bench_video

    setup = setup_from_args(args)
    if args.iterations < 1 or args.frames < 2 or args.baseline_frames < 1:
        raise InputError("--iterations and --baseline-frames must be at least 1, --frames 2")
    apply_device(args)
    r = bench_video(
        setup,
        scene=args.scene,
        frames=args.frames,
        photons=args.photons,
        ambient=args.ambient,
        seed=args.seed,
        baseline_frames=args.baseline_frames,
        max_iter=args.iterations,
    )
    (wr, wc), (sr, sc) = r.wall_shape, r.scene_shape
    print(
        f"bench video: {r.setup}, wall {wr}x{wc}, scene {sr}x{sc}, {r.frames} frames of "
        f"'{r.scene}' drifting, {r.photons:.0e} photo-electrons, {100 * r.ambient:.0f} % ambient"
    )
    print(f"  device: {r.device}")
    iters = f"{int(np.median(r.iterations))}" if r.iterations else "-"
    rows = [
        ("set-up", f"{r.setup_s:.2f}", "s", "A(p) and the normal system, once"),
        ("first frame", f"{r.first_frame_s:.2f}", "s", "with the automatic lambda"),
        ("per frame", f"{1e3 * r.seconds_per_frame:.0f}", "ms", f"median; {iters} iterations"),
        ("frame rate", f"{r.frames_per_second:.1f}", "fps", "1 / per frame"),
        ("baseline", f"{r.baseline_s_per_frame:.2f}", "s", "per frame from scratch"),
        ("ratio", f"{r.ratio:.0f}", "x", "baseline / cached per frame"),
        (
            "PSNR",
            f"{np.mean(r.psnr_db):.2f}",
            "dB",
            f"cached, mean over frames (baseline {np.mean(r.psnr_baseline_db):.2f} dB "
            f"on its {len(r.psnr_baseline_db)})",
        ),
        ("peak memory", f"{r.peak_rss_bytes / 1024**2:.0f}", "MiB", "ru_maxrss"),
    ]
    for label, value, unit, note in rows:
        print(f"  {label:<15}{value:>10} {unit:<7} {note}")
    if args.json:
        data = r.to_dict()
        data["machine"] = _machine()
        args.json.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def run_scaling(args: argparse.Namespace) -> int:
    from periscope.engine.bench.transport import bench_scaling

    setup = setup_from_args(args)
    if args.visibility == "area" and not setup.occluder.is_flat_plate:
        raise InputError("--visibility area needs an occluder made of one flat plate")
    if args.repeats < 1:
        raise InputError(f"--repeats: expected at least 1, got {args.repeats}")
    apply_device(args)
    bar, progress = _count_bar("grids")

    try:
        r = bench_scaling(
            setup, visibility=args.visibility, repeats=args.repeats, progress=progress
        )
    finally:
        bar.close()
    print(f"bench scaling: {r.setup}, visibility {r.visibility}; device: {r.device}")
    rows = []
    for pt in [r.base, *r.points]:
        (wr, wc), (sr, sc) = pt.wall_shape, pt.scene_shape
        rows.append(
            [
                f"{wr}x{wc}",
                f"{sr}x{sc}",
                f"{pt.l_samples}",
                f"{pt.rays:.3g}",
                f"{pt.setup_s:.2f}",
                f"{pt.kernel_s:.3f}",
                f"{1e9 * pt.kernel_s / pt.rays:.2f}",
                f"{pt.kernel_s / r.base.kernel_s:.2f}",
                f"{pt.rays / r.base.rays:.2f}",
            ]
        )
    headers = ["wall", "scene", "L", "M*N*L", "set-up s", "kernel s", "ns/ray", "time x", "MNL x"]
    print(_table(headers, rows))
    print(f"  peak memory {r.peak_rss_bytes / 1024**2:.0f} MiB (ru_maxrss)")
    if args.json:
        data = r.to_dict()
        data["machine"] = _machine()
        args.json.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
