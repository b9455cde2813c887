"""Benchmarks of the whole job: localization and reconstruction accuracy, time, memory.

Two benchmarks, both on captures simulated with the simulator's finer model
and photon noise (no inverse crime) and inverted with the nominal setup:

* :func:`bench_pipeline` — issue 3, section 4. For each built-in scene and
  photon level: the localization error (Euclidean and per axis, cm), PSNR
  and SSIM of the reconstruction at the estimated and at the true position,
  the automatic λ against the best λ of a sweep (PSNR of each, at both
  positions), seconds per stage and the peak resident memory.
* :func:`bench_mismatch` — issue 3, section 1. One scene, each simulated
  model mismatch of :mod:`periscope.engine.sim.mismatch` (and ``none``): where
  the estimate lands, how far it moves from the no-mismatch estimate and
  from the truth (cm, per axis), and the reconstruction's PSNR.

Scenes are drawn at ``SCENE_OVERSAMPLE`` × the scene grid (2 × 2 pixels of
their own per reconstruction patch) and rendered with the simulator's finer
model; PSNR and SSIM compare with their area average on the scene grid.
Every case runs :func:`periscope.engine.pipeline.run_job` with the default
search, exactly as ``periscope run`` does. PSNR and SSIM are
:func:`periscope.engine.report.psnr` / :func:`~periscope.engine.report.ssim`
(one least-squares gain fitted first: a hidden scene's overall brightness is
not identifiable). Like :mod:`periscope.engine.bench.transport`, functions here measure
and return dataclasses; they never print and never assert accuracy or speed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.inverse.difference_scale import reconstruction_system
from periscope.engine.inverse.ensemble import image_shift, translate_image
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.reconstruct import reconstruct_scene
from periscope.engine.localize import SearchSchedule
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.pipeline import JobOptions, run_job
from periscope.engine.progress import job_fraction
from periscope.engine.report import psnr, ssim
from periscope.engine.sim.mismatch import (
    simulate_mismatched,
)
from periscope.engine.sim.scenes import BUILTIN_SCENES, SYNTHETIC_SCENES
from periscope.engine.sim.simulate import (
    CaptureModel,
    draw_builtin_scene,
    fine_transport,
    oversampled_shape,
)

#: λ values of the benchmark's sweep: 10⁻⁸ … 1, three per decade, beyond the
#: automatic rule's grid (``reconstruct.LAMBDA_GRID``, 10⁻⁶ … 10⁻⁰·⁵) on both sides.
SWEEP_LAMBDAS: tuple[float, ...] = tuple(float(v) for v in np.logspace(-8, 0, 25))

#: Wall grid of ``--quick`` runs.
QUICK_WALL: tuple[int, int] = (63, 63)

#: Points per axis of the subspace search's refinement rounds in ``--quick``
#: runs (the pipeline's default: ``SubspaceConfig.refine_points``).
QUICK_REFINE_POINTS = 10

#: ``progress(label, fraction)``: label names the case and its stage.
ProgressFn = Callable[[str, float], None]

Vec3 = tuple[float, float, float]


def _vec(p: Sequence[float] | NDArray) -> Vec3:
    return (float(p[0]), float(p[1]), float(p[2]))


def offset_cm(a: Sequence[float], b: Sequence[float]) -> Vec3:
    """100 · (a − b), per axis, cm."""
    return _vec(100.0 * (np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)))


def norm_cm(v: Sequence[float]) -> float:
    return float(np.linalg.norm(np.asarray(v, dtype=np.float64)))


@dataclass
class LambdaSweep:
    """PSNR of reconstructions at fixed λ, against the automatic choice.

    Attributes
    ----------
    lambdas : list of float
        The swept λ (dimensionless, the same λ for the three channels).
    psnr_db : list of float
        PSNR of the reconstruction at each λ.
    best_lambda, best_psnr_db : float
        The sweep's best λ and its PSNR.
    auto_lambda : list of float
        The automatic λ per channel.
    auto_psnr_db : float
        PSNR of the automatic reconstruction.
    gap_db : float
        ``best_psnr_db − auto_psnr_db`` (≥ 0 unless auto beats every swept λ).
    seconds : float
        Time of the sweep.
    """

    lambdas: list[float]
    psnr_db: list[float]
    best_lambda: float
    best_psnr_db: float
    auto_lambda: list[float]
    auto_psnr_db: float
    gap_db: float
    seconds: float


def lambda_sweep(
    system: NormalSystem,
    y: NDArray,
    truth: NDArray,
    *,
    auto_lambda: Sequence[float],
    auto_psnr_db: float,
    lambdas: Sequence[float] = SWEEP_LAMBDAS,
) -> LambdaSweep:
    """Reconstruct ``y`` at each λ of ``lambdas`` and compare with the automatic choice."""
    t0 = time.perf_counter()
    scores = []
    for lam in lambdas:
        rec = reconstruct_scene(system, y, scene_shape=truth.shape[:2], lam=float(lam))
        scores.append(psnr(rec.image, truth))
    i = int(np.argmax(scores))
    return LambdaSweep(
        lambdas=[float(v) for v in lambdas],
        psnr_db=[float(v) for v in scores],
        best_lambda=float(lambdas[i]),
        best_psnr_db=float(scores[i]),
        auto_lambda=[float(v) for v in auto_lambda],
        auto_psnr_db=float(auto_psnr_db),
        gap_db=float(scores[i] - auto_psnr_db),
        seconds=time.perf_counter() - t0,
    )


class TruePosition:
    """The reconstruction at the true position; A and its normal system built once."""

    def __init__(self, setup: Setup, position: Vec3) -> None:
        t0 = time.perf_counter()
        a = TransportModel(setup).matrix(position)
        self.system = reconstruction_system(a, setup, position)
        self.build_s = time.perf_counter() - t0

    def reconstruct(self, y: NDArray, truth: NDArray) -> tuple[float, float, list[float], float]:
        """(PSNR, SSIM, λ per channel, seconds) of the automatic reconstruction."""
        t0 = time.perf_counter()
        rec = reconstruct_scene(self.system, y, scene_shape=truth.shape[:2])
        return psnr(rec.image, truth), ssim(rec.image, truth), rec.lam, time.perf_counter() - t0


@dataclass
class JobRun:
    """What one localize-and-reconstruct run gave (internal)."""

    estimate: Vec3
    subspace: Vec3
    per_channel: list[Vec3]
    evaluations: int
    psnr_est: float
    ssim_est: float
    image: NDArray
    lam_est: list[float]
    timings: dict[str, float]
    system_est: NormalSystem
    fitted_falloff: dict[str, float]


def run_case(
    setup: Setup,
    y: NDArray,
    truth: NDArray,
    schedule: SearchSchedule,
    report: Callable[[str, float], None],
) -> JobRun:
    measurement = Measurement(y.astype(np.float64), ground_truth=truth)
    result = run_job(setup, measurement, JobOptions(schedule=schedule), progress=report)
    est = result.estimate
    assert est is not None
    rec = result.reconstruction
    # the pipeline's own A at the estimate, for the λ sweep
    a = TransportModel(setup).matrix(result.position)
    return JobRun(
        estimate=_vec(result.position),
        subspace=_vec(est.subspace_position),
        per_channel=[_vec(p) for p in est.per_channel],
        evaluations=est.evaluations,
        psnr_est=psnr(rec.image, truth),
        ssim_est=ssim(rec.image, truth),
        image=rec.image,
        lam_est=list(rec.lam),
        timings=dict(result.timings),
        system_est=reconstruction_system(a, setup, result.position),
        fitted_falloff=fitted_falloff(rec.diagnostics.get("calibration")),
    )


def fitted_falloff(calibration: dict[str, Any] | None) -> dict[str, float]:
    """The exponents a job fitted (axis → exponent), from its ``calibration`` diagnostics."""
    return {
        key.removeprefix("falloff_"): float(fit["exponent"])
        for key, fit in (calibration or {}).items()
        if fit.get("fitted")
    }


# ------------------------------------------------------------------ pipeline


@dataclass
class PipelineCase:
    """One scene at one photon level (:func:`bench_pipeline`).

    Positions are the occluder's anchor (x, y, z) in metres; errors are
    estimate − truth in cm.

    Attributes
    ----------
    scene : str
        Built-in scene name.
    photons : float
        Photo-electrons at the brightest wall pixel.
    true_position, estimate, subspace_estimate : (float, float, float)
        Truth, the pipeline's estimate, and its stage-1 (subspace) estimate.
    per_channel : list of (float, float, float)
        Stage-1 estimates per colour channel.
    error_cm : float
        |estimate − truth|, cm.
    error_axes_cm : (float, float, float)
        estimate − truth per axis, cm.
    subspace_error_cm : float
        |subspace estimate − truth|, cm.
    evaluations : int
        Transport matrices the search evaluated.
    psnr_est_db, ssim_est : float
        Automatic reconstruction at the estimate (what ``periscope run`` gives).
    psnr_true_db, ssim_true : float
        Automatic reconstruction at the true position.
    psnr_est_registered_db : float
        A diagnostic, not a target: the PSNR of the image at the estimate
        moved back by the displacement that the estimate's x and z errors
        imply (:func:`periscope.engine.inverse.ensemble.image_shift`, cubic-spline
        :func:`~periscope.engine.inverse.ensemble.translate_image`), against the
        unchanged truth. Near ``psnr_true_db`` the image at the estimate is
        the right one, displaced; far below it, it is also wrong.
    lambda_est, lambda_true : list of float
        Automatic λ per channel at the estimate and at the truth.
    sweep_est, sweep_true : LambdaSweep
        The fixed-λ sweep at the estimate and at the truth.
    timings : dict of str to float
        Seconds: ``simulate`` (noise and the product A_fine f; the shared
        fine transport is timed once in :class:`PipelineBench`),
        ``localize``, ``transport`` and ``reconstruct`` (the pipeline's own
        stages), ``reconstruct_true`` and the two ``sweep_*``.
    peak_rss_bytes : int
        Peak resident memory of the process after this case.
    """

    scene: str
    photons: float
    true_position: Vec3
    estimate: Vec3
    subspace_estimate: Vec3
    per_channel: list[Vec3]
    error_cm: float
    error_axes_cm: Vec3
    subspace_error_cm: float
    evaluations: int
    psnr_est_db: float
    ssim_est: float
    psnr_true_db: float
    ssim_true: float
    psnr_est_registered_db: float
    lambda_est: list[float]
    lambda_true: list[float]
    sweep_est: LambdaSweep
    sweep_true: LambdaSweep
    timings: dict[str, float] = field(default_factory=dict)
    peak_rss_bytes: int = 0


@dataclass
class PipelineBench:
    """Result of :func:`bench_pipeline`.

    Attributes
    ----------
    setup : str
        Setup name.
    wall_shape, scene_shape : (int, int)
        Grids of the inversion (rows, cols).
    quick : bool
        Whether the wall grid was reduced (``--quick``).
    ambient : float
        Ambient light as a fraction of the mean signal.
    seed : int
        Noise seed of every capture.
    schedule : dict
        The search's :class:`SearchSchedule`, as a dict.
    fine_transport_s : float
        Time of the simulator's fine transport (computed once, shared).
    true_system_s : float
        Time of A and its normal system at the true position (once, shared).
    cases : list of PipelineCase
    peak_rss_bytes : int
        Peak resident memory of the whole benchmark.
    total_s : float
    """

    setup: str
    wall_shape: tuple[int, int]
    scene_shape: tuple[int, int]
    quick: bool
    ambient: float
    seed: int
    schedule: dict[str, Any] = field(default_factory=dict)
    fine_transport_s: float = 0.0
    true_system_s: float = 0.0
    cases: list[PipelineCase] = field(default_factory=list)
    peak_rss_bytes: int = 0
    total_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly figures (``periscope bench pipeline --json``)."""
        out = asdict(self)
        out["benchmark"] = "pipeline"
        return out


def default_schedule(quick: bool) -> SearchSchedule:
    """The pipeline's search; with ``quick``, fewer refinement points per axis."""
    schedule = SearchSchedule()
    if quick:
        subspace = dataclasses.replace(schedule.subspace, refine_points=QUICK_REFINE_POINTS)
        schedule = dataclasses.replace(schedule, subspace=subspace)
    return schedule


def quick_setup(setup: Setup, quick: bool) -> Setup:
    return setup.with_wall_shape(QUICK_WALL) if quick else setup


def true_position_system(setup: Setup, position: Sequence[float] | None) -> Vec3:
    if position is None:
        if setup.occluder.position is None:
            raise InputError("no occluder position: give one or set [occluder] position")
        position = setup.occluder.position
    return _vec(position)


def bench_pipeline(
    setup: Setup,
    *,
    scenes: Sequence[str] = SYNTHETIC_SCENES,
    photons: Sequence[float] = (1e6, 1e5),
    ambient: float = 0.2,
    seed: int = 0,
    position: Sequence[float] | None = None,
    quick: bool = False,
    schedule: SearchSchedule | None = None,
    capture: CaptureModel | None = None,
    lambdas: Sequence[float] | None = None,
    progress: ProgressFn | None = None,
    on_case: Callable[[PipelineCase], None] | None = None,
) -> PipelineBench:
    """Simulate, localize and reconstruct each scene at each photon level.

    Parameters
    ----------
    setup : Setup
        Geometry of the simulation and of the inversion (e.g.
        ``load_setup("nature2019")``).
    scenes : sequence of str
        Built-in scene names (:data:`BUILTIN_SCENES`; default the drawn ones,
        :data:`SYNTHETIC_SCENES`).
    photons : sequence of float
        Photo-electrons at the brightest pixel.
    ambient : float
        Ambient light, fraction of the mean signal (with the simulator's
        default tilt).
    seed : int
        Noise seed of each capture.
    position : (x, y, z), optional
        True anchor; defaults to the setup's ``[occluder] position``.
    quick : bool
        A fast look, not the figures: the wall grid :data:`QUICK_WALL` and
        :data:`QUICK_REFINE_POINTS` points per refinement axis.
    schedule : SearchSchedule, optional
        The search (default: the pipeline's; see ``quick``).
    capture : CaptureModel, optional
        Simulator knobs other than ``photons`` and ``ambient`` (which are set
        per case); default :class:`CaptureModel`.
    lambdas : sequence of float, optional
        The fixed-λ sweep (default :data:`SWEEP_LAMBDAS`).
    progress : callable, optional
        ``progress(label, fraction)``, fraction of the whole benchmark.
    on_case : callable, optional
        Called with each :class:`PipelineCase` as soon as it is done.

    Returns
    -------
    PipelineBench
    """
    t_start = time.perf_counter()
    setup = quick_setup(setup, quick)
    truth_pos = true_position_system(setup, position)
    for name in scenes:
        if name not in BUILTIN_SCENES:
            raise InputError(
                f"unknown built-in scene '{name}' (built-in: {', '.join(BUILTIN_SCENES)})"
            )
    if not photons or any(not p > 0 for p in photons):
        raise InputError("photons: expected one or more positive numbers")
    schedule = schedule or default_schedule(quick)
    sweep = tuple(SWEEP_LAMBDAS if lambdas is None else lambdas)
    base = capture or CaptureModel()
    cases = [(s, float(p)) for s in scenes for p in photons]
    report = progress or (lambda label, fraction: None)

    bench = PipelineBench(
        setup=setup.name,
        wall_shape=setup.wall.shape,
        scene_shape=setup.scene.shape,
        quick=quick,
        ambient=float(ambient),
        seed=int(seed),
        schedule=asdict(schedule),
    )
    report("fine transport", 0.0)
    t0 = time.perf_counter()
    a_fine = fine_transport(setup, truth_pos, base, scene_shape=oversampled_shape(setup))
    bench.fine_transport_s = time.perf_counter() - t0
    true_rec = TruePosition(setup, truth_pos)
    bench.true_system_s = true_rec.build_s

    for k, (scene_name, n_photons) in enumerate(cases):
        label = f"{scene_name} {n_photons:.0e}"

        def stage(name: str, fraction: float, k: int = k, label: str = label) -> None:
            report(f"{label} {name}", (k + min(max(fraction, 0.0), 1.0)) / len(cases))

        drawn, truth = draw_builtin_scene(scene_name, setup)
        model = dataclasses.replace(base, photons=n_photons, ambient=ambient)
        t0 = time.perf_counter()
        y = simulate_mismatched(
            setup, drawn, truth_pos, "none", model=model, seed=seed, transport=a_fine
        ).astype(np.float64)
        timings = {"simulate": time.perf_counter() - t0}
        run = run_case(setup, y, truth, schedule, lambda s, f: stage(s, 0.9 * job_fraction(s, f)))
        timings.update(run.timings)
        p_true, s_true, lam_true, t_true = true_rec.reconstruct(y, truth)
        timings["reconstruct_true"] = t_true
        stage("lambda sweep", 0.92)
        sweep_est = lambda_sweep(
            run.system_est,
            y,
            truth,
            auto_lambda=run.lam_est,
            auto_psnr_db=run.psnr_est,
            lambdas=sweep,
        )
        sweep_true = lambda_sweep(
            true_rec.system,
            y,
            truth,
            auto_lambda=lam_true,
            auto_psnr_db=p_true,
            lambdas=sweep,
        )
        timings["sweep_est"] = sweep_est.seconds
        timings["sweep_true"] = sweep_true.seconds
        err = offset_cm(run.estimate, truth_pos)
        # the estimate's image moved back by the shift its (x, z) error implies
        v, h = image_shift(setup, run.estimate, truth_pos)
        registered = translate_image(run.image, v, h)
        bench.cases.append(
            PipelineCase(
                scene=scene_name,
                photons=n_photons,
                true_position=truth_pos,
                estimate=run.estimate,
                subspace_estimate=run.subspace,
                per_channel=run.per_channel,
                error_cm=norm_cm(err),
                error_axes_cm=err,
                subspace_error_cm=norm_cm(offset_cm(run.subspace, truth_pos)),
                evaluations=run.evaluations,
                psnr_est_db=run.psnr_est,
                ssim_est=run.ssim_est,
                psnr_true_db=p_true,
                ssim_true=s_true,
                psnr_est_registered_db=psnr(registered, truth),
                lambda_est=run.lam_est,
                lambda_true=lam_true,
                sweep_est=sweep_est,
                sweep_true=sweep_true,
                timings=timings,
                peak_rss_bytes=peak_rss_bytes(),
            )
        )
        if on_case is not None:
            on_case(bench.cases[-1])
        stage("done", 1.0)
    bench.peak_rss_bytes = peak_rss_bytes()
    bench.total_s = time.perf_counter() - t_start
    return bench
