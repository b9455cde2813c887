"""Benchmarks: the OpenCL engine against its plain-NumPy baseline, same process.

Functions here measure and return dataclasses; they never print. The command
line (``periscope bench ...``) formats the results and writes them as JSON.

Timings use :func:`time.perf_counter`. Speed is never asserted by the tests:
these numbers are reported (``--json``, ``--markdown``, ``docs/performance.md``),
not checked.
"""

from __future__ import annotations

import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.bench.peak import DEFAULT_PEAK_GFLOPS, ray_casting_flop
from periscope.engine.model.opencl import get_state
from periscope.engine.model.oracle import (
    oracle_area_transport,
    oracle_coverage_transport,
    oracle_transport,
)
from periscope.engine.model.setup import Setup, check_occluder_position
from periscope.engine.model.transport import TransportModel


def peak_rss_bytes() -> int:
    """Peak resident memory of this process so far (``getrusage`` ru_maxrss), bytes.

    Linux reports ru_maxrss in KiB, macOS in bytes.
    """
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if sys.platform == "darwin" else int(peak) * 1024


@dataclass
class Comparison:
    """How far the kernel's A lies from the oracle's.

    Attributes
    ----------
    max_rel_diff : float
        max |A_k − A_o| / max |A_o| (the engine's 1e-4 contract).
    worst_entry : (int, int)
        (m, n) of the largest |A_k − A_o|.
    worst_kernel, worst_oracle : float
        A_k and A_o at ``worst_entry``.
    entries_over_1e4 : int
        Entries with |A_k − A_o| > 1e-4 · max |A_o|.
    """

    max_rel_diff: float
    worst_entry: tuple[int, int]
    worst_kernel: float
    worst_oracle: float
    entries_over_1e4: int


def compare(kernel: NDArray, oracle: NDArray) -> Comparison:
    """Compare a kernel result with the oracle's (same shape)."""
    diff = np.abs(kernel.astype(np.float64) - oracle)
    scale = float(np.max(np.abs(oracle)))
    if scale == 0.0:
        scale = 1.0
    flat = int(np.argmax(diff))
    m, n = np.unravel_index(flat, diff.shape)
    return Comparison(
        max_rel_diff=float(diff.flat[flat]) / scale,
        worst_entry=(int(m), int(n)),
        worst_kernel=float(kernel[m, n]),
        worst_oracle=float(oracle[m, n]),
        entries_over_1e4=int(np.count_nonzero(diff > 1e-4 * scale)),
    )


@dataclass
class TransportBench:
    """Result of :func:`bench_transport`; times in seconds.

    Attributes
    ----------
    setup : str
        Setup name.
    device : str
        OpenCL platform / device.
    wall_shape, scene_shape : (int, int)
        Grids measured (rows, cols).
    subsamples : int
        Samples per patch axis (L = subsamples²).
    m, n, l_samples : int
        M wall pixels, N scene pixels, L samples per patch.
    triangles : int
        Occluder triangles each ray is tested against.
    visibility : str
        The kernel measured: "rays" (ray casting), "area" (exact cell
        coverage of the flat plate) or "coverage" (exact cell coverage of a
        mesh); the oracle is the matching one.
    position : (float, float, float)
        Occluder anchor, metres.
    build_s : float
        Creating the model, once per setup: program build (or load from
        PoCL's and pyopencl's on-disk caches), upload of the static geometry
        and the occluder-independent sums W (``transport_unoccluded.cl``).
    warmup_s : float
        The first, untimed-for-the-median kernel run.
    kernel_runs_s : list of float
        The timed kernel runs after the warm-up.
    kernel_s : float
        Median of ``kernel_runs_s``.
    rays_per_s : float
        M·N·L / ``kernel_s``.
    flop_per_ray : float or None
        Floating-point operations per ray of the direct evaluation: 5 for the
        radiometric weight (add, multiply-add, square, divide, accumulate) plus
        6 per triangle (three edge functions of two multiply-adds) for ray
        casting, or 4 per rectangle (two interval overlaps and a product) for
        the exact cell coverage of plates. None for the meshes' coverage
        sweep, whose work follows its events, not the rays: it has no such
        count, and no rate or fraction of peak is reported for it.
    gflops : float or None
        ``rays_per_s · flop_per_ray`` / 1e9: the arithmetic rate the direct
        evaluation would need to match the kernel (the kernel itself skips
        most of it where nothing is shadowed).
    peak_gflops : float
        The device's peak single-precision rate assumed for ``peak_fraction``
        (default 160: two AVX2/FMA cores at ~2.5 GHz).
    peak_fraction : float or None
        ``gflops / peak_gflops``.
    oracle_s, ratio : float or None
        Oracle time and oracle_s / kernel_s (None when the oracle was skipped).
    comparison : Comparison or None
        Kernel against oracle.
    peak_rss_kernel_bytes : int
        Peak resident memory after the kernel runs (before the oracle).
    peak_rss_bytes : int
        Peak resident memory of the whole benchmark.
    """

    setup: str
    device: str
    wall_shape: tuple[int, int]
    scene_shape: tuple[int, int]
    subsamples: int
    m: int
    n: int
    l_samples: int
    triangles: int
    visibility: str
    position: tuple[float, float, float]
    build_s: float
    warmup_s: float
    kernel_runs_s: list[float] = field(default_factory=list)
    kernel_s: float = 0.0
    rays_per_s: float = 0.0
    flop_per_ray: float | None = 0.0
    gflops: float | None = 0.0
    peak_gflops: float = DEFAULT_PEAK_GFLOPS
    peak_fraction: float | None = 0.0
    oracle_s: float | None = None
    ratio: float | None = None
    comparison: Comparison | None = None
    peak_rss_kernel_bytes: int = 0
    peak_rss_bytes: int = 0

    @property
    def rays(self) -> int:
        """M·N·L, the rays one A costs."""
        return self.m * self.n * self.l_samples

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly figures (``periscope bench transport --json``)."""
        out = asdict(self)
        out["benchmark"] = "transport"
        out["rays"] = self.rays
        return out


def bench_transport(
    setup: Setup,
    position: Sequence[float] | None = None,
    *,
    repeats: int = 3,
    oracle: bool = True,
    oracle_progress: Callable[[int, int], None] | None = None,
    visibility: str = "auto",
    peak_gflops: float = DEFAULT_PEAK_GFLOPS,
) -> TransportBench:
    """Time A(p_o) by the OpenCL kernel and by the NumPy oracle.

    Parameters
    ----------
    setup : Setup
        Grids and occluder (e.g. ``load_setup("nature2019")``, resized with
        :meth:`Setup.with_wall_shape` and friends).
    position : (x, y, z), optional
        Occluder anchor; defaults to the setup's ``[occluder] position``.
    repeats : int
        Timed kernel runs after one warm-up run; their median is reported.
        The timed runs write into the warm-up's output array: a new 66 MB
        array has its pages faulted in by the copy from the device, which
        on this machine added 0–0.6 s at random to a 0.22 s kernel.
    oracle : bool
        Also run the oracle (slow at full size: minutes) and compare.
    oracle_progress : callable, optional
        Passed to the oracle as ``progress(done, total)``.
    visibility : {"auto", "rays", "area", "coverage"}
        The kernel (:class:`TransportModel`); compared with
        :func:`oracle_transport` (rays) or :func:`oracle_area_transport` (area).
    peak_gflops : float
        The device's peak single-precision GFLOP/s, for ``peak_fraction``.

    Returns
    -------
    TransportBench
    """
    if position is None:
        if setup.occluder.position is None:
            from periscope.engine.errors import InputError

            raise InputError("no occluder position: give one or set [occluder] position")
        position = setup.occluder.position
    pos = (float(position[0]), float(position[1]), float(position[2]))
    check_occluder_position(setup, pos)
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")

    t0 = time.perf_counter()
    model = TransportModel(setup, visibility=visibility)
    build_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    a_kernel = model.matrix(pos)
    warmup_s = time.perf_counter() - t0

    out = a_kernel[None]
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.enqueue(np.asarray([pos]), out=out).result()
        runs.append(time.perf_counter() - t0)
    kernel_s = statistics.median(runs)

    m, n = model.shape
    l_samples = setup.scene.subsamples**2
    result = TransportBench(
        setup=setup.name,
        device=get_state().describe(),
        wall_shape=setup.wall.shape,
        scene_shape=setup.scene.shape,
        subsamples=setup.scene.subsamples,
        m=m,
        n=n,
        l_samples=l_samples,
        triangles=setup.occluder.triangle_count,
        visibility=model.visibility,
        position=pos,
        build_s=build_s,
        warmup_s=warmup_s,
        kernel_runs_s=runs,
        kernel_s=kernel_s,
        rays_per_s=m * n * l_samples / kernel_s if kernel_s > 0 else float("inf"),
        peak_rss_kernel_bytes=peak_rss_bytes(),
    )
    result.peak_gflops = float(peak_gflops)
    if model.visibility == "coverage":
        result.flop_per_ray = result.gflops = result.peak_fraction = None
    else:
        if model.visibility == "area":
            flop = 5.0 + 4.0 * len(setup.occluder.rectangles(pos))
        else:
            flop = ray_casting_flop(setup.occluder.triangle_count)
        result.flop_per_ray = flop
        result.gflops = result.rays_per_s * flop / 1e9
        result.peak_fraction = result.gflops / result.peak_gflops

    if oracle:
        t0 = time.perf_counter()
        reference = {
            "area": oracle_area_transport,
            "coverage": oracle_coverage_transport,
        }.get(model.visibility, oracle_transport)
        a_oracle = reference(setup, pos, progress=oracle_progress)
        result.oracle_s = time.perf_counter() - t0
        result.ratio = result.oracle_s / kernel_s if kernel_s > 0 else float("inf")
        result.comparison = compare(a_kernel, a_oracle)
    result.peak_rss_bytes = peak_rss_bytes()
    return result


@dataclass
class ScalingPoint:
    """One grid of :func:`bench_scaling`: M wall pixels, N scene patches, L samples."""

    wall_shape: tuple[int, int]
    scene_shape: tuple[int, int]
    subsamples: int
    m: int
    n: int
    l_samples: int
    setup_s: float
    kernel_s: float

    @property
    def rays(self) -> int:
        """M·N·L."""
        return self.m * self.n * self.l_samples


@dataclass
class ScalingBench:
    """Result of :func:`bench_scaling`: the base grid and each one-factor variation."""

    setup: str
    device: str
    visibility: str
    base: ScalingPoint
    points: list[ScalingPoint] = field(default_factory=list)
    peak_rss_bytes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly figures."""
        out = asdict(self)
        out["benchmark"] = "scaling"
        return out


#: The sweep of issue "Make it fast": each factor around the full-size grid.
SCALING_WALLS = ((63, 63), (126, 126), (252, 252))
SCALING_SCENES = ((15, 18), (29, 36), (58, 72))
SCALING_SUBSAMPLES = (4, 8, 16)


def bench_scaling(
    setup: Setup,
    *,
    walls: Sequence[tuple[int, int]] = SCALING_WALLS,
    scenes: Sequence[tuple[int, int]] = SCALING_SCENES,
    subsamples: Sequence[int] = SCALING_SUBSAMPLES,
    visibility: str = "auto",
    repeats: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> ScalingBench:
    """Time one A(p_o) on grids varied one factor at a time around ``setup``'s.

    Each point is :func:`bench_transport` without the oracle: its own
    :class:`TransportModel` (``setup_s``: program, upload and the unoccluded
    sums W) and the median of ``repeats`` kernel runs after a warm-up
    (``kernel_s``); the cost model is
    ``kernel_s ∝ M·N·L`` for ray casting and ``∝ M·N·(1 + f·L)`` with the
    fast path, f the fraction of (m, n) pairs the shadow reaches.
    """
    if setup.occluder.position is None:
        from periscope.engine.errors import InputError

        raise InputError("the setup has no [occluder] position")
    pos = setup.occluder.position

    def measure(s: Setup) -> TransportBench:
        return bench_transport(s, pos, repeats=max(repeats, 1), oracle=False, visibility=visibility)

    def point(r: TransportBench) -> ScalingPoint:
        return ScalingPoint(
            r.wall_shape, r.scene_shape, r.subsamples, r.m, r.n, r.l_samples, r.build_s, r.kernel_s
        )

    variants = (
        [setup.with_wall_shape(w) for w in walls if w != setup.wall.shape]
        + [setup.with_scene_shape(g) for g in scenes if g != setup.scene.shape]
        + [setup.with_subsamples(k) for k in subsamples if k != setup.scene.subsamples]
    )
    total = len(variants) + 1
    base = measure(setup)
    if progress is not None:
        progress(1, total)
    result = ScalingBench(
        setup=setup.name, device=base.device, visibility=base.visibility, base=point(base)
    )
    for i, s in enumerate(variants):
        result.points.append(point(measure(s)))
        if progress is not None:
            progress(i + 2, total)
    result.peak_rss_bytes = peak_rss_bytes()
    return result
