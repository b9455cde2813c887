"""``periscope bench honest``: the whole job on captures the inversion's model does not make.

The captures come from :mod:`periscope.engine.sim.honest` (the scene finer
than the grid at a random sub-patch offset, light from outside the window,
a curved, coloured room light, Bayer sites, shot and read noise, 12- or
14-bit data numbers, the pipeline's own demosaicing). Every case is fixed
here: its geometry, occluder position, scene, photo-electrons and seed.

Geometries
    ``nature2019``: the preset (D = 1.03 m, 126 × 126 wall, 29 × 36 scene,
    a 7.7 × 7.5 cm plate on a 7 mm stand, fall-off 20 / 1), 14-bit data,
    black 512. ``snlls-plate``: the geometry of the real capture published
    with Fadlullah & Murray-Bruce, ICASSP 2024 (D = 1.076 m, wall x
    0.808–1.747 m, z 0.05–0.989 m, 128 × 128; scene x 0–0.7308 m, z
    0.03–0.4491 m, 32 × 32, 6 samples per patch axis, no fall-off; its
    search box), written here with its numbers, with a 20 × 20 cm plate on
    a 1 cm stand for its mesh (:data:`SNLLS_PLATE_TOML`), 12-bit data,
    black 128.
Positions
    Three per geometry and split, spread over the part of the search box
    from which the plate's shadow edges cross the wall for most of the
    scene (a patch is seen when its visibility over a 32 × 32 wall has a
    standard deviation above 0.1; at least 80 % are seen): the rest of
    the box hides most of the scene, and a benchmark there would measure
    the missing view, not the method. For ``nature2019`` on a 6 × 6 × 6
    grid over its box only anchors with y ≥ 0.4 m, x 0.4–0.5 m and
    z ≥ 0.18 m reach 80 %; at the box's centre (0.35, 0.35, 0.15) 44 % of
    the patches are seen, at its corners almost none. Each position
    lies at least 2 cm inside the box; the tune split holds the preset's
    own position, the one ``periscope bench pipeline`` simulates.
Split
    ``tune`` (seeds from 1000) and ``report`` (seeds from 2000) share no
    seed, no position and no scene: thresholds may be set on the first;
    figures are reported on the second.

Per case: the error of the job's estimate (cm, per axis), PSNR
(:func:`~periscope.engine.report.psnr`, one gain) and correlation
(:func:`~periscope.engine.bench.real.compare_with_truth`) of the image at
the estimate and at the true position against the truth inside the
window on the patch grid, λ and χ²/ν (:func:`~periscope.engine.bench.real.
misfit_per_channel`) at both, and the seconds. Functions here measure and
return dataclasses; they never print and never assert accuracy.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from periscope.engine.bench.pipeline import ProgressFn, Vec3, norm_cm, offset_cm
from periscope.engine.bench.real import compare_with_truth, misfit_per_channel
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.localize import SearchSchedule, SubspaceConfig, ValleyConfig
from periscope.engine.model.setup import Setup, load_setup, load_setup_text
from periscope.engine.pipeline import JobOptions, JobResult, run_job
from periscope.engine.progress import job_fraction
from periscope.engine.report import psnr
from periscope.engine.sim.honest import (
    RenderModel,
    RoomLight,
    Sensor,
    case_streams,
    draw_offset_scene,
    finish_capture,
    render_sites,
    rendered_setup,
    window_truth,
)

#: The second geometry: the snlls capture's numbers, a plate for its mesh.
SNLLS_PLATE_TOML = """\
name = "snlls-plate"

[scene]
x_range = [0.0, 0.730839]
z_range = [0.03, 0.449097]
shape = [32, 32]
subsamples = 6

[wall]
distance = 1.076
x_range = [0.808, 1.747]
z_range = [0.05, 0.989]
shape = [128, 128]

[emitter]
falloff_vertical = 0
falloff_horizontal = 0

[occluder]
shape = "plate"
size = [0.2, 0.2]
stand_width = 0.01

[search]
x = [0.45, 0.65]
y = [0.45, 0.7]
z = [0.0, 0.2]
"""

#: Geometry → (bits, black level) of its camera.
CAMERAS: dict[str, tuple[int, int]] = {"nature2019": (14, 512), "snlls-plate": (12, 128)}

GEOMETRIES = tuple(CAMERAS)
SPLITS = ("tune", "report")

#: (geometry, split) → occluder anchors, metres (module docstring).
POSITIONS: dict[tuple[str, str], tuple[Vec3, ...]] = {
    ("nature2019", "tune"): ((0.47, 0.57, 0.204), (0.42, 0.47, 0.23), (0.51, 0.53, 0.26)),
    ("nature2019", "report"): ((0.45, 0.51, 0.22), (0.39, 0.45, 0.19), (0.53, 0.58, 0.27)),
    ("snlls-plate", "tune"): ((0.5531, 0.5625, 0.08), (0.60, 0.52, 0.14), (0.57, 0.63, 0.06)),
    ("snlls-plate", "report"): ((0.59, 0.57, 0.10), (0.56, 0.49, 0.05), (0.62, 0.66, 0.16)),
}

#: Split → built-in scenes.
SCENES: dict[str, tuple[str, ...]] = {
    "tune": ("bars", "blobs", "coffee"),
    "report": ("mushroom", "letters", "astronaut", "chelsea"),
}

#: Photo-electrons at the brightest site, both splits.
PHOTONS: tuple[float, ...] = (1e6, 1e5)

#: Split → seed of its first case (case i has seed SEED_BASE + i).
SEED_BASE: dict[str, int] = {"tune": 1000, "report": 2000}

#: Room light: mean over the mean direct signal.
ROOM_LEVEL = 0.2

#: Targets of issue 31 for the report split.
TARGET_ERROR_CM = 1.0
TARGET_GAP_DB = 1.5
TARGET_FRACTION = 0.8

#: ``--quick``: the wall grid, the scene grid's divisor and the samples per patch axis.
QUICK_WALL: tuple[int, int] = (24, 24)
QUICK_SCENE_DIVISOR = 4
QUICK_SUBSAMPLES = 3

#: ``--quick``'s search: stages 1 and 2 with a few candidates each (the mechanics,
#: not the figures).
QUICK_SCHEDULE = SearchSchedule(
    subspace=SubspaceConfig(
        coarse_points=(2, 2, 2),
        refine_spans=(0.02,),
        refine_kappas=(0.5,),
        refine_points=3,
        wall_shape=None,
        scene_shape=None,
        subsamples=None,
    ),
    valley=ValleyConfig(
        polish_rounds=(((0.004, 0.004, 0.004), 3, "xz"),),
        polish_wall_shape=None,
        polish_subsamples=None,
    ),
    tv_fit=None,
    evidence=None,
)


@dataclass(frozen=True)
class CaseSpec:
    """One capture of the benchmark, fixed in code (:func:`honest_cases`)."""

    split: str
    index: int
    seed: int
    geometry: str
    scene: str
    photons: float
    position: Vec3


def honest_cases(split: str) -> list[CaseSpec]:
    """Every case of ``split``: geometry, then photons, then scene, then position
    (the position varies fastest, so that the first few cases span the positions)."""
    if split not in SPLITS:
        raise InputError(f"unknown split '{split}' (splits: {', '.join(SPLITS)})")
    specs: list[CaseSpec] = []
    for geometry in GEOMETRIES:
        for photons in PHOTONS:
            for scene in SCENES[split]:
                for position in POSITIONS[(geometry, split)]:
                    i = len(specs)
                    specs.append(
                        CaseSpec(split, i, SEED_BASE[split] + i, geometry, scene, photons, position)
                    )
    return specs


def select_cases(
    split: str,
    *,
    geometries: Sequence[str] | None = None,
    scenes: Sequence[str] | None = None,
    photons: Sequence[float] | None = None,
    cases: int | None = None,
) -> list[CaseSpec]:
    """The cases of ``split`` with the given geometries, scenes and photons, the first
    ``cases`` of them; InputError for a name or level the split does not hold."""
    specs = honest_cases(split)
    for values, known, what in (
        (geometries, GEOMETRIES, "geometry"),
        (scenes, SCENES[split], f"scene of the {split} split"),
    ):
        for v in values or ():
            if v not in known:
                raise InputError(f"unknown {what} '{v}' (known: {', '.join(known)})")
    for p in photons or ():
        if not any(math.isclose(p, q) for q in PHOTONS):
            raise InputError(f"photons {p:g}: the benchmark's levels are {PHOTONS}")
    if cases is not None and cases < 1:
        raise InputError(f"cases: expected at least 1, got {cases}")
    specs = [
        s
        for s in specs
        if (not geometries or s.geometry in geometries)
        and (not scenes or s.scene in scenes)
        and (not photons or any(math.isclose(s.photons, p) for p in photons))
    ]
    if not specs:
        raise InputError("no case left after the filters")
    return specs[:cases] if cases is not None else specs


def geometry_setup(name: str, *, quick: bool = False) -> Setup:
    """The setup of geometry ``name``; with ``quick`` its small grids."""
    if name not in CAMERAS:
        raise InputError(f"unknown geometry '{name}' (known: {', '.join(GEOMETRIES)})")
    setup = load_setup("nature2019") if name == "nature2019" else load_setup_text(SNLLS_PLATE_TOML)
    if quick:
        rows, cols = setup.scene.shape
        d = QUICK_SCENE_DIVISOR
        setup = (
            setup.with_wall_shape(QUICK_WALL)
            .with_scene_shape((math.ceil(rows / d), math.ceil(cols / d)))
            .with_subsamples(QUICK_SUBSAMPLES)
        )
    return setup


def with_margin(setup: Setup, margin: float) -> Setup:
    """``setup`` with the inversion's ``[scene] margin`` set to ``margin``."""
    return dataclasses.replace(setup, scene=dataclasses.replace(setup.scene, margin=float(margin)))


def sensor_for(geometry: str, photons: float) -> Sensor:
    bits, black = CAMERAS[geometry]
    return Sensor(photons=float(photons), bits=bits, black=black)


@dataclass
class HonestCase:
    """One capture's figures (module docstring); positions in m, errors in cm.

    Attributes
    ----------
    split, geometry, scene : str
    index, seed : int
        The case's place in its split and its seed.
    photons : float
    bits : int
    true_position, estimate, subspace_estimate : (float, float, float)
    error_cm, subspace_error_cm : float
    error_axes_cm : (float, float, float)
        estimate − truth, per axis.
    psnr_est_db, psnr_true_db : float
        The image at the estimate and at the true position against the truth.
    psnr_diff_db : float
        ``psnr_est_db − psnr_true_db``.
    correlation_est, correlation_true : float
        Pearson correlation with the truth (all channels together).
    lambda_est, lambda_true : list of float
    chi2_nu_est, chi2_nu_true : list of float
        Per channel (:func:`~periscope.engine.bench.real.misfit_per_channel`).
    offset_patches : (float, float)
        The scene's sub-patch offset (x, z).
    room_residual : float
        The room light left by the cancellation over the signal kept
        (:class:`~periscope.engine.sim.honest.HonestCapture`).
    saturated : float
    evaluations : int
    timings : dict of str to float
        ``render`` (this case's share of its position's rendering),
        ``simulate``, the job's stages and ``total``, ``true_job``.
    """

    split: str
    index: int
    seed: int
    geometry: str
    scene: str
    photons: float
    bits: int
    true_position: Vec3
    estimate: Vec3
    subspace_estimate: Vec3
    error_cm: float
    error_axes_cm: Vec3
    subspace_error_cm: float
    psnr_est_db: float
    psnr_true_db: float
    psnr_diff_db: float
    correlation_est: float
    correlation_true: float
    lambda_est: list[float]
    lambda_true: list[float]
    chi2_nu_est: list[float]
    chi2_nu_true: list[float]
    offset_patches: tuple[float, float]
    room_residual: float
    saturated: float
    evaluations: int
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class HonestBench:
    """Result of :func:`bench_honest` (``to_dict`` is the ``--json`` output)."""

    split: str
    quick: bool
    geometries: dict[str, dict[str, Any]]
    render: dict[str, Any]
    room_level: float
    scene_margin: float = 0.0
    cases: list[HonestCase] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    render_s: float = 0.0
    peak_rss_bytes: int = 0
    total_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["benchmark"] = "honest"
        return out


def summarize(cases: Sequence[HonestCase]) -> dict[str, Any]:
    """The issue's targets on ``cases``: every error at 1e6 ≤ 1 cm (per geometry and
    position), and the fraction of images at the estimate within 1.5 dB of the truth's."""
    high = [c for c in cases if math.isclose(c.photons, 1e6)]
    worst: dict[str, float] = {}
    for c in high:
        key = f"{c.geometry} " + ",".join(f"{v:.3f}" for v in c.true_position)
        worst[key] = max(worst.get(key, 0.0), c.error_cm)
    within = sum(1 for c in cases if c.psnr_diff_db >= -TARGET_GAP_DB)
    return {
        "target_error_cm": TARGET_ERROR_CM,
        "target_gap_db": TARGET_GAP_DB,
        "target_fraction": TARGET_FRACTION,
        "worst_error_cm_1e6": worst,
        "errors_met_1e6": bool(high) and all(v <= TARGET_ERROR_CM for v in worst.values()),
        "within_1e6": sum(1 for c in high if c.error_cm <= TARGET_ERROR_CM),
        "cases_1e6": len(high),
        "within_gap": within,
        "fraction_within_gap": within / len(cases) if cases else float("nan"),
        "gap_met": bool(cases) and within / len(cases) >= TARGET_FRACTION,
    }


def _xyz(p: Sequence[float] | np.ndarray) -> Vec3:
    return (float(p[0]), float(p[1]), float(p[2]))


def _job(setup: Setup, y: np.ndarray, options: JobOptions, progress: ProgressFn) -> JobResult:
    return run_job(setup, Measurement(y), options, progress=progress)


def bench_honest(
    split: str,
    *,
    geometries: Sequence[str] | None = None,
    scenes: Sequence[str] | None = None,
    photons: Sequence[float] | None = None,
    cases: int | None = None,
    quick: bool = False,
    schedule: SearchSchedule | None = None,
    scene_margin: float = 0.0,
    progress: ProgressFn | None = None,
    on_case: Callable[[HonestCase], None] | None = None,
) -> HonestBench:
    """Simulate, localize and reconstruct the chosen cases of ``split``.

    Parameters
    ----------
    split : {"tune", "report"}
    geometries, scenes, photons : sequences, optional
        Keep only these (:func:`select_cases`).
    cases : int, optional
        Only the first ``cases`` cases left.
    quick : bool
        Small grids (:data:`QUICK_WALL`, the scene grid / 4) and
        :data:`QUICK_SCHEDULE`: the mechanics, not the figures.
    schedule : SearchSchedule, optional
        The search (default: the pipeline's; :data:`QUICK_SCHEDULE` with ``quick``).
    scene_margin : float
        The inversion's ``[scene] margin`` (:mod:`periscope.engine.localize.margin`);
        the captures are rendered as always.
    progress : callable, optional
        ``progress(label, fraction)``, fraction of the whole benchmark.
    on_case : callable, optional
        Called with each finished case.
    """
    t_start = time.perf_counter()
    specs = select_cases(split, geometries=geometries, scenes=scenes, photons=photons, cases=cases)
    schedule = schedule or (QUICK_SCHEDULE if quick else SearchSchedule())
    render = RenderModel()
    report = progress or (lambda label, fraction: None)
    setups = {g: geometry_setup(g, quick=quick) for g in dict.fromkeys(s.geometry for s in specs)}
    inverted = {g: with_margin(s, scene_margin) for g, s in setups.items()}
    bench = HonestBench(
        split=split,
        quick=quick,
        geometries={
            g: {
                "wall_shape": s.wall.shape,
                "scene_shape": s.scene.shape,
                "rendered_shape": rendered_setup(s, render).scene.shape,
                "bits": CAMERAS[g][0],
                "black": CAMERAS[g][1],
            }
            for g, s in setups.items()
        },
        render=asdict(render),
        room_level=ROOM_LEVEL,
        scene_margin=scene_margin,
    )
    groups: dict[tuple[str, Vec3], list[CaseSpec]] = {}
    for s in specs:
        groups.setdefault((s.geometry, s.position), []).append(s)
    done = 0
    for (geometry, position), members in groups.items():
        setup = setups[geometry]
        report(f"{geometry} render", done / len(specs))
        t0 = time.perf_counter()
        drawn = []
        for s in members:
            offset_rng, _, _ = case_streams(s.seed)
            drawn.append(draw_offset_scene(s.scene, setup, render, offset_rng))
        direct = render_sites(setup, position, [d for d, _ in drawn], render)
        render_s = time.perf_counter() - t0
        bench.render_s += render_s
        for s, (scene, offset), signal in zip(members, drawn, direct, strict=True):
            label = f"{geometry} {s.scene} {s.photons:.0e} #{s.index}"

            def stage(name: str, fraction: float, k: int = done, label: str = label) -> None:
                report(f"{label} {name}", (k + min(max(fraction, 0.0), 1.0)) / len(specs))

            case = _run_one(
                s, setup, inverted[geometry], scene, offset, signal, render, schedule, stage
            )
            case.timings["render"] = render_s / len(members)
            bench.cases.append(case)
            if on_case is not None:
                on_case(case)
            done += 1
    bench.summary = summarize(bench.cases)
    report("done", 1.0)
    bench.peak_rss_bytes = peak_rss_bytes()
    bench.total_s = time.perf_counter() - t_start
    return bench


def _run_one(
    spec: CaseSpec,
    setup: Setup,
    inverted: Setup,
    scene: np.ndarray,
    offset: tuple[float, float],
    signal: np.ndarray,
    render: RenderModel,
    schedule: SearchSchedule,
    stage: ProgressFn,
) -> HonestCase:
    """Finish one capture, run the job (on ``inverted``, the setup with the inversion's
    margin) and the job at the true position, measure."""
    t0 = time.perf_counter()
    _, room_rng, noise_rng = case_streams(spec.seed)
    sensor = sensor_for(spec.geometry, spec.photons)
    room = RoomLight.draw(room_rng, level=ROOM_LEVEL)
    y, _, residual, saturated = finish_capture(
        setup, signal, sensor=sensor, room=room, noise=noise_rng
    )
    truth = window_truth(scene, setup, render)
    timings = {"simulate": time.perf_counter() - t0}
    est = _job(
        inverted,
        y,
        JobOptions(schedule=schedule),
        lambda s, f: stage(s, 0.9 * job_fraction(s, f)),
    )
    timings.update(est.timings)
    t0 = time.perf_counter()
    stage("true position", 0.92)
    at_true = _job(
        inverted, y, JobOptions(localize=False, occluder=spec.position), lambda s, f: None
    )
    timings["true_job"] = time.perf_counter() - t0
    estimate = est.estimate
    assert estimate is not None
    err = offset_cm(est.position, spec.position)
    n = setup.scene.size
    corr_est, _, _ = compare_with_truth(est.reconstruction.image, truth)
    corr_true, _, _ = compare_with_truth(at_true.reconstruction.image, truth)
    p_est = psnr(est.reconstruction.image, truth)
    p_true = psnr(at_true.reconstruction.image, truth)
    stage("done", 1.0)
    return HonestCase(
        split=spec.split,
        index=spec.index,
        seed=spec.seed,
        geometry=spec.geometry,
        scene=spec.scene,
        photons=spec.photons,
        bits=sensor.bits,
        true_position=spec.position,
        estimate=_xyz(est.position),
        subspace_estimate=_xyz(estimate.subspace_position),
        error_cm=norm_cm(err),
        error_axes_cm=err,
        subspace_error_cm=norm_cm(offset_cm(estimate.subspace_position, spec.position)),
        psnr_est_db=p_est,
        psnr_true_db=p_true,
        psnr_diff_db=p_est - p_true,
        correlation_est=corr_est,
        correlation_true=corr_true,
        lambda_est=[float(v) for v in est.reconstruction.lam],
        lambda_true=[float(v) for v in at_true.reconstruction.lam],
        chi2_nu_est=misfit_per_channel(y, est.model_fit, n)[1],
        chi2_nu_true=misfit_per_channel(y, at_true.model_fit, n)[1],
        offset_patches=offset,
        room_residual=residual,
        saturated=saturated,
        evaluations=estimate.evaluations,
        timings=timings,
    )
