"""Stage 3: the data fit F of the TV-regularized, non-negative reconstruction.

F(p) (:func:`polish_by_tv_fit`) weighs the channels' misfits by their
signal-to-noise ratio (:func:`channel_weights`). It is evaluated first at
the valley floor of each re-scanned depth (F ranks depths that stage 2's R
barely separates), then minimized by coordinate rounds from the lowest.
F alone is biased towards the wall at low photon counts (there the fit has
more degrees of freedom with which to fit the noise), so it is corrected
along depth by Stein's unbiased risk estimate, its divergence term
estimated by Monte Carlo at the valley's floor. Depth moves follow the ray
from the scene's centre, and the final rounds run on a wall grid of the
full width (52 × 126 for ``nature2019``), where x is pinned; a last check
compares F one patch row above and below (:func:`hop_patch_lattice`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.inverse.noise import estimate_noise_sigma
from periscope.engine.inverse.normal import NormalSystem, background_model
from periscope.engine.inverse.tv import solve_tv_normal
from periscope.engine.localize.search import (
    Criterion,
    ProgressFn,
    at_most,
    coordinate_search,
    lattice_step,
    scene_centre,
    stage_setup,
)
from periscope.engine.localize.valley import Round
from periscope.engine.model.setup import Setup


@dataclass(frozen=True)
class TVFitConfig:
    """Knobs of stage 3.

    Attributes
    ----------
    rounds : tuple of ((span_x, span_y, span_z), points, order)
        Coordinate rounds of F: half-widths (m), points per axis (odd),
        axis order. The first scans x alone at 2 mm over ± 2 cm: x is the
        weakest axis and F ripples with the period of one scene patch seen
        from the occluder (about 5 mm), so a local step can stop a ripple
        away; the parabolic step and the local round after it refine within
        the ripple.
    wall_shape, subsamples :
        The rounds' grids (the scene grid is the setup's).
    lam : float
        λ of the fit (dimensionless, B normalized to σ₁ = 1).
    iterations, inner_iterations : int
        FISTA iterations per evaluation (warm-started from the previous
        position's images) and FGP iterations per proximal step.
    stein_probes : int
        Noise probes of the Stein correction along depth; 0 ranks the
        depths by F alone.
    depth_along_ray : bool
        Depth moves follow the ray from the scene's centre through the
        current point (:func:`~periscope.engine.localize.search.along_ray`),
        so that a step in depth does not undo the x found before it.
    final_rounds, final_wall_shape :
        Coordinate rounds of F after ``rounds`` on a wall grid of the full
        width (capped at the measurement's): the columns carry x, which a
        52 × 52 grid barely determines. Run twice: the estimate and the
        truth often lie along a diagonal valley of F (x with depth), which
        coordinate steps follow a zig-zag at a time.
    lattice_hop, lattice_iterations :
        After the final rounds, compare converged F (``lattice_iterations``
        FISTA iterations from a cold start) at the estimate with F one
        scene patch row above and below it (:func:`hop_patch_lattice`).
    """

    rounds: tuple[Round, ...] = (
        ((0.02, 0.0, 0.0), 21, "x"),
        ((0.002, 0.004, 0.002), 5, "xzy"),
    )
    wall_shape: tuple[int, int] | None = (52, 52)
    subsamples: int | None = 4
    lam: float = 1e-3
    iterations: int = 50
    inner_iterations: int = 3
    stein_probes: int = 2
    depth_along_ray: bool = True
    final_rounds: tuple[Round, ...] = (((0.003, 0.004, 0.002), 5, "xzy"),) * 2
    final_wall_shape: tuple[int, int] = (52, 126)
    lattice_hop: bool = True
    lattice_iterations: int = 300


def refine_by_tv_fit(
    setup: Setup,
    y: NDArray,
    start: NDArray,
    *,
    config: TVFitConfig,
    difference: bool = True,
    progress: ProgressFn | None = None,
    alternatives: Sequence[NDArray] = (),
) -> tuple[NDArray, list[dict], int]:
    """Stage 3 as a whole: :func:`polish_by_tv_fit` on the stage's grids.

    ``setup`` is the full setup; the grids are ``config``'s.
    """
    return polish_by_tv_fit(
        stage_setup(setup, config.wall_shape, None, config.subsamples),
        y,
        start,
        config=config,
        difference=difference,
        progress=progress,
        alternatives=alternatives,
    )


class TVFitCriterion(Criterion):
    """F(p) of stage 3: the data misfit of the TV-regularized, non-negative fit, over channels.

    Each channel's relative misfit is weighted by :func:`channel_weights`
    (its misfit then counts in units of its own noise variance).
    Successive evaluations warm-start FISTA from the previous images (the
    positions of a line search are millimetres apart). :meth:`values` adds
    ``depth_slope``·y, the linear depth trend of the Stein correction
    (:func:`polish_by_tv_fit`), zero until it is set.
    """

    def __init__(
        self,
        setup: Setup,
        y: NDArray,
        lam: float,
        difference: bool,
        *,
        iterations: int = 300,
        inner_iterations: int = 10,
        probes: int = 0,
        seed: int = 0,
    ) -> None:
        super().__init__(setup, y, difference)
        self.lam = float(lam)
        self.iterations = int(iterations)
        self.inner_iterations = int(inner_iterations)
        self.warm: NDArray | None = None
        self.depth_slope = 0.0
        # the same noise probes at every position: the Stein terms of nearby
        # positions then differ by the model's change, not by the draw
        self.probes = np.random.default_rng(seed).standard_normal((int(probes), *self.y.shape))
        # σ per channel of the pixel noise on the stage's wall grid, from the
        # measurement alone (a model fit's residual would count mismatch as noise)
        self.noise = estimate_noise_sigma(self.y)
        self.weights = channel_weights(self.y, self.noise, difference)

    def values(
        self, positions: NDArray, on_each: Callable[[], None] | None = None
    ) -> NDArray[np.float64]:
        """F + ``depth_slope``·y at each anchor position (C, 3); +inf where invalid."""
        return super().values(positions, on_each) + self.depth_slope * np.asarray(positions)[:, 1]

    def stein_terms(
        self, positions: NDArray, on_each: Callable[[], None] | None = None
    ) -> tuple[NDArray, NDArray]:
        """F and its Monte-Carlo Stein term 2 tr(J Σ)/‖d‖² at each position (+inf where invalid)."""
        both = self._atis_valid(positions, lambda a: self._fit(a, with_probes=True), 2, on_each)
        return both[:, 0], both[:, 1]

    def _value(self, a: NDArray) -> float:
        return self._fit(a, with_probes=False)[0]

    def _fit(self, a: NDArray, *, with_probes: bool) -> tuple[float, float]:
        nch = self.y.shape[2]
        system = NormalSystem.build(
            a, self.setup.wall.shape, difference=self.difference, spectrum=False, top=self.top
        )
        data = [system.channel(self.y[:, :, c]) for c in range(nch)]
        rhs = np.stack([d.rhs for d in data], axis=1)
        probe_rhs = []
        if with_probes:
            for z in self.probes:
                probe_rhs.append(
                    np.stack(
                        [
                            system.channel_at_scale(self.noise[c] * z[:, :, c], d.scale).rhs
                            for c, d in enumerate(data)
                        ],
                        axis=1,
                    )
                )
        copies = 1 + len(probe_rhs)
        # the perturbed problems share G: one batch, one G·X per iteration
        batch = np.concatenate([rhs, *[rhs + h for h in probe_rhs]], axis=1)
        x0 = None if self.warm is None else np.tile(self.warm, (1, copies))
        result = solve_tv_normal(
            system.gram32,  # G·X in single precision, as in reconstruct_scene
            batch,
            np.full(nch * copies, self.lam),
            self.setup.scene.shape,
            lipschitz=2.0,
            x0=x0,
            nonneg=True,
            max_iter=self.iterations,
            tol=1e-6,
            inner_iter=self.inner_iterations,
        )
        images = result.images.reshape(-1, nch * copies)
        self.warm = images[:, :nch]
        w = self.weights
        misfit = sum(
            w[c] * system.residual(images[:, c], d) / max(d.dd, 1e-300) for c, d in enumerate(data)
        )
        stein = 0.0
        for k, h in enumerate(probe_rhs, start=1):
            change = images[:, k * nch : (k + 1) * nch] - images[:, :nch]
            stein += sum(
                w[c] * 2.0 * float(h[:, c] @ change[:, c]) / max(d.dd, 1e-300)
                for c, d in enumerate(data)
            )
        return float(misfit), stein / max(len(probe_rhs), 1)


def channel_weights(y: NDArray, noise: NDArray, difference: bool = True) -> NDArray[np.float64]:
    """Weights w_c of the channels' relative misfits in F, mean 1.

    .. math::

        w_c \\propto \\lVert d_c \\rVert^2 / \\hat\\sigma_c^2, \\qquad
        \\sum_c w_c \\frac{\\lVert B \\hat g_c - d_c \\rVert^2}{\\lVert d_c \\rVert^2}
        \\propto \\sum_c \\frac{\\lVert B \\hat g_c - d_c \\rVert^2}{\\hat\\sigma_c^2},

    d_c = P D_v y_c the channel's projected data and σ̂_c its pixel noise
    (both on the stage's wall grid): the Gaussian log-likelihood summed
    over channels, in which a channel counts by its signal-to-noise ratio.
    Unweighted, a dim channel's misfit, mostly its own noise, would count
    as much as a bright one's (``docs/decisions.md``). Where σ̂ is not
    positive for every channel, the weights are all 1.

    Parameters
    ----------
    y : ndarray, (rows, cols, C)
        The measurement on the stage's wall grid.
    noise : ndarray, (C,)
        σ̂_c, in y's units.
    difference : bool
        Whether d is taken after the vertical difference (equation 7).
    """
    rows, cols, nch = y.shape
    d = background_model(y.reshape(-1, nch), (rows, cols), difference=difference)
    var = np.asarray(noise, dtype=np.float64) ** 2
    if not np.all(var > 0):
        return np.ones(nch)
    w = (d**2).sum(axis=0) / var
    return w / w.mean()


def polish_by_tv_fit(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    config: TVFitConfig | None = None,
    difference: bool = True,
    progress: ProgressFn | None = None,
    alternatives: Sequence[NDArray] = (),
) -> tuple[NDArray, list[dict], int]:
    """Coordinate search of the data fit of the TV-regularized, non-negative scene.

    .. math::

        F(p) = \\sum_c w_c \\lVert B(p) \\hat g_c(p) - d_c \\rVert^2 / \\lVert d_c \\rVert^2,
        \\qquad \\hat g_c(p) = \\arg\\min_{g \\ge 0}
        \\lVert B(p) g - d_c \\rVert^2 + \\lambda \\, \\mathrm{TV}(g)

    (λ = ``config.lam``, dimensionless, B normalized to σ₁ = 1; w_c the
    channels' weights by signal-to-noise, :func:`channel_weights`). The Tikhonov
    residual of stage 2 fits a shifted scene with negative values at the
    field's edge about as well as the true one, which leaves x a centimetre
    off on some scenes (letters, full size: 1.45 cm); non-negativity and TV
    remove that freedom, and F is lowest at the truth there. Only the data
    term counts: the objective with λ·TV added prefers positions whose
    reconstruction is blurrier (letters: 1 cm off).

    ``alternatives`` are other starting points, typically the valley's
    floor at each re-scanned depth: where R barely separates the depths
    (smooth scenes, few photons: blobs at 1e5 varies by 1.5 % over 6 cm),
    F ranks them, and the search starts from the lowest of ``start`` and
    those.

    F is biased along depth: nearer the wall the shadow is sharper, B(p)
    better conditioned, and the fit has more degrees of freedom with which
    to fit the noise, so F falls with y even past the truth at low photon
    counts (blobs at 1e5: F lowest 2.1 cm beyond the true depth, the
    fit's degrees of freedom up 37 % over those 6 cm). Stein's unbiased
    risk estimate corrects the misfit by the fit's sensitivity to the data,

    .. math::

        \\mathrm{SURE}(p) = F(p) + 2\\,\\mathrm{tr}(J_p \\Sigma)/\\lVert d \\rVert^2
        - \\mathrm{tr}\\,\\Sigma/\\lVert d \\rVert^2,

    J_p the Jacobian of the fitted data B ĝ with respect to d and Σ the
    covariance of d's noise (the last term does not depend on p). The trace
    is estimated by Monte Carlo (Ramani, Blu & Unser, IEEE TIP 17:1540,
    2008): with probes ε = P D_v n, n independent Gaussian pixel noise of
    the level σ estimated from the measurement alone
    (:func:`periscope.engine.inverse.noise.estimate_noise_sigma`), 2 tr(JΣ) ≈ 2 εᵀB(ĝ(d + ε)
    − ĝ(d)), the perturbed problems solved in the same batch as the
    channels. At the starting points (the valley's floor, a few cm of
    depth) the terms of ``config.stein_probes`` probes are fitted by a line in
    y (:func:`depth_trend`); its slope b then enters every later
    evaluation as F(p) + b·y, so the coordinate rounds in y see the
    correction as well. Depth moves follow the ray from the scene's centre
    (``config.depth_along_ray``). ``config.final_rounds`` then refine on a wall
    grid of full width (``config.final_wall_shape``), where x is
    far better determined; b carries over, the Stein term relative to ‖d‖²
    being the same on any wall grid to first order. Returns the position,
    the trace (its first entry, axis ``"start"``, holds the corrected F, the
    misfit, the Stein terms and b at the starting points; entries of the
    final rounds have ``wall``, their grid) and the number of evaluations.
    """
    config = config or TVFitConfig()

    def criterion(grid: Setup, probes: int = 0, iterations: int | None = None) -> TVFitCriterion:
        return TVFitCriterion(
            grid,
            measurement,
            config.lam,
            difference,
            iterations=config.iterations if iterations is None else iterations,
            inner_iterations=config.inner_iterations,
            probes=probes,
        )

    crit = criterion(setup, config.stein_probes)
    rounds = config.rounds
    final_rounds = config.final_rounds
    ray_centre = scene_centre(setup) if config.depth_along_ray else None
    first = np.asarray(start, dtype=np.float64)
    trace: list[dict] = []
    report = progress or (lambda stage_name, fraction: None)
    # progress in fits of the rounds' grid: a starting point's fit with
    # probes costs about three, a fit on the final grid about two (BᵀB)
    n_starts = 1 + len(alternatives) if len(alternatives) else 0
    start_cost = (3.0 if config.stein_probes > 0 else 1.0) * n_starts
    round_cost = float(sum(len(axes) * points for _, points, axes in rounds))
    final_cost = 2.0 * sum(len(axes) * points for _, points, axes in final_rounds)
    # three converged fits on the final grid, each about six of the rounds'
    hop_cost = 2.0 * 3 * 6.0 if config.lattice_hop else 0.0
    whole = max(start_cost + round_cost + final_cost + hop_cost, 1.0)
    share, middle = start_cost / whole, (start_cost + round_cost) / whole
    last = (start_cost + round_cost + final_cost) / whole
    if len(alternatives):
        starts = np.array([first, *[np.asarray(a, dtype=np.float64) for a in alternatives]])
        order = np.argsort(starts[:, 1])
        starts = starts[order]
        done = 0

        def tick() -> None:
            nonlocal done
            done += 1
            report("tv", share * done / len(starts))

        if config.stein_probes > 0:
            misfit, stein = crit.stein_terms(starts, on_each=tick)
            crit.depth_slope = depth_trend(starts[:, 1], stein)
        else:
            misfit = crit.values(starts, on_each=tick)
            stein = np.zeros(len(starts))
        values = misfit + crit.depth_slope * starts[:, 1]
        trace.append(
            {
                "round": -1,
                "axis": "start",
                "values": starts.tolist(),
                "residual": np.where(np.isfinite(values), values, np.nan).tolist(),
                "misfit": np.where(np.isfinite(misfit), misfit, np.nan).tolist(),
                "stein": np.where(np.isfinite(stein), stein, np.nan).tolist(),
                "depth_slope": crit.depth_slope,
            }
        )
        if np.isfinite(values).any():
            first = starts[int(np.nanargmin(np.where(np.isfinite(values), values, np.nan)))]
    position, more, n_eval = coordinate_search(
        crit,
        setup,
        first,
        rounds,
        "tv",
        lambda name, fraction: report(name, share + (middle - share) * fraction),
        ray_centre=ray_centre,
    )
    trace += more
    final_setup, final = setup, crit
    if final_rounds:
        wall = np.asarray(measurement).shape[:2]
        final_setup = setup.with_wall_shape(at_most(config.final_wall_shape, wall))
        final = criterion(final_setup)
        # the Stein term relative to ‖d‖² does not depend on the wall grid
        # (finer pixels: more of them, each noisier), so the slope carries over
        final.depth_slope = crit.depth_slope
        final.warm = crit.warm
        position, more, n_final = coordinate_search(
            final,
            final_setup,
            position,
            final_rounds,
            "tv",
            lambda name, fraction: report(name, middle + (last - middle) * fraction),
            ray_centre=ray_centre,
        )
        trace += [
            dict(t, round=t["round"] + len(rounds), wall=list(final_setup.wall.shape)) for t in more
        ]
        n_eval += n_final
    if config.lattice_hop:
        converged = criterion(final_setup, iterations=config.lattice_iterations)
        converged.depth_slope = crit.depth_slope
        before = final.evaluations
        position, hop = hop_patch_lattice(
            converged,
            final,
            final_setup,
            position,
            final_rounds or rounds[-1:],
            ray_centre=ray_centre,
        )
        trace.append(dict(hop, round=len(rounds) + len(final_rounds)))
        n_eval += converged.evaluations + final.evaluations - before
        report("tv", 1.0)
    return position, trace, n_eval


def hop_patch_lattice(
    converged: TVFitCriterion,
    search: TVFitCriterion,
    setup: Setup,
    position: NDArray,
    rounds: Sequence[tuple[tuple[float, float, float], int, str]],
    *,
    ray_centre: NDArray | None = None,
) -> tuple[NDArray, dict]:
    """Move to the neighbouring patch row in z where converged F is lower (``lattice_hop``).

    F (``converged``: fits from a cold start, iterated to convergence) is
    evaluated at p and at p ± Δz e_z, Δz from :func:`lattice_step`. Where a
    neighbour is lower, ``rounds`` of ``search`` (the final rounds'
    warm-started criterion) refine from it and the refined point replaces
    p if its converged F is below F(p). Returns the position and a trace
    entry (axis ``"lattice"``: the point checked, the z values tried, F at
    each, and the refined point's F and position when a hop was tried).
    """

    def cold(q: NDArray) -> tuple[float, NDArray | None]:
        """Converged F at q and the images fitted there."""
        converged.warm = None
        return float(converged.values(q[None])[0]), converged.warm

    p = np.asarray(position, dtype=np.float64)
    f0, _ = cold(p)
    dz = lattice_step(setup, p)[1]
    cands = [p - np.array([0.0, 0.0, dz]), p + np.array([0.0, 0.0, dz])]
    values, images = zip(*(cold(q) for q in cands), strict=True)
    entry: dict = {
        "axis": "lattice",
        "position": p.tolist(),
        "values": [float(p[2]), float(cands[0][2]), float(cands[1][2])],
        "residual": [v if np.isfinite(v) else float("nan") for v in (f0, *values)],
        "wall": list(setup.wall.shape),
    }
    i = int(np.argmin(values))
    if not values[i] < f0:
        return p, entry
    search.warm = images[i]  # start the refinement from the neighbour's converged images
    moved, _, _ = coordinate_search(
        search, setup, cands[i], rounds, "tv", None, ray_centre=ray_centre
    )
    f1, _ = cold(moved)
    entry.update(hop_position=moved.tolist(), hop_residual=f1)
    return (moved if f1 < f0 else p), entry


def depth_trend(depths: NDArray, stein: NDArray) -> float:
    """Slope (per metre of depth) of the least-squares line through the Stein terms.

    The Monte-Carlo terms of a few noise probes scatter by about 5 % from
    position to position, while the trend they share (more degrees of
    freedom nearer the wall) is smooth over the few centimetres of the
    valley's floor; the line keeps the trend and averages the scatter.
    Zero unless at least three finite terms at distinct depths.
    """
    ok = np.isfinite(stein) & np.isfinite(depths)
    y, s = np.asarray(depths)[ok], np.asarray(stein)[ok]
    if np.unique(np.round(y, 6)).size < 3:
        return 0.0
    return float(np.polyfit(y, s, 1)[0])
