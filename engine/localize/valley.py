"""Stage 2: follow the residual's valley along depth.

On real photos the subspace peak is biased by centimetres
(``shared/real-photos.md``): K ≤ 10 singular vectors see only the coarsest
shadow structure. Around stage 1's estimate this stage minimizes the
residual of the full model fitted to all three channels,

.. math::

    R(p) = \\sum_c \\min_g \\lVert B(p) g - d_c \\rVert^2 + \\mu \\lVert \\nabla g \\rVert^2
           \\,/\\, \\lVert d_c \\rVert^2,

(regularized least squares on the differenced data, B normalized to
σ₁(B) = 1 so that μ is dimensionless), with exact-area visibility (the
plate's or a mesh's coverage: R is continuous in p).

R is lowest at the truth but, from centimetres away, a local search
stalls: R is sharply determined across the ray from the middle of the
scene through the occluder and weak, with local minima, along it (moving
along that ray keeps the shadow in place and only rescales it). So
:func:`scan_valley` steps the depth across the search box, carries the
point along the ray, re-minimizes (x, z) at each depth and keeps the
lowest R: first on a reduced scene grid, then again on a finer one at 1 cm
steps over ± 3 cm around that depth (the re-scan), whose floors are stage
3's starting points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from periscope.engine.inverse.normal import background_gram, largest_eigenvalue
from periscope.engine.inverse.operators import gradient
from periscope.engine.localize.search import (
    Criterion,
    ProgressFn,
    along_ray,
    coordinate_search,
    is_valid,
    line_minimum,
    projected_data,
    scene_centre,
    stage_setup,
)
from periscope.engine.model.setup import Setup

#: A coordinate round: half-widths (m) per axis, points per axis (odd), axis order.
Round = tuple[tuple[float, float, float], int, str]


@dataclass(frozen=True)
class ValleyConfig:
    """Knobs of stage 2.

    Attributes
    ----------
    step : float
        Depth step of the scan (m).
    rounds : tuple of (span, points)
        The (x, z) refinement at each depth: half-width (m) and points per
        axis of each round (x, then z; parabolic steps), to about 5 mm: the
        scan only ranks the depths, the re-scan refines.
    wall_shape, scene_shape, subsamples :
        The scan's grids (``None``: the setup's). The reduced scene grid
        makes the scan about 10× cheaper and its minimum stays at the true
        depth; its (x, z) are coarser, hence the re-scan.
    fine_step, fine_span, fine_rounds :
        The re-scan around the scan's lowest point: depth step and
        half-width (m; span 0 skips it) and its (x, z) rounds, to 0.8 mm.
    fine_scene_shape : (rows, cols) or None
        The re-scan's scene grid (``None``: the setup's); 22 × 27 costs a
        third of the full 29 × 36 per fit and is as accurate.
    mu : float
        μ of the smoothness penalty in R (dimensionless).
    polish_rounds : tuple of rounds
        Coordinate rounds of R after the re-scan (empty by default: stage 3
        refines; see ``docs/decisions.md``).
    polish_wall_shape, polish_subsamples :
        Grids of those rounds (the scene grid is the setup's).
    """

    step: float = 0.03
    rounds: tuple[tuple[float, int], ...] = ((0.015, 7), (0.005, 5))
    wall_shape: tuple[int, int] | None = (42, 42)
    scene_shape: tuple[int, int] | None = (15, 18)
    subsamples: int | None = 2
    fine_step: float = 0.01
    fine_span: float = 0.03
    fine_scene_shape: tuple[int, int] | None = (22, 27)
    fine_rounds: tuple[tuple[float, int], ...] = ((0.008, 5), (0.0025, 5), (0.0008, 5))
    mu: float = 1e-3
    polish_rounds: tuple[Round, ...] = ()
    polish_wall_shape: tuple[int, int] | None = (63, 63)
    polish_subsamples: int | None = 4


def follow_valley(
    setup: Setup,
    y: NDArray,
    start: NDArray,
    *,
    config: ValleyConfig,
    difference: bool = True,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, dict, int]:
    """Stage 2 as a whole: the scan, the re-scan and the optional polish rounds.

    Returns the position, the landscape entries (``valley``,
    ``valley_rescan``, ``polish``, those that ran) and the number of
    transport evaluations.
    """
    report = progress or (lambda stage_name, fraction: None)
    sub = config.subsamples
    landscape: dict = {}
    evaluations = 0
    valley_setup = stage_setup(setup, config.wall_shape, config.scene_shape, sub)
    rescan = config.fine_span > 0 and valley_setup.scene.shape != setup.scene.shape
    share = 0.6 if rescan else 1.0
    position, landscape["valley"], n_eval = scan_valley(
        valley_setup,
        y,
        start,
        config=config,
        difference=difference,
        progress=lambda name, f: report(name, share * f),
    )
    evaluations += n_eval
    if rescan:
        fine_setup = stage_setup(setup, config.wall_shape, config.fine_scene_shape, sub)
        depth = float(position[1])
        position, landscape["valley_rescan"], n_eval = scan_valley(
            fine_setup,
            y,
            position,
            config=config,
            difference=difference,
            step=config.fine_step,
            depth_range=(depth - config.fine_span - 1e-9, depth + config.fine_span + 1e-9),
            rounds=config.fine_rounds,
            progress=lambda name, f: report(name, share + (1 - share) * f),
        )
        evaluations += n_eval
    if config.polish_rounds:
        polish_setup = stage_setup(setup, config.polish_wall_shape, None, config.polish_subsamples)
        position, landscape["polish"], n_eval = polish_position(
            polish_setup, y, position, config=config, difference=difference, progress=report
        )
        evaluations += n_eval
    return position, landscape, evaluations


class ResidualCriterion(Criterion):
    """R(p) of stage 2: regularized least-squares misfit, summed over channels."""

    def __init__(self, setup: Setup, y: NDArray, mu: float, difference: bool) -> None:
        super().__init__(setup, y, difference)
        yr = self.y.reshape(-1, self.y.shape[2])
        self.dd, self.back = projected_data(yr, setup.wall.shape, difference)
        rows, cols = setup.scene.shape
        g = gradient(np.eye(setup.scene.size).reshape(rows, cols, -1)).reshape(-1, rows * cols)
        self.penalty = mu * (g.T @ g)

    def _value(self, a: NDArray) -> float:
        gram = background_gram(a, self.setup.wall.shape, difference=self.difference)
        s2 = largest_eigenvalue(gram, start=self.top, rtol=1e-9)
        h = (a.T @ self.back).astype(np.float64) / np.sqrt(s2)  # Bᵀd = Aᵀ D_vᵀ d
        gram *= 1.0 / s2
        gram += self.penalty
        # the transpose of the symmetric matrix is Fortran-ordered: no copy for LAPACK
        factor = scipy.linalg.cho_factor(gram.T, overwrite_a=True, check_finite=False)
        sol = scipy.linalg.cho_solve(factor, h, check_finite=False)
        fit = np.einsum("nc,nc->c", h, sol)
        return float(np.sum((self.dd - fit) / self.dd))


def scan_valley(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    config: ValleyConfig | None = None,
    difference: bool = True,
    step: float | None = None,
    depth_range: tuple[float, float] | None = None,
    rounds: Sequence[tuple[float, int]] | None = None,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, list[dict], int]:
    """Follow the residual's valley along depth and return its lowest point.

    The residual R(p) (module docstring) is sharply determined
    across the ray from the scene's centre through the occluder and weakly,
    with local minima, along it. From ``start`` the scan steps the depth y
    by ``step`` (default ``config.step``) towards both ends of
    ``depth_range`` (default: the ``[search]`` box's y), carrying
    the current point along the ray to the new depth and re-minimizing R
    over (x, z) there (``rounds``, default ``config.rounds``; parabolic
    steps); the point with
    the lowest R over all depths is returned, with the trace of
    (depth, position, residual) and the number of evaluations.
    """
    config = config or ValleyConfig()
    crit = ResidualCriterion(setup, measurement, config.mu, difference)
    box = (setup.search.x, setup.search.y, setup.search.z)
    centre = scene_centre(setup)
    step = config.step if step is None else float(step)
    lo, hi = box[1]
    if depth_range is not None:
        lo, hi = max(lo, depth_range[0]), min(hi, depth_range[1])
    xz_rounds = tuple(config.rounds if rounds is None else rounds)
    n_steps = int(np.floor((hi - lo) / step)) + 2
    done = 0

    def refine(p: NDArray) -> tuple[NDArray, float]:
        p = p.copy()
        for span, points in xz_rounds:
            for axis in (0, 2):
                p[axis] = line_minimum(crit, p, axis, span, points, box)[0]
        return p, float(crit.values(p[None, :])[0])

    def visit(p: NDArray) -> tuple[NDArray, float]:
        nonlocal done
        q, r = refine(p)
        trace.append({"depth": float(q[1]), "position": q.tolist(), "residual": r})
        done += 1
        if progress is not None:
            progress("valley", min(done / n_steps, 1.0))
        return q, r

    trace: list[dict] = []
    first = np.asarray(start, dtype=np.float64).copy()
    first[1] = float(np.clip(first[1], lo, hi))
    origin, _ = visit(first)
    for direction in (1.0, -1.0):
        p = origin
        while True:
            depth = float(p[1]) + direction * step
            if depth < lo - 1e-9 or depth > hi + 1e-9:
                break
            q = along_ray(p, centre, depth)
            if not is_valid(setup, q):
                break
            p, _ = visit(q)
    if progress is not None:
        progress("valley", 1.0)
    trace.sort(key=lambda t: t["depth"])
    finite = [t for t in trace if np.isfinite(t["residual"])]
    if not finite:
        return first, trace, crit.evaluations
    best = min(finite, key=lambda t: t["residual"])
    return np.asarray(best["position"]), trace, crit.evaluations


def polish_position(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    config: ValleyConfig | None = None,
    difference: bool = True,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, list[dict], int]:
    """Coordinate search of R(p) around ``start`` (see module docstring).

    Returns the position, the trace of residuals along each searched axis and
    the number of transport evaluations.
    """
    config = config or ValleyConfig()
    crit = ResidualCriterion(setup, measurement, config.mu, difference)
    return coordinate_search(crit, setup, start, config.polish_rounds, "polish", progress)
