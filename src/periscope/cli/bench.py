"""``periscope bench``: benchmarks printed as ratios against a baseline.

Each benchmark is a sub-subcommand (``bench transport``; later ones such as
``bench pipeline`` register next to it in :data:`BENCHMARKS`). The measuring
lives in :mod:`periscope.engine.bench`; this module parses options, shows
progress and formats the figures.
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
        "--repeats", type=int, default=3, help="timed kernel runs after the warm-up (default 3)"
    )
    p.add_argument(
        "--no-oracle", action="store_true", help="time the kernel only (no ratio, no comparison)"
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the figures as JSON")
    add_device_argument(p)
    p.set_defaults(func=run_transport)


#: name -> function adding that benchmark's parser.
BENCHMARKS: dict[str, Callable[[argparse._SubParsersAction], None]] = {
    "transport": _add_transport,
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


def _machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


def run_transport(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from periscope.engine.bench import bench_transport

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
    if args.occluder:
        position = parse_xyz(args.occluder)
        setup = setup.with_occluder_position(position)
    else:
        position = occluder_position(args, setup)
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
    bar = tqdm(total=n, desc="oracle", unit="patch", leave=False, disable=None)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    try:
        r = bench_transport(
            setup,
            position,
            repeats=args.repeats,
            oracle=not args.no_oracle,
            oracle_progress=progress,
        )
    finally:
        bar.close()

    runs = ", ".join(f"{t:.3f}" for t in r.kernel_runs_s)
    rows = [
        ("kernel build", f"{r.build_s:.3f}", "s", "program build + upload (on-disk caches count)"),
        ("kernel warm-up", f"{r.warmup_s:.3f}", "s", "first run, not in the median"),
        ("kernel", f"{r.kernel_s:.3f}", "s", f"median of {len(r.kernel_runs_s)} ({runs})"),
        ("throughput", f"{r.rays_per_s:.3g}", "rays/s", "M*N*L / kernel time"),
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
    print(f"  device: {r.device}")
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
