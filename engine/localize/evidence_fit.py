"""Stage 4: maximize the evidence of the occluder's position, the scene integrated out.

A scan along x over the neighbouring basins of the patch lattice's ripple,
then a model-based trust-region search (COBYQA) from stage 3's estimate
(and from the scan's most likely point, where that lies in another basin) on
−2 log p(y | p), the scene
integrated out under a Gaussian smoothness prior
(:mod:`periscope.engine.inverse.evidence`), on stage 3's full-width wall
and the setup's scene grid. Stage 3's plug-in image and Monte-Carlo Stein
term are biased by as much as the differences between its basins a
millimetre apart; the evidence's complexity term is exact. Where the fit at
its end leaves a misfit χ²/ν above ``refine_misfit`` (the patches cannot
hold the scene, and the evidence ripples along x with their lattice), or
where the first pass moved past ``refine_move`` of a lattice period along x
(past a crest of that ripple), and the finer grid explains the data
better there (it removes a share of the misfit's excess that noise would
not), a second pass runs on twice the scene columns from that end and from
stage 3's estimate and keeps the more likely end. An end more than
``max_move`` periods from stage 3's estimate (unmodelled detail, such as a
wall albedo) is rejected and stage 3's estimate kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize
from numpy.typing import NDArray
from periscope.engine.inverse.evidence import SceneEvidence
from periscope.engine.localize.search import (
    ProgressFn,
    as_xyz,
    at_most,
    block_resize,
    is_valid,
    lattice_step,
    stage_setup,
)
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel
from threadpoolctl import threadpool_limits

#: Standard deviations of χ²/ν by which the finer grid's misfit must fall
#: below the first pass's for the second pass to run.
REFINE_SIGNIFICANCE = 3.0


@dataclass(frozen=True)
class EvidenceConfig:
    """Knobs of stage 4.

    Attributes
    ----------
    wall_shape, subsamples :
        Its grids (the scene grid is the setup's): the full-width wall of
        stage 3's final rounds (capped at the measurement's) and 4 × 4
        exact-area cells per patch.
    smoothness : float
        ε of the prior's precision ∇ᵀ∇ + ε I (correlations over about
        ε^{-1/2} patches).
    steps, trust_radius, tolerance, max_evaluations :
        The search's units (m in x, y, z: the search runs in p / steps),
        its first trust region's radius in those units, the radius (m) at
        which it stops and the cap on evaluations of one search (20–40
        are used).
    scan_periods, scan_points :
        Before the first pass's search, −2 log p at ``scan_points`` points a
        side along x over ± ``scan_periods`` periods of the patch lattice
        (:func:`~periscope.engine.localize.search.lattice_step`); where the
        most likely lies more than half a period from the search's end (in
        another basin), a second search starts from it.
        ``scan_points`` 0 turns the scan off.
    refine_misfit, refine_move, refine_columns, refine_gain :
        The second pass runs on ``refine_columns`` times
        the scene columns where the first pass's fit leaves χ²/ν above
        ``refine_misfit`` in some channel
        (:meth:`~periscope.engine.inverse.evidence.SceneEvidence.misfit`) or
        where it moved along x by more than ``refine_move`` periods of the
        patch lattice (:func:`~periscope.engine.localize.search.lattice_step`),
        and only where the finer grid explains the data better at the first
        pass's end: in some channel it removes more than ``refine_gain`` of
        the misfit's excess over 1, and more than
        :data:`REFINE_SIGNIFICANCE` standard deviations of χ²/ν (√(2/ν)).
        ∞ turns either trigger off; ``refine_columns`` 1 turns the pass off;
        ``refine_gain`` 0 keeps only the significance test, None neither
        (the pass runs on the triggers alone).
    max_move : float
        Where the end lies farther from stage 3's estimate than this many
        lattice periods along x, the evidence's model does not hold there
        and stage 3's estimate is kept.
    refine_blas_threads : int
        BLAS threads of the second pass (the rest of the search runs on
        one): an evaluation on its grids (the kernel's 6,552 × 2,088 matrix,
        the single-precision Gram, three Cholesky factors of 2,088 × 2,088)
        takes 0.81–0.87 s on two threads against 1.0–1.05 s on one.
    """

    wall_shape: tuple[int, int] = (52, 126)
    subsamples: int | None = 4
    smoothness: float = 0.1
    steps: tuple[float, float, float] = (0.001, 0.0015, 0.001)
    trust_radius: float = 0.5
    scan_periods: float = 1.0
    scan_points: int = 4
    tolerance: float = 2e-5
    max_evaluations: int = 150
    refine_misfit: float = 1.5
    refine_move: float = 0.5
    refine_columns: int = 2
    refine_gain: float | None = 0.45
    max_move: float = 2.0
    refine_blas_threads: int = 2


def refine_by_evidence(
    setup: Setup,
    y: NDArray,
    start: NDArray,
    *,
    config: EvidenceConfig,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, dict, int]:
    """Stage 4 as a whole: :func:`polish_by_evidence` on the stage's grids.

    ``setup`` is the full setup and ``y`` the measurement (rows, cols, C).
    """
    return polish_by_evidence(
        evidence_setup(setup, y.shape[:2], config), y, start, config=config, progress=progress
    )


def evidence_setup(setup: Setup, measured: tuple[int, int], config: EvidenceConfig) -> Setup:
    """Stage 4's grids: ``config.wall_shape`` capped at the ``measured`` wall grid and
    at the setup's, the setup's scene grid, ``config.subsamples``."""
    wall = at_most(config.wall_shape, (int(measured[0]), int(measured[1])))
    return stage_setup(setup, wall, None, config.subsamples)


def polish_by_evidence(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    config: EvidenceConfig | None = None,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, dict, int]:
    """Maximize the evidence of the position, the scene integrated out.

    .. math::

        \\hat p = \\arg\\min_p \\; -2 \\log p(y \\mid p) = \\arg\\min_p \\sum_c
        \\lVert d_c - m_c B 1 \\rVert^2_{\\Sigma_c(p)^{-1}} + \\log\\det \\Sigma_c(p),

    Σ_c(p) = σ_c² I + s_c² B(p) Q⁻¹ B(p)ᵀ under a Gaussian smoothness prior
    on the scene (:class:`periscope.engine.inverse.evidence.SceneEvidence`, its
    α_c = σ_c²/s_c² calibrated at ``start``), on the setup's grids (here
    the full-width wall, ``config.wall_shape``, and the setup's fixed scene
    grid). The evidence ripples along x with the period of one scene
    patch's shadow and a trust region stays in its start's basin, so the
    first pass first evaluates a scan along x over ± ``config.scan_periods``
    periods. Then COBYQA (scipy's model-based trust-region method) from
    ``start``, and again from the scan's most likely point where that lies
    over half a period from the first search's end, in units of
    ``config.steps`` (m per axis), with a first trust region of
    ``config.trust_radius`` of them, until the region has shrunk to
    ``config.tolerance`` (m) or after ``config.max_evaluations``; the start
    is its first point, so the result is never less likely than the start.
    The evidence is smooth in p (exact-area visibility) and, within one
    basin of the patch lattice's ripple, close to a quadratic: a quadratic
    model interpolating the evaluations finds its minimum in a half to a
    third of the evaluations of a Nelder–Mead simplex, and, as the
    evidence needs no warm start, in far fewer than coordinate rounds.
    Where the fit at the end leaves χ²/ν above
    ``config.refine_misfit`` in some channel (:meth:`SceneEvidence.misfit`), or where it moved
    along x by more than ``config.refine_move`` periods of the patch
    lattice (:func:`lattice_step`), and where at that end the finer grid's
    χ²/ν is lower in some channel by more than ``config.refine_gain`` of
    the excess χ²/ν − 1 and by more than :data:`REFINE_SIGNIFICANCE`
    standard deviations √(2/ν) (model error that the finer patches cannot
    hold, as on a real photograph, calls for no finer grid), a second pass
    runs on ``config.refine_columns`` times the scene columns, from the first
    pass's end and from ``start``, and keeps the more likely end. An end
    more than ``config.max_move`` lattice periods from ``start`` is
    rejected and ``start`` returned (``kept_start`` in the trace). Returns
    the position, the trace (``start`` and ``end`` positions, −2 log p at
    both, the calibrated α per channel, every evaluation's point and value, the scene grid,
    the misfit at the end, ``moved_periods`` (the first pass's move along
    x in lattice periods) and ``refined``, the second pass's own trace or
    None) and the number of evaluations of both passes.
    """
    config = config or EvidenceConfig()
    report = progress or (lambda stage_name, fraction: None)
    y = block_resize(np.asarray(measurement, dtype=np.float64), setup.wall.shape)
    origin = np.asarray(start, dtype=np.float64)
    # the search ends after 20-40 evaluations on full-size captures
    best, trace = _evidence_search(
        setup,
        y,
        origin,
        config,
        lambda n: report("evidence", 0.6 * min(n / 40.0, 1.0)),
    )
    trace["refined"] = None
    period = float(lattice_step(setup, origin)[0])
    # the first pass's move along x in periods of its ripple (one patch's shadow)
    trace["moved_periods"] = abs(best[0] - origin[0]) / period

    def too_far(p: NDArray) -> bool:
        return float(np.linalg.norm(p - origin)) > config.max_move * period

    rows, cols = setup.scene.shape
    factor = config.refine_columns
    poor_fit = max(trace["misfit"]) > config.refine_misfit
    far_move = trace["moved_periods"] > config.refine_move
    if factor > 1 and (poor_fit or far_move) and not too_far(best):
        finer = setup.with_scene_shape((rows, cols * factor))
        # from the first pass's end and from stage 3's estimate, the more likely
        # end kept: on the finer grid's own lattice ripple (one period 2.6 mm
        # for nature2019) the first pass's end can lie one period off; no scan,
        # as the first pass's scan chose that end's basin
        coarse = np.asarray(trace["misfit"], dtype=np.float64)

        def explains_better(fine: NDArray, dof: int) -> bool:
            """The finer grid's misfit at the first pass's end is that much lower."""
            assert config.refine_gain is not None
            gain = coarse - fine
            floor = REFINE_SIGNIFICANCE * np.sqrt(2.0 / dof)
            return bool(np.any((gain > config.refine_gain * (coarse - 1.0)) & (gain > floor)))

        best, trace["refined"] = _evidence_search(
            finer,
            y,
            [best, origin],
            config,
            lambda n: report("evidence", 0.6 + 0.39 * min(n / 50.0, 1.0)),
            blas_threads=config.refine_blas_threads,
            scan=False,
            proceed=None if config.refine_gain is None else explains_better,
        )
    # a run-away end (unmodelled detail): stage 3's estimate stands
    trace["kept_start"] = too_far(best)
    if trace["kept_start"]:
        best = origin.copy()
    report("evidence", 1.0)
    evaluations = len(trace["path"]) + (len(trace["refined"]["path"]) if trace["refined"] else 0)
    return best, trace, evaluations


def _evidence_search(
    setup: Setup,
    y: NDArray,
    starts: NDArray | Sequence[NDArray],
    config: EvidenceConfig,
    on_evaluation: Callable[[int], None],
    *,
    blas_threads: int = 1,
    scan: bool = True,
    proceed: Callable[[NDArray, int], bool] | None = None,
) -> tuple[NDArray, dict]:
    """Trust-region runs of :func:`polish_by_evidence` on ``setup``'s grids.

    One run from each of ``starts`` (one point (3,) or several; each with
    the scan along x where ``scan``), all under
    the α calibrated at the first, and the most likely end is kept. Returns that
    end and the trace: the winning run's start and end, −2 log p at both,
    α, every evaluation's point and value (``path``, all runs), the scene
    grid, the misfit (χ²/ν per channel, :meth:`SceneEvidence.misfit`) at
    the end and at the first start (``start_misfit``), the search's
    ``seconds`` and ``skipped``: where ``proceed(misfit, ν)`` is given and
    false at the first start, no search runs and that start is the end. The
    matrix that calibrates α also gives the first start's value (not
    evaluated again).
    """
    clock = time.perf_counter()
    evidence = SceneEvidence(y, setup.scene.shape, smoothness=config.smoothness)
    known: tuple[float, NDArray] | None = None
    path: list[tuple[list[float], float]] = []
    misfits: dict[tuple[float, ...], NDArray] = {}
    pinned = TransportModel(setup)
    points = np.atleast_2d(np.asarray(starts, dtype=np.float64))
    candidates = [
        q for k, q in enumerate(points) if not any(np.array_equal(q, r) for r in points[:k])
    ]
    reference = candidates[0]

    def transport(p: NDArray) -> NDArray:
        return pinned.matrix(as_xyz(p))

    with threadpool_limits(limits=blas_threads, user_api="blas"):
        first_matrix = pinned.matrix(as_xyz(reference))
        evidence.calibrate(first_matrix)
        if is_valid(setup, reference):
            known = evidence.at_calibration or evidence.value_and_misfit(first_matrix)
        del first_matrix
        skipped = (
            proceed is not None
            and known is not None
            and not proceed(np.asarray(known[1]), evidence.misfit_dof)
        )
        if skipped:
            # the finer grid explains the data no better: the first pass's end stands
            assert known is not None
            path.append((reference.tolist(), float(known[0])))
            misfits[tuple(reference.tolist())] = np.asarray(known[1])
            runs = [(float(known[0]), reference, reference, float(known[0]))]
        else:
            runs = [
                _trust_region_run(
                    evidence,
                    transport,
                    setup,
                    origin,
                    config,
                    path,
                    misfits,
                    on_evaluation,
                    known=known if k == 0 else None,
                    scan=_scan_offsets(setup, origin, config) if scan else None,
                )
                for k, origin in enumerate(candidates)
            ]
        last, origin, best, first = min(runs, key=lambda run: run[0])
        key = tuple(best.tolist())
        misfit = (misfits[key] if key in misfits else evidence.misfit(transport(best))).tolist()
    assert evidence.alpha is not None
    trace = {
        "start": origin.tolist(),
        "end": best.tolist(),
        "start_value": first,
        "end_value": last,
        "starts": [q.tolist() for q in candidates],
        "alpha": evidence.alpha.tolist(),
        "path": path,
        "scene_shape": list(setup.scene.shape),
        "misfit": misfit,
        "start_misfit": None if known is None else np.asarray(known[1]).tolist(),
        "single_precision_gram": evidence.single_precision_gram,
        "seconds": time.perf_counter() - clock,
        "skipped": skipped,
    }
    return best, trace


def _trust_region_run(
    evidence: SceneEvidence,
    transport: Callable[[NDArray], NDArray],
    setup: Setup,
    origin: NDArray,
    config: EvidenceConfig,
    path: list[tuple[list[float], float]],
    misfits: dict[tuple[float, ...], NDArray],
    on_evaluation: Callable[[int], None],
    *,
    known: tuple[float, NDArray] | None = None,
    scan: NDArray | None = None,
) -> tuple[float, NDArray, NDArray, float]:
    """One run of :func:`_evidence_search` from ``origin``: the scan, then COBYQA.

    −2 log p at ``origin`` and at ``origin`` + ``scan`` along x, then a
    COBYQA search from ``origin`` and, where the most likely scanned point
    lies over half a period from that search's end, another from it. In
    u = (p − origin) / ``config.steps``, bounded in depth to where the
    occluder lies between the scene and the wall; a point asked for twice
    is evaluated once. Appends each evaluation
    to ``path`` and its misfit to ``misfits`` (by point); returns (−2 log p
    at the end, the start, the end, −2 log p at the start). The start is
    the first point evaluated, so the end is never less likely than it;
    ``known`` is its value and misfit where it was already evaluated.
    """
    scale = np.asarray(config.steps, dtype=np.float64)
    first_index = len(path)
    finite: list[float] = []
    # what this run returned at each point (u as a tuple): a point asked for
    # twice (the scan's lowest, the model's start) is evaluated once
    returned: dict[tuple[float, ...], float] = {}

    def value(u: NDArray) -> float:
        key = tuple(np.asarray(u, dtype=np.float64).tolist())
        if key in returned:
            return returned[key]
        returned[key] = _evaluate(u)
        return returned[key]

    def _evaluate(u: NDArray) -> float:
        p = origin + u * scale
        misfit = np.full(evidence.data.shape[1], np.inf)
        if known is not None and not np.any(u):
            v, misfit = known
        elif is_valid(setup, p):
            v, misfit = evidence.value_and_misfit(transport(p))
        else:
            v = float("inf")
        misfits.setdefault(tuple(p.tolist()), np.asarray(misfit))
        path.append((p.tolist(), v if np.isfinite(v) else float("nan")))
        on_evaluation(len(path))
        if not np.isfinite(v):
            # a failed factorization: worse than anything seen, but finite,
            # so that the quadratic model stays defined
            top = max(finite, default=0.0)
            return top + abs(top) + 1.0
        finite.append(v)
        return v

    bounds = _depth_bounds(setup, origin, scale)

    def search(u_start: NDArray) -> None:
        scipy.optimize.minimize(
            value,
            u_start,
            method="COBYQA",
            bounds=bounds,
            options={
                "initial_tr_radius": config.trust_radius,
                "final_tr_radius": config.tolerance / float(scale.min()),
                "maxfev": config.max_evaluations,
            },
        )

    start = np.zeros(3)
    # the evidence ripples along x with the patch lattice and a trust region stays
    # in its start's basin: a scan along x over the neighbouring basins first
    trials = [(value(start), start)]
    for dx in scan if scan is not None else ():
        u = np.array([dx / scale[0], 0.0, 0.0])
        trials.append((value(u), u))
    u_lowest = min(trials, key=lambda t: t[0])[1]
    searched = len(path)
    search(start)
    if scan is not None and np.any(u_lowest):
        # the scan's most likely point more than half a period from the search's
        # end lies in another basin, which may be the deeper (its point is not
        # its basin's lowest, nor the start the start's): a search from it too
        half_period = float(np.max(np.abs(scan))) / (2.0 * config.scan_periods)
        ended = min(
            [(origin.tolist(), trials[0][0])] + [q for q in path[searched:] if np.isfinite(q[1])],
            key=lambda q: q[1],
        )
        if abs(origin[0] + u_lowest[0] * scale[0] - ended[0][0]) > half_period:
            search(u_lowest)
    # the end is the run's most likely point, not scipy's: an evaluation cut off by
    # maxfev is not taken into the model, so its result can miss the best
    run = path[first_index:]
    values = np.array([v for _, v in run], dtype=np.float64)
    first = float(values[0])
    if np.all(np.isnan(values)):
        return (np.inf, origin, origin, first)
    k = int(np.nanargmin(values))
    end, last = np.asarray(run[k][0], dtype=np.float64), float(values[k])
    return (last, origin, end, first)


def _scan_offsets(setup: Setup, origin: NDArray, config: EvidenceConfig) -> NDArray:
    """Offsets (m) along x of the scan before a run: ``config.scan_points`` a side over
    ± ``config.scan_periods`` lattice periods of ``setup``'s grid
    (:func:`~periscope.engine.localize.search.lattice_step`)."""
    n = int(config.scan_points)
    if n <= 0 or config.scan_periods <= 0:
        return np.zeros(0)
    reach = config.scan_periods * float(lattice_step(setup, origin)[0])
    k = np.concatenate([np.arange(-n, 0), np.arange(1, n + 1)])
    return k * (reach / n)


def _depth_bounds(setup: Setup, origin: NDArray, scale: NDArray) -> scipy.optimize.Bounds:
    """Bounds on u = (p − origin) / scale keeping the occluder strictly between scene and wall.

    x and z are free; the anchor's depth keeps every vertex at 0 < y < D
    (:func:`~periscope.engine.localize.search.is_valid`), with a margin of
    a micrometre.
    """
    depths = setup.occluder.triangles(origin)[..., 1] - origin[1]
    margin = 1e-6
    low = (margin - float(depths.min()) - origin[1]) / scale[1]
    high = (setup.wall.distance - margin - float(depths.max()) - origin[1]) / scale[1]
    if not low < 0.0 < high:
        # the start itself outside: no bound (its value is infinite)
        low, high = -np.inf, np.inf
    return scipy.optimize.Bounds([-np.inf, low, -np.inf], [np.inf, high, np.inf])
