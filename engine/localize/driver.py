"""Occluder localization: the subspace search of equation 2, then three model-fit refinements.

The stages, each a module with its own configuration:

1. :mod:`~periscope.engine.localize.subspace` — the paper's subspace score
   on a coarse grid and coordinate rounds, per colour channel;
2. :mod:`~periscope.engine.localize.valley` — the regularized residual R(p)
   followed along the depth valley (a scan, then a finer re-scan);
3. :mod:`~periscope.engine.localize.tv_fit` — the data fit of the TV
   reconstruction F(p), Stein-corrected along depth, by coordinate rounds;
4. :mod:`~periscope.engine.localize.evidence_fit` — a quadratic-model
   trust-region search (COBYQA) on the evidence −2 log p(y | p), the scene
   integrated out.

Then :mod:`~periscope.engine.localize.curvature` estimates the position's
uncertainty from the evidence's curvature at the estimate.
:class:`SearchSchedule` composes the stages' configurations; a stage set
to ``None`` is skipped (stage 1 always runs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from periscope.engine.calibrate.falloff import (
    FalloffCalibration,
    calibrate_falloff,
    with_falloff,
)
from periscope.engine.errors import InputError
from periscope.engine.localize.curvature import UncertaintyConfig, estimate_uncertainty
from periscope.engine.localize.evidence_fit import (
    EvidenceConfig,
    evidence_setup,
    refine_by_evidence,
)
from periscope.engine.localize.search import ProgressFn, as_xyz, block_resize
from periscope.engine.localize.subspace import SubspaceConfig, search_subspace
from periscope.engine.localize.tv_fit import TVFitConfig, refine_by_tv_fit
from periscope.engine.localize.uncertainty import PositionUncertainty, unknown_uncertainty
from periscope.engine.localize.valley import ValleyConfig, follow_valley
from periscope.engine.model.setup import Setup
from threadpoolctl import threadpool_limits


@dataclass(frozen=True)
class SearchSchedule:
    """The whole search: one configuration per stage.

    Attributes
    ----------
    subspace : SubspaceConfig
        Stage 1 (always run).
    valley, tv_fit, evidence : config or None
        Stages 2, 3 and 4; ``None`` skips the stage.
    uncertainty : UncertaintyConfig or None
        The position's uncertainty after stage 4; ``None`` skips it.
    difference : bool
        Apply the vertical difference (background cancellation, equation 7)
        in stages 1–3 (stage 4's evidence always does).
    """

    subspace: SubspaceConfig = field(default_factory=SubspaceConfig)
    valley: ValleyConfig | None = field(default_factory=ValleyConfig)
    tv_fit: TVFitConfig | None = field(default_factory=TVFitConfig)
    evidence: EvidenceConfig | None = field(default_factory=EvidenceConfig)
    uncertainty: UncertaintyConfig | None = field(default_factory=UncertaintyConfig)
    difference: bool = True

    def subspace_only(self) -> SearchSchedule:
        """This schedule with stages 2–4 off (the published method alone)."""
        return replace(self, valley=None, tv_fit=None, evidence=None)


@dataclass(frozen=True)
class OccluderEstimate:
    """Where the occluder's anchor is, and how the search got there.

    Attributes
    ----------
    position : (x, y, z)
        The estimate, metres: the last stage's that ran.
    per_channel : list of (x, y, z)
        Stage-1 estimates of the R, G, B channels.
    subspace_position : (x, y, z)
        The combined stage-1 estimate.
    landscape : dict
        What each stage saw: ``coarse`` (grid axes and scores per channel)
        and ``rounds`` (the score along each refined axis) of stage 1;
        ``valley``, ``valley_rescan`` (and ``polish``) of stage 2; ``tv`` of
        stage 3; ``evidence`` of stage 4; ``uncertainty``, the stencil's
        points and values; ``stages``: per stage that ran, its wall time
        (``seconds``) and ``evaluations``.
    evaluations : int
        Transport matrices evaluated over all stages.
    uncertainty : PositionUncertainty or None
        The position's covariance and whether to trust it
        (:func:`~periscope.engine.localize.curvature.estimate_uncertainty`).
    calibration : FalloffCalibration or None
        Where the setup asks for it (``[emitter] fit_falloff``), the fall-off
        fitted at stage 2's estimate, on which stages 3 and 4 ran
        (:mod:`periscope.engine.calibrate.falloff`; also ``calibration`` in
        the landscape).
    """

    position: tuple[float, float, float]
    per_channel: list[tuple[float, float, float]]
    subspace_position: tuple[float, float, float]
    landscape: dict = field(default_factory=dict)
    evaluations: int = 0
    uncertainty: PositionUncertainty | None = None
    calibration: FalloffCalibration | None = None


def localize_occluder(
    setup: Setup,
    measurement: NDArray,
    *,
    schedule: SearchSchedule | None = None,
    progress: ProgressFn | None = None,
) -> OccluderEstimate:
    """Estimate the occluder's anchor position from a measurement.

    Parameters
    ----------
    setup : Setup
        Geometry; its ``[search]`` box bounds the anchor.
    measurement : ndarray, (rows, cols, channels)
        The wall image at the setup's wall grid (or any grid: it is
        area-resized to each stage's grid).
    schedule : SearchSchedule, optional
    progress : callable, optional
        ``progress(stage, fraction)`` with stage "coarse", "refine", "valley",
        "polish", "tv", "evidence", "uncertainty".

    Returns
    -------
    OccluderEstimate

    Notes
    -----
    BLAS runs single-threaded during the search: its matrices are small and
    alternate with the OpenCL kernel's own threads, and a multi-threaded
    OpenBLAS spinning beside them was measured up to 45× slower on a loaded
    2-core machine.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _localize(setup, measurement, schedule or SearchSchedule(), progress)


def _localize(
    setup: Setup, measurement: NDArray, schedule: SearchSchedule, progress: ProgressFn | None
) -> OccluderEstimate:
    y = np.asarray(measurement, dtype=np.float64)
    if y.ndim != 3:
        raise InputError(f"measurement must be (rows, cols, channels), got shape {y.shape}")
    report = progress or (lambda stage_name, fraction: None)
    diff = schedule.difference
    clock = time.perf_counter()
    stages: dict[str, dict[str, float]] = {}

    def finished(stage: str, n_eval: int) -> None:
        nonlocal clock
        now = time.perf_counter()
        stages[stage] = {"seconds": now - clock, "evaluations": n_eval}
        clock = now

    first = search_subspace(setup, y, config=schedule.subspace, difference=diff, progress=report)
    landscape = first.landscape
    evaluations = first.evaluations
    position = first.position
    finished("subspace", first.evaluations)
    if schedule.valley is not None:
        position, more, n_eval = follow_valley(
            setup, y, position, config=schedule.valley, difference=diff, progress=report
        )
        landscape.update(more)
        evaluations += n_eval
        finished("valley", n_eval)
    calibration = None
    if setup.emitter.fit_falloff:
        # fitted at stage 2's estimate, since a wrong exponent moves the position
        # that stages 3 and 4 find as well as the image; on stage 4's grids (half
        # the full wall's time), as the job fits again on its own at the end
        grid = evidence_setup(setup, y.shape[:2], schedule.evidence or EvidenceConfig())
        calibration = calibrate_falloff(
            grid,
            block_resize(y, grid.wall.shape),
            position,
            progress=lambda f: report("calibrate", f),
        )
        for fit in calibration.fits:
            setup = with_falloff(setup, fit.axis, fit.exponent)
        landscape["calibration"] = calibration.to_dict()
        finished("calibrate", sum(len(f.exponents) for f in calibration.fits))
    if schedule.tv_fit is not None:
        alternatives = [
            np.asarray(t["position"])
            for t in landscape.get("valley_rescan", [])
            if np.isfinite(t["residual"])
        ]
        position, landscape["tv"], n_eval = refine_by_tv_fit(
            setup,
            y,
            position,
            config=schedule.tv_fit,
            difference=diff,
            progress=report,
            alternatives=alternatives,
        )
        evaluations += n_eval
        finished("tv_fit", n_eval)
    if schedule.evidence is not None:
        position, landscape["evidence"], n_eval = refine_by_evidence(
            setup, y, position, config=schedule.evidence, progress=report
        )
        evaluations += n_eval
        finished("evidence", n_eval)
    if schedule.uncertainty is None:
        uncertainty = unknown_uncertainty(setup, position, "not estimated (switched off)")
    else:
        uncertainty, landscape["uncertainty"], n_eval = estimate_uncertainty(
            setup,
            y,
            position,
            landscape.get("evidence"),
            config=schedule.uncertainty,
            evidence=schedule.evidence,
            progress=report,
        )
        if n_eval:
            evaluations += n_eval
            finished("uncertainty", n_eval)
    landscape["stages"] = stages
    return OccluderEstimate(
        position=as_xyz(position),
        per_channel=[as_xyz(p) for p in first.per_channel],
        subspace_position=as_xyz(first.position),
        landscape=landscape,
        evaluations=evaluations,
        uncertainty=uncertainty,
        calibration=calibration,
    )
