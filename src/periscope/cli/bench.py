"""``periscope bench``: benchmarks printed as ratios against a baseline.

Each benchmark is a sub-subcommand registered in :data:`BENCHMARKS`:
``bench transport`` (kernel against oracle), ``bench scaling``, ``bench
pipeline`` (accuracy, time and memory of the whole job), ``bench mismatch``
(how far simulated model mismatch moves the occluder estimate), ``bench
video``, ``bench throughput`` (jobs per minute on a Dask cluster) and
``bench honest`` (the whole job on simulated captures with what the model
leaves out) and ``bench markdown`` (the tables of ``docs/`` from saved JSON).
The measuring lives in :mod:`periscope.engine.bench`, the tables in
:mod:`periscope.engine.bench.tables`; this module parses the options and
:mod:`periscope.cli.bench_run` runs them.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from periscope.cli._common import add_device_argument, add_scheduler_argument
from periscope.cli.bench_honest import run_honest
from periscope.cli.bench_run import (
    run_compare,
    run_markdown,
    run_meshes,
    run_mismatch,
    run_pipeline,
    run_real,
    run_scaling,
    run_throughput,
    run_transport,
    run_video,
)
from periscope.engine.bench.peak import DEFAULT_PEAK_GFLOPS


def _add_output_options(p: argparse.ArgumentParser) -> None:
    """``--json OUT`` and ``--markdown OUT``: the figures as JSON and as Markdown tables."""
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the figures as JSON")
    p.add_argument(
        "--markdown",
        type=Path,
        metavar="OUT",
        help="also write the tables as Markdown (as 'periscope bench markdown' makes them)",
    )


def _add_peak_option(p: argparse.ArgumentParser, purpose: str) -> None:
    """``--peak-gflops``: the device's peak rate assumed by a benchmark's ``purpose``."""
    p.add_argument(
        "--peak-gflops",
        type=float,
        default=DEFAULT_PEAK_GFLOPS,
        metavar="G",
        help=f"the device's peak single-precision GFLOP/s {purpose} "
        "(default 160: two AVX2/FMA cores)",
    )


def _add_markdown(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "markdown",
        help="re-make the Markdown tables of docs/ from benchmark JSON files",
        description="Read the JSON files that 'periscope bench ... --json' wrote and write "
        "their tables as one Markdown page, naming the machine and the date of each run. "
        "Results of the same benchmark (say, the pipeline with two noise seeds) share one "
        "table. docs/accuracy.md and docs/performance.md are made this way.",
    )
    p.add_argument("results", nargs="+", type=Path, metavar="RESULT.json")
    p.add_argument("--out", type=Path, required=True, metavar="OUT.md", help="output file")
    p.add_argument("--title", default="Benchmark results", help="the page's heading")
    p.add_argument(
        "--part",
        choices=["accuracy", "performance"],
        help="only the tables of this part (default: all)",
    )
    p.set_defaults(func=run_markdown)


def _add_real(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "real",
        help="the whole job on real captures against their recorded position and image",
        description="Each DIR holds a capture (any format 'periscope run' accepts), its "
        "setup.toml and meshes, optionally truth.npy (the displayed image, float rows x cols "
        "x 3 in [0, 1], the scene convention) and manifest.toml ([occluder] position and "
        "uncertainty in metres; capture, setup and truth file names). Runs the whole job "
        "(with --known-position the reconstruction alone at the manifest's position) and "
        "prints the error and its uncertainty, the correlation and PSNR against truth.npy, "
        "lambda, chi2/nu of the fit per channel and the seconds per stage.",
    )
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR")
    p.add_argument(
        "--known-position",
        action="store_true",
        help="reconstruct at the manifest's [occluder] position instead of localizing",
    )
    _add_output_options(p)
    add_device_argument(p)
    p.set_defaults(func=run_real)


def _add_compare(sub: argparse._SubParsersAction) -> None:
    from periscope.engine.bench.compare import MAX_PSNR_LOSS_DB, MAX_SLOWDOWN

    p = sub.add_parser(
        "compare",
        help="two saved pipeline runs case by case: time, error, PSNR",
        description="Match the cases of pipeline results with those of a baseline (by "
        "scene, photo-electrons and noise seed) and print each one's error, PSNR at the "
        "estimate and job time in both, how far the estimate moved (mm) and the time ratio. "
        "Exit status 1 when a case is slower or worse than the tolerances.",
    )
    p.add_argument("results", nargs="+", type=Path, metavar="RESULT.json")
    p.add_argument("--baseline", nargs="+", type=Path, required=True, metavar="BASELINE.json")
    p.add_argument(
        "--max-slowdown",
        type=float,
        default=MAX_SLOWDOWN,
        metavar="F",
        help=f"largest relative increase of a job's time (default {MAX_SLOWDOWN})",
    )
    p.add_argument(
        "--max-psnr-loss",
        type=float,
        default=MAX_PSNR_LOSS_DB,
        metavar="DB",
        help=f"largest loss of PSNR at the estimate, dB (default {MAX_PSNR_LOSS_DB})",
    )
    p.add_argument("--markdown", type=Path, metavar="OUT", help="also write the table")
    p.set_defaults(func=run_compare)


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
        choices=("auto", "rays", "area", "coverage"),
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
    _add_peak_option(p, "for the fraction of peak")
    _add_output_options(p)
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
    _add_output_options(p)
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
    p.add_argument(
        "--compare",
        nargs="+",
        type=Path,
        metavar="BASELINE.json",
        help="also report each case's time and accuracy against a saved run and exit 1 "
        "when any case is more than 10 %% slower or 0.5 dB worse",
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


def _add_honest(sub: argparse._SubParsersAction) -> None:
    from periscope.engine.bench.honest import GEOMETRIES, PHOTONS, SCENES, SPLITS

    p = sub.add_parser(
        "honest",
        help="the whole job on simulated captures with what the model leaves out",
        description="Simulate captures the inversion's model does not make (the scene at 3 x 3 "
        "pixels per patch and a random sub-patch offset, light from 20 %% beyond the "
        "reconstruction window, a curved, coloured room light, RGGB sites, shot and read "
        "noise, 12- or 14-bit data numbers, the pipeline's demosaicing), run the whole job on "
        "each and print the localization error (cm), PSNR and correlation of the image at the "
        "estimate and at the true position against the truth, lambda, chi2/nu and the "
        "seconds. Every case (geometry, occluder position, scene, photo-electrons, seed) is "
        "fixed in the benchmark's code; the tune split (for setting thresholds) and the report "
        "split (for the figures) share none. Default: the whole split, "
        f"{len(GEOMETRIES)} geometries x {len(PHOTONS)} photon levels x scenes x 3 positions "
        "(about a minute per capture on two CPU cores).",
    )
    p.add_argument(
        "--split", choices=SPLITS, default="report", help="which captures (default: report)"
    )
    p.add_argument(
        "--geometry",
        nargs="+",
        choices=GEOMETRIES,
        metavar="NAME",
        help=f"only these geometries ({', '.join(GEOMETRIES)}; default: both)",
    )
    scenes = sorted({s for names in SCENES.values() for s in names})
    p.add_argument(
        "--scenes",
        nargs="+",
        choices=scenes,
        metavar="NAME",
        help="only these scenes of the split (tune: "
        + ", ".join(SCENES["tune"])
        + "; report: "
        + ", ".join(SCENES["report"])
        + ")",
    )
    p.add_argument(
        "--photons",
        nargs="+",
        type=float,
        metavar="P",
        help="only these photo-electron levels (of " + ", ".join(f"{v:.0e}" for v in PHOTONS) + ")",
    )
    p.add_argument(
        "--cases",
        type=int,
        metavar="N",
        help="only the first N captures left (positions vary fastest)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="small grids and a tiny search: the mechanics, not the figures (for tests)",
    )
    p.add_argument(
        "--scene-margin",
        type=float,
        default=0.0,
        metavar="F",
        help="the inversion's [scene] margin: model light from F of the window beyond it "
        "on each side, as a user who knows the room is lit would set it (default 0: the "
        "window alone)",
    )
    _add_output_options(p)
    add_device_argument(p)
    p.set_defaults(func=run_honest)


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
    _add_output_options(p)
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
        choices=("auto", "rays", "area", "coverage"),
        default="auto",
        help="kernel (default auto: area for a plate)",
    )
    p.add_argument("--repeats", type=int, default=2, help="timed runs per grid (default 2)")
    _add_output_options(p)
    add_device_argument(p)
    p.set_defaults(func=run_scaling)


def _add_throughput(sub: argparse._SubParsersAction) -> None:
    from periscope.engine.bench.throughput import DEFAULT_SCENE, DEFAULT_WALL

    wall, scene = "x".join(map(str, DEFAULT_WALL)), "x".join(map(str, DEFAULT_SCENE))
    p = sub.add_parser(
        "throughput",
        help="jobs per minute on a Dask cluster with 1, 2, ... workers, and the speed-up",
        description="Run jobs (localize, reconstruct, the result files) on the Dask cluster "
        "of --scheduler, pinned to the first k of its workers for each k of --workers: one "
        "job alone (its wall time), then --jobs jobs at once (jobs per minute); print the "
        "speed-up over one worker and the ratio to one job run in this process, each task's "
        "compute time, the scheduler's overhead per task and the bytes a job moves, and "
        "where one scheduler and one 1 Gbit/s link would stop the growth. Without "
        "--scheduler a cluster of max(--workers) single-threaded worker processes is "
        f"started on loopback. Default job: the setup on a {wall} wall, {scene} scene.",
    )
    p.add_argument("--setup", default="nature2019", metavar="S", help="default: nature2019")
    p.add_argument("--wall", metavar="ROWS,COLS", help=f"wall grid (default {wall})")
    p.add_argument("--scene", metavar="ROWS,COLS", help=f"scene grid (default {scene})")
    p.add_argument("--jobs", type=int, default=8, help="jobs at once per count (default 8)")
    p.add_argument(
        "--workers",
        type=int,
        nargs="+",
        default=[1, 2],
        metavar="K",
        help="counts of workers to measure (default: 1 2)",
    )
    add_scheduler_argument(p)
    p.add_argument("--photons", type=float, default=1e6, help="default 1e6")
    p.add_argument(
        "--known-position",
        action="store_true",
        help="reconstruct at the setup's [occluder] position instead of localizing",
    )
    _add_output_options(p)
    add_device_argument(p)
    p.set_defaults(func=run_throughput)


def _add_meshes(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "meshes",
        help="how the mesh kernel's time grows with the triangles and the wall",
        description="Time one A(p_o) of the exact-coverage mesh kernel for a closed sphere "
        "of the preset plate's size, at the setup's occluder position, with 12, 100, 336, "
        "1000 and 5000 triangles on 63x63, 126x126 and 252x252 walls, and the same sphere as "
        "an open triangle soup (up to --open-up-to triangles).",
    )
    p.add_argument("--setup", default="nature2019", metavar="S", help="default: nature2019")
    p.add_argument(
        "--triangles",
        default="12,100,336,1000,5000",
        help="comma-separated triangle counts (default 12,100,336,1000,5000)",
    )
    p.add_argument(
        "--walls", default="63,126,252", help="comma-separated wall sizes (default 63,126,252)"
    )
    p.add_argument("--repeats", type=int, default=2, help="timed runs per point (default 2)")
    p.add_argument(
        "--open-up-to",
        type=int,
        default=5000,
        metavar="T",
        help="time the open soup only for spheres of at most T triangles (default 5000)",
    )
    _add_peak_option(p, "for the ray-casting column")
    _add_output_options(p)
    add_device_argument(p)
    p.set_defaults(func=run_meshes)


#: name -> function adding that benchmark's parser.
BENCHMARKS: dict[str, Callable[[argparse._SubParsersAction], None]] = {
    "transport": _add_transport,
    "pipeline": _add_pipeline,
    "mismatch": _add_mismatch,
    "video": _add_video,
    "scaling": _add_scaling,
    "meshes": _add_meshes,
    "markdown": _add_markdown,
    "compare": _add_compare,
    "real": _add_real,
    "honest": _add_honest,
    "throughput": _add_throughput,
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
