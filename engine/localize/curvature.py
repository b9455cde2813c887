"""The position's uncertainty: the curvature of stage 4's evidence at the estimate.

After stage 4 (:mod:`.evidence_fit`) the evidence −2 log p(y | p) is
evaluated on a stencil around the estimate p̂ with the same grids, prior
and calibrated α as the pass that produced p̂, a quadratic is fitted
(:func:`~periscope.engine.localize.uncertainty.fit_quadratic`) and its
Hessian H gives Σ = max(1, χ²/ν) · 2 H⁻¹
(:mod:`periscope.engine.localize.uncertainty` has the derivation).

Why a stencil and not the search's own evaluations: stage 4's search
ends on a trust region a few hundredths of a millimetre wide, where the
evidence changes by less than the transport matrix's single-precision
rounding, and its earlier points lie along its path, not around p̂. The
stencil's centre is stage 4's end, whose value is the search's own. The stencil's
half-step is ``step`` scene-patch shadows per axis
(:func:`~periscope.engine.localize.uncertainty.shadow_scale`): the
evidence ripples along x and z with the period of one patch's shadow
(the patch lattice), and a central difference whose step is a whole period
cancels that ripple, so the curvature measured is the basin's, at the
scale on which trust is decided.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.inverse.evidence import SceneEvidence
from periscope.engine.localize.evidence_fit import EvidenceConfig, evidence_setup
from periscope.engine.localize.search import ProgressFn, block_resize, is_valid
from periscope.engine.localize.uncertainty import (
    PositionUncertainty,
    from_curvature,
    shadow_scale,
    unknown_uncertainty,
)
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel
from threadpoolctl import threadpool_limits


@dataclass(frozen=True)
class UncertaintyConfig:
    """Knobs of the position's uncertainty.

    Attributes
    ----------
    step : float
        The stencil's half-step per axis, in scene-patch shadows
        (:func:`~periscope.engine.localize.uncertainty.shadow_scale`).
    threshold : float
        The estimate is trusted while σ ≤ ``threshold`` shadows on every axis.
    """

    step: float = 1.0
    threshold: float = 1.0


def stencil(centre: NDArray | Sequence[float], step: NDArray | Sequence[float]) -> NDArray:
    """13 points (13, 3): the centre, ± ``step`` along each axis, ± (step_i, step_j) per pair.

    Enough for the 10 coefficients of a quadratic in 3-D, with the mixed
    terms from central differences
    H_ij ≈ [f(++) + f(−−) − f(±i) − f(±j) + 2f(0)]/(2 h_i h_j).
    """
    c = np.asarray(centre, dtype=np.float64)
    h = np.diag(np.asarray(step, dtype=np.float64))
    offsets = [np.zeros(3)]
    offsets += [sign * h[i] for i in range(3) for sign in (1.0, -1.0)]
    offsets += [sign * (h[i] + h[j]) for i, j in ((0, 1), (0, 2), (1, 2)) for sign in (1.0, -1.0)]
    return c + np.array(offsets)


def estimate_uncertainty(
    setup: Setup,
    measurement: NDArray,
    position: NDArray | Sequence[float],
    trace: dict | None,
    *,
    config: UncertaintyConfig,
    evidence: EvidenceConfig | None,
    progress: ProgressFn | None = None,
) -> tuple[PositionUncertainty, dict | None, int]:
    """The uncertainty of ``position``, stage 4's estimate, from its evidence's curvature.

    Parameters
    ----------
    setup : Setup
        The full setup (the shadow scale is its scene patch's).
    measurement : ndarray (rows, cols, C)
    position : (x, y, z)
        The search's final estimate, metres.
    trace : dict or None
        Stage 4's trace (``landscape["evidence"]``); None where it did not run.
    config : UncertaintyConfig
    evidence : EvidenceConfig or None
        Stage 4's configuration (its grids and prior).
    progress : callable, optional
        ``progress("uncertainty", fraction)``.

    Returns
    -------
    uncertainty : PositionUncertainty
    landscape : dict or None
        The stencil's ``points`` and ``values`` (−2 log p), or None.
    evaluations : int
        Transport matrices evaluated (12, the centre being stage 4's end; 13
        otherwise; 0 without stage 4).
    """
    if trace is None or evidence is None:
        reason = "stage 4 (the evidence) did not run, and only its criterion is a likelihood"
        return unknown_uncertainty(setup, position, reason), None, 0
    if trace.get("kept_start"):
        reason = (
            "stage 4's evidence ended farther than its leash from stage 3's estimate (detail "
            "the model does not hold) and stage 3's estimate was kept"
        )
        return unknown_uncertainty(setup, position, reason, trusted=False), None, 0
    t0 = time.perf_counter()
    report = progress or (lambda stage, fraction: None)
    final = trace["refined"] or trace
    y = np.asarray(measurement, dtype=np.float64)
    grid = evidence_setup(setup, y.shape[:2], evidence)
    grid = grid.with_scene_shape((int(final["scene_shape"][0]), int(final["scene_shape"][1])))
    scene_evidence = SceneEvidence(
        block_resize(y, grid.wall.shape), grid.scene.shape, smoothness=evidence.smoothness
    )
    scene_evidence.alpha = np.asarray(final["alpha"], dtype=np.float64)
    scene_evidence.single_precision_gram = bool(final.get("single_precision_gram", True))
    steps = config.step * shadow_scale(setup, position)
    points = stencil(position, steps)
    values = np.full(len(points), np.nan)
    misfit = np.full(y.shape[2], np.nan)
    valid = [i for i, p in enumerate(points) if is_valid(grid, p)]
    if np.array_equal(points[0], final["end"]) and np.isfinite(final["end_value"]):
        # the centre is the search's end: its value and misfit are the search's
        values[0], misfit = final["end_value"], np.asarray(final["misfit"])
        valid = valid[1:] if valid[:1] == [0] else valid
    threads = evidence.refine_blas_threads if trace["refined"] else 1
    with threadpool_limits(limits=threads, user_api="blas"):
        matrices = TransportModel(grid).iter_matrices(points[valid])
        for k, (i, a) in enumerate(zip(valid, matrices, strict=True)):
            if i == 0:
                values[i], misfit = scene_evidence.value_and_misfit(a)
            else:
                values[i] = scene_evidence.value(a)
            report("uncertainty", (k + 1) / len(valid))
    finite = np.where(np.isfinite(values), values, np.nan)
    uncertainty = from_curvature(
        setup,
        position,
        points,
        finite,
        misfit=np.asarray(misfit).tolist(),
        step=steps,
        threshold=config.threshold,
        evaluations=len(valid),
        seconds=time.perf_counter() - t0,
    )
    landscape = {"points": points.tolist(), "values": finite.tolist()}
    return uncertainty, landscape, len(valid)
