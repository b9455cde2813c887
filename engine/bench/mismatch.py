"""``periscope bench mismatch``: how far unmodelled physics moves the occluder estimate.

Each capture is simulated with one mismatch between the world and the
inversion's model (:data:`~periscope.engine.sim.mismatch.MISMATCHES`) and
inverted with the nominal setup; the estimate is compared with the
no-mismatch estimate and with the truth (cm, per axis).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.bench.pipeline import (
    JobRun,
    ProgressFn,
    TruePosition,
    Vec3,
    default_schedule,
    norm_cm,
    offset_cm,
    quick_setup,
    run_case,
    true_position_system,
)
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.capture.flatfield import flat_field_gain
from periscope.engine.errors import InputError
from periscope.engine.localize import SearchSchedule
from periscope.engine.model.setup import Setup
from periscope.engine.progress import job_fraction
from periscope.engine.sim.mismatch import (
    FLAT_FIELD_KINDS,
    GEOMETRIC,
    MISMATCHES,
    mismatched_setup,
    simulate_flat_field,
    simulate_mismatched,
)
from periscope.engine.sim.scenes import BUILTIN_SCENES
from periscope.engine.sim.simulate import (
    CaptureModel,
    draw_builtin_scene,
    fine_transport,
)


@dataclass
class MismatchCase:
    """One mismatch kind (:func:`bench_mismatch`); positions in metres, offsets in cm.

    Attributes
    ----------
    kind, description : str
        A key of :data:`MISMATCHES` and its description.
    estimate, subspace_estimate : (float, float, float)
        The pipeline's estimate and its stage-1 (subspace) estimate.
    shift_cm : (float, float, float)
        estimate − the no-mismatch (``none``) estimate, per axis.
    shift_norm_cm : float
        |shift|.
    error_cm : (float, float, float)
        estimate − truth, per axis.
    error_norm_cm : float
        |estimate − truth|.
    subspace_shift_cm, subspace_error_cm : (float, float, float)
        The same for the stage-1 estimate (against the no-mismatch stage-1
        estimate and the truth).
    psnr_est_db, ssim_est : float
        Automatic reconstruction at the estimate.
    psnr_true_db, ssim_true : float
        Automatic reconstruction at the true position (what the mismatch
        costs the reconstruction alone).
    lambda_est : list of float
        Automatic λ per channel at the estimate.
    fitted_falloff : dict of str to float
        The fall-off exponents the job fitted (axis → exponent), where the
        setup asks for it (``[emitter] fit_falloff``); empty otherwise.
    timings : dict of str to float
        Seconds: ``fine_transport`` (0 when shared with an earlier kind),
        ``simulate``, the pipeline's stages, ``reconstruct_true``.
    """

    kind: str
    description: str
    estimate: Vec3
    subspace_estimate: Vec3
    shift_cm: Vec3
    shift_norm_cm: float
    error_cm: Vec3
    error_norm_cm: float
    subspace_shift_cm: Vec3
    subspace_error_cm: Vec3
    psnr_est_db: float
    ssim_est: float
    psnr_true_db: float
    ssim_true: float
    lambda_est: list[float]
    fitted_falloff: dict[str, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class MismatchBench:
    """Result of :func:`bench_mismatch`.

    Attributes
    ----------
    setup : str
    wall_shape, scene_shape : (int, int)
    quick : bool
    scene : str
        Built-in scene of every capture.
    photons, ambient : float
    seed : int
    true_position : (float, float, float)
    schedule : dict
        The search's :class:`SearchSchedule`, as a dict.
    cases : list of MismatchCase
        ``none`` first.
    peak_rss_bytes : int
    total_s : float
    """

    setup: str
    wall_shape: tuple[int, int]
    scene_shape: tuple[int, int]
    quick: bool
    scene: str
    photons: float
    ambient: float
    seed: int
    true_position: Vec3
    schedule: dict[str, Any] = field(default_factory=dict)
    cases: list[MismatchCase] = field(default_factory=list)
    peak_rss_bytes: int = 0
    total_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly figures (``periscope bench mismatch --json``)."""
        out = asdict(self)
        out["benchmark"] = "mismatch"
        return out


def bench_mismatch(
    setup: Setup,
    *,
    kinds: Sequence[str] | None = None,
    scene: str = "mushroom",
    photons: float = 1e6,
    ambient: float = 0.2,
    seed: int = 0,
    position: Sequence[float] | None = None,
    quick: bool = False,
    schedule: SearchSchedule | None = None,
    capture: CaptureModel | None = None,
    progress: ProgressFn | None = None,
    on_case: Callable[[MismatchCase], None] | None = None,
    flat_field: bool = True,
) -> MismatchBench:
    """Localize and reconstruct captures simulated with each model mismatch.

    The inversion always uses ``setup`` (the nominal model). ``none`` is run
    first whether or not ``kinds`` names it: the shifts are measured from its
    estimate. Every capture uses the same scene, photon level and noise seed.
    With ``flat_field``, each kind of :data:`FLAT_FIELD_KINDS` is run a
    second time as ``KIND+flat``: the same capture divided by a simulated
    flat field (:func:`simulate_flat_field`, the bare wall evenly lit, as
    many photo-electrons as the capture, noise seed + 1;
    :func:`~periscope.engine.capture.flatfield.flat_field_gain`).

    Parameters
    ----------
    setup : Setup
    kinds : sequence of str, optional
        Keys of :data:`MISMATCHES` (default: all).
    scene : str
        Built-in scene.
    photons, ambient : float
        Photo-electrons at the brightest pixel; ambient fraction.
    seed : int
    position : (x, y, z), optional
        True anchor; defaults to the setup's ``[occluder] position``.
    quick : bool
        As for :func:`bench_pipeline`.
    schedule : SearchSchedule, optional
    capture : CaptureModel, optional
        Simulator knobs other than ``photons`` and ``ambient``.
    progress : callable, optional
        ``progress(label, fraction)``, fraction of the whole benchmark.
    on_case : callable, optional
        Called with each :class:`MismatchCase` as soon as it is done.

    Returns
    -------
    MismatchBench
    """
    t_start = time.perf_counter()
    setup = quick_setup(setup, quick)
    truth_pos = true_position_system(setup, position)
    requested = list(MISMATCHES) if kinds is None else list(kinds)
    for kind in requested:
        if kind not in MISMATCHES:
            raise InputError(f"unknown mismatch '{kind}' (known: {', '.join(MISMATCHES)})")
    order = ["none"] + [k for k in dict.fromkeys(requested) if k != "none"]
    if flat_field:
        order = [m for k in order for m in ([k, f"{k}+flat"] if k in FLAT_FIELD_KINDS else [k])]
    if scene not in BUILTIN_SCENES:
        raise InputError(
            f"unknown built-in scene '{scene}' (built-in: {', '.join(BUILTIN_SCENES)})"
        )
    schedule = schedule or default_schedule(quick)
    base = capture or CaptureModel()
    model = dataclasses.replace(base, photons=float(photons), ambient=float(ambient))
    report = progress or (lambda label, fraction: None)
    drawn, truth = draw_builtin_scene(scene, setup)
    fine_shape = drawn.shape[:2]
    bench = MismatchBench(
        setup=setup.name,
        wall_shape=setup.wall.shape,
        scene_shape=setup.scene.shape,
        quick=quick,
        scene=scene,
        photons=float(photons),
        ambient=float(ambient),
        seed=int(seed),
        true_position=truth_pos,
        schedule=asdict(schedule),
    )
    true_rec = TruePosition(setup, truth_pos)
    nominal_transport: NDArray | None = None  # shared by "none" and the photometric kinds
    reference: JobRun | None = None
    for k, kind in enumerate(order):

        def stage(name: str, fraction: float, k: int = k, kind: str = kind) -> None:
            report(f"{kind} {name}", (k + min(max(fraction, 0.0), 1.0)) / len(order))

        stage("fine transport", 0.0)
        timings: dict[str, float] = {"fine_transport": 0.0}
        mismatch = kind.removesuffix("+flat")
        transport = None if mismatch in GEOMETRIC else nominal_transport
        if transport is None:
            t0 = time.perf_counter()
            transport = fine_transport(
                mismatched_setup(setup, mismatch), truth_pos, model, scene_shape=fine_shape
            )
            timings["fine_transport"] = time.perf_counter() - t0
            if mismatch not in GEOMETRIC:
                nominal_transport = transport
        t0 = time.perf_counter()
        y = simulate_mismatched(
            setup, drawn, truth_pos, mismatch, model=model, seed=seed, transport=transport
        ).astype(np.float64)
        if kind != mismatch:
            flat = simulate_flat_field(setup, mismatch, photons=photons, seed=seed + 1)
            y = y / flat_field_gain(flat)
        del transport  # a geometric kind's A renders one capture: freed before its search
        timings["simulate"] = time.perf_counter() - t0
        run = run_case(setup, y, truth, schedule, lambda s, f: stage(s, 0.95 * job_fraction(s, f)))
        timings.update(run.timings)
        p_true, s_true, _, t_true = true_rec.reconstruct(y, truth)
        timings["reconstruct_true"] = t_true
        if reference is None:
            reference = run
        shift = offset_cm(run.estimate, reference.estimate)
        error = offset_cm(run.estimate, truth_pos)
        bench.cases.append(
            MismatchCase(
                kind=kind,
                description=MISMATCHES[mismatch]
                + (", divided by a flat field of the bare wall" if kind != mismatch else ""),
                estimate=run.estimate,
                subspace_estimate=run.subspace,
                shift_cm=shift,
                shift_norm_cm=norm_cm(shift),
                error_cm=error,
                error_norm_cm=norm_cm(error),
                subspace_shift_cm=offset_cm(run.subspace, reference.subspace),
                subspace_error_cm=offset_cm(run.subspace, truth_pos),
                psnr_est_db=run.psnr_est,
                ssim_est=run.ssim_est,
                psnr_true_db=p_true,
                ssim_true=s_true,
                lambda_est=run.lam_est,
                fitted_falloff=run.fitted_falloff,
                timings=timings,
            )
        )
        if on_case is not None:
            on_case(bench.cases[-1])
        stage("done", 1.0)
    bench.peak_rss_bytes = peak_rss_bytes()
    bench.total_s = time.perf_counter() - t_start
    return bench
