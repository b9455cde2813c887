"""Running ``periscope bench ...``: validate the options, show progress, print the tables.

The figures come back as the benchmark's JSON dict; the tables printed,
written with ``--markdown`` and re-made by ``periscope bench markdown`` all
come from :mod:`periscope.engine.bench.tables`, so they are the same.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

from periscope.cli._common import apply_device, occluder_position, parse_xyz, setup_from_args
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


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else the platform's word for it."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """Where and when a benchmark ran: recorded in its JSON and named in ``docs/``."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def _count_bar(desc: str) -> tuple[Any, Callable[[int, int], None]]:
    """A tqdm bar on stderr (off when not a terminal) and its ``progress(done, total)``."""
    from tqdm import tqdm

    bar = tqdm(total=None, desc=desc, leave=False, disable=None)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    return bar, progress


def _progress(desc: str) -> tuple[Any, Callable[[str, float], None]]:
    """A tqdm bar of a job's stages and its ``update(stage, fraction)``."""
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


def _finish(args: argparse.Namespace, data: dict[str, Any]) -> None:
    """Print the tables of ``data`` and write ``--json`` and ``--markdown``."""
    from periscope.engine.bench.tables import render_markdown, render_text, tables_for

    data["partial"] = False
    data["machine"] = machine()
    print()
    print(render_text(tables_for(data)))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.markdown is not None:
        title = f"periscope bench {data['benchmark']}"
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(render_markdown([data], title=title, part=None))
        print(f"wrote {args.markdown}")


def _run_cases(
    args: argparse.Namespace,
    benchmark: str,
    run: Callable[[Callable[[str, float], None], Callable[[Any], None]], Any],
    line: Callable[[Any], str],
) -> Any:
    """``run(progress, on_case)`` under a progress bar; each finished case is printed
    (``line(case)``) and the cases so far written to ``--json`` as a partial result."""
    bar, update = _progress(benchmark)
    finished: list[Any] = []

    def done(case: Any) -> None:
        finished.append(case)
        _write_partial(args.json, benchmark, finished)
        bar.write(line(case), file=sys.stdout)

    try:
        return run(update, done)
    finally:
        bar.close()


def _write_partial(path: Path | None, benchmark: str, cases: list[Any]) -> None:
    """The cases finished so far, so that a long run that is stopped leaves its figures."""
    if path is None:
        return
    data = {"benchmark": benchmark, "partial": True, "cases": [asdict(c) for c in cases]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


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
    _check_peak(args)
    if args.occluder:
        position = parse_xyz(args.occluder)
        setup = setup.with_occluder_position(position)
    else:
        position = occluder_position(args, setup)
    if args.visibility == "area" and not setup.occluder.is_flat_plate:
        raise InputError("--visibility area needs an occluder made of one flat plate")
    apply_device(args)

    m, n, s = setup.wall.size, setup.scene.size, setup.scene.subsamples
    px, py, pz = position
    print(f"bench transport: {setup.name}, occluder at ({px:.3f}, {py:.3f}, {pz:.3f}) m")
    print(f"  {setup.occluder.triangle_count} triangles -> {m * n * s * s:,} rays")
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
    _finish(args, r.to_dict())
    if r.comparison is not None and r.comparison.max_rel_diff > 1e-4:
        print("warning: kernel and oracle differ by more than 1e-4 relative", file=sys.stderr)
    return 0


def run_pipeline(args: argparse.Namespace) -> int:
    from periscope.engine.bench.pipeline import QUICK_WALL, PipelineCase, bench_pipeline

    setup = _job_setup(args)
    if any(not p > 0 for p in args.photons):
        raise InputError("--photons: expected positive numbers")
    # the baselines are read before the run: a bad file fails now, not after an hour
    baselines = _read_results(args.compare, benchmark="pipeline") if args.compare else []
    wall = QUICK_WALL if args.quick else setup.wall.shape
    px, py, pz = setup.occluder.position
    print(
        f"bench pipeline: {setup.name}, wall {wall[0]}x{wall[1]}, scene "
        f"{setup.scene.shape[0]}x{setup.scene.shape[1]}, occluder at ({px:.3f}, {py:.3f}, "
        f"{pz:.3f}) m, {100 * args.ambient:.0f} % ambient, seed {args.seed}"
        + (" (--quick)" if args.quick else "")
    )
    sys.stdout.flush()

    def line(c: PipelineCase) -> str:
        return (
            f"  {c.scene} {c.photons:.0e}: error {c.error_cm:.2f} cm, PSNR "
            f"{c.psnr_est_db:.2f} dB (true position {c.psnr_true_db:.2f} dB)"
        )

    r = _run_cases(
        args,
        "pipeline",
        lambda update, done: bench_pipeline(
            setup,
            scenes=args.scenes,
            photons=args.photons,
            ambient=args.ambient,
            seed=args.seed,
            quick=args.quick,
            progress=update,
            on_case=done,
        ),
        line,
    )
    data = r.to_dict()
    _finish(args, data)
    if baselines:
        from periscope.engine.bench.compare import MAX_PSNR_LOSS_DB, MAX_SLOWDOWN

        return _report_comparison(
            [data], baselines, max_slowdown=MAX_SLOWDOWN, max_psnr_loss=MAX_PSNR_LOSS_DB
        )
    return 0


def run_mismatch(args: argparse.Namespace) -> int:
    from periscope.engine.bench.mismatch import MismatchCase, bench_mismatch
    from periscope.engine.bench.pipeline import QUICK_WALL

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

    def line(c: MismatchCase) -> str:
        return (
            f"  {c.kind}: moved {c.shift_norm_cm:.2f} cm, error {c.error_norm_cm:.2f} cm, "
            f"PSNR {c.psnr_est_db:.2f} dB"
        )

    r = _run_cases(
        args,
        "mismatch",
        lambda update, done: bench_mismatch(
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
        ),
        line,
    )
    _finish(args, r.to_dict())
    return 0


def run_real(args: argparse.Namespace) -> int:
    from periscope.engine.bench.real import RealCase, bench_real, prepare_folders

    # every folder read before the bar, and not again
    prepared = prepare_folders(args.dirs, known_position=args.known_position)
    apply_device(args)
    mode = "known position" if args.known_position else "whole job"
    print(f"bench real: {len(args.dirs)} capture folder(s), {mode}")
    sys.stdout.flush()
    bar, update = _progress("real")

    def done(c: RealCase) -> None:
        corr = "-" if c.correlation is None else f"{c.correlation:.3f}"
        err = "-" if c.error_cm is None else f"{c.error_cm:.2f} cm"
        bar.write(f"  {c.name}: error {err}, correlation {corr}", file=sys.stdout)

    try:
        r = bench_real(prepared, known_position=args.known_position, progress=update, on_case=done)
    finally:
        bar.close()
    _finish(args, r.to_dict())
    return 0


def run_video(args: argparse.Namespace) -> int:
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
    print(f"bench video: {r.setup}, {100 * r.ambient:.0f} % ambient")
    _finish(args, r.to_dict())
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
    print(f"bench scaling: {r.setup}")
    _finish(args, r.to_dict())
    return 0


def run_throughput(args: argparse.Namespace) -> int:
    import numpy as np

    from periscope.engine.bench.throughput import DEFAULT_SCENE, DEFAULT_WALL, bench_throughput
    from periscope.engine.capture.measurement import Measurement
    from periscope.engine.sim.scenes import builtin_scene
    from periscope.engine.sim.simulate import CaptureModel, simulate_capture

    setup = setup_from_args(args)
    wall = parse_shape(args.wall, name="--wall") if args.wall else DEFAULT_WALL
    scene = parse_shape(args.scene, name="--scene") if args.scene else DEFAULT_SCENE
    if args.jobs < 1 or min(args.workers) < 1:
        raise InputError("--jobs and every --workers count must be at least 1")
    truth = setup.occluder.position
    if truth is None:
        raise InputError("the setup needs an [occluder] position (the capture's truth)")
    setup = setup.with_wall_shape(wall).with_scene_shape(scene)
    y = simulate_capture(
        setup,
        builtin_scene("mushroom", setup.scene.shape),
        truth,
        model=CaptureModel(photons=args.photons, ambient=0.2),
        seed=0,
    )
    apply_device(args)
    bar, update = _progress("throughput")
    try:
        with _throughput_cluster(args) as client:
            r = bench_throughput(
                client,
                setup,
                Measurement(y.astype(np.float64)),
                jobs=args.jobs,
                worker_counts=sorted(set(args.workers)),
                truth=truth,
                localize=not args.known_position,
                progress=update,
            )
    finally:
        bar.close()
    print(f"bench throughput: {r.setup}, {args.jobs} jobs per count of workers")
    _finish(args, r.to_dict())
    return 0


@contextmanager
def _throughput_cluster(args: argparse.Namespace) -> Iterator[Any]:
    """A client of ``--scheduler``, else of a loopback cluster of max(--workers) processes."""
    from periscope.cli._common import cluster_client

    if args.scheduler:
        with cluster_client(args) as client:
            client.wait_for_workers(max(args.workers), timeout=120)
            yield client
        return
    from distributed import Client, LocalCluster

    from periscope.engine.distributed.plugin import OpenCLPlugin

    with (
        LocalCluster(
            n_workers=max(args.workers),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
        Client(cluster) as client,
    ):
        client.register_plugin(OpenCLPlugin(getattr(args, "device", None)))
        yield client


def _positive_ints(text: str, option: str) -> list[int]:
    """``text`` as comma-separated positive integers, else InputError naming ``option``."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise InputError(f"{option}: expected comma-separated positive integers, got {text!r}")
    return values


def _check_peak(args: argparse.Namespace) -> None:
    """InputError unless ``--peak-gflops`` is a positive rate."""
    if not args.peak_gflops > 0:
        raise InputError(f"--peak-gflops: expected a positive number, got {args.peak_gflops}")


def run_meshes(args: argparse.Namespace) -> int:
    from periscope.engine.bench.meshes import bench_meshes

    setup = setup_from_args(args)
    triangles = _positive_ints(args.triangles, "--triangles")
    walls = [(w, w) for w in _positive_ints(args.walls, "--walls")]
    if args.repeats < 1:
        raise InputError(f"--repeats: expected at least 1, got {args.repeats}")
    if args.open_up_to < 0:
        raise InputError(f"--open-up-to: expected at least 0, got {args.open_up_to}")
    _check_peak(args)
    apply_device(args)
    bar, progress = _count_bar("points")
    try:
        r = bench_meshes(
            setup,
            triangles=triangles,
            walls=walls,
            repeats=args.repeats,
            open_soup_up_to=args.open_up_to,
            peak_gflops=args.peak_gflops,
            progress=progress,
        )
    finally:
        bar.close()
    print(f"bench meshes: {r.setup}")
    _finish(args, r.to_dict())
    return 0


def _read_results(paths: list[Path], *, benchmark: str | None = None) -> list[dict[str, Any]]:
    """Finished benchmark results from JSON files (``benchmark``: only that kind)."""
    results = []
    for path in paths:
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: not a readable JSON file ({exc})") from None
        if not isinstance(data, dict) or data.get("benchmark") is None:
            raise InputError(f"{path}: not a periscope benchmark result (no 'benchmark' field)")
        if data.get("partial"):
            raise InputError(f"{path}: a partial result (the run was stopped); re-run it")
        if benchmark is not None and data["benchmark"] != benchmark:
            raise InputError(f"{path}: a {data['benchmark']} result, expected {benchmark}")
        results.append(data)
    return results


def _report_comparison(
    results: list[dict[str, Any]],
    baselines: list[dict[str, Any]],
    *,
    max_slowdown: float,
    max_psnr_loss: float,
    markdown: Path | None = None,
) -> int:
    """Print the comparison with the baselines; 1 when a case is over a tolerance."""
    from periscope.engine.bench.compare import compare_pipeline
    from periscope.engine.bench.tables import describe_run, markdown_table, render_text

    if not (max_slowdown >= 0 and max_psnr_loss >= 0):
        raise InputError("--max-slowdown and --max-psnr-loss must be non-negative")
    c = compare_pipeline(results, baselines, max_slowdown=max_slowdown, max_psnr_loss=max_psnr_loss)
    if not c.table.rows:
        raise InputError("no case of the run is in the baseline (scene, photons and seed)")
    print()
    print(render_text([c.table]))
    if markdown is not None:
        runs = [*(f"- now: {describe_run(d)}" for d in results)]
        runs += [f"- baseline: {describe_run(d)}" for d in baselines]
        markdown.parent.mkdir(parents=True, exist_ok=True)
        markdown.write_text(
            "# periscope bench compare\n\n"
            + "\n".join(runs)
            + "\n\n"
            + markdown_table(c.table)
            + "\n"
        )
        print(f"wrote {markdown}")
    for line in c.failures:
        print(f"worse than the baseline: {line}", file=sys.stderr)
    return 1 if c.failures else 0


def run_compare(args: argparse.Namespace) -> int:
    return _report_comparison(
        _read_results(args.results, benchmark="pipeline"),
        _read_results(args.baseline, benchmark="pipeline"),
        max_slowdown=args.max_slowdown,
        max_psnr_loss=args.max_psnr_loss,
        markdown=args.markdown,
    )


def run_markdown(args: argparse.Namespace) -> int:
    from periscope.engine.bench.tables import render_markdown

    results = _read_results(args.results)
    try:
        text = render_markdown(results, title=args.title, part=args.part)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"a result lacks a figure its table needs: {exc}") from None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0
