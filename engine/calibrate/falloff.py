"""The emitter's angular fall-off, fitted to the capture by held-out error.

The model's radiance carries μ = cos(atan(Δz / D))^k_v · cos(atan(Δx / D))^k_h
(:class:`~periscope.engine.model.grids.Emitter`): the published code sets
k_v = 20 (18 in one script) and k_h = 1 for its LCD, and another monitor,
another viewing angle or a projector screen has its own. A wrong exponent
tilts every patch's light across the wall, which the scene cannot absorb
where the shadow's edges pin the patches: the prediction of wall columns
held out of the fit suffers.

For each exponent k of a grid over [0, k_max] (k_max = max(2 k_nominal,
:data:`SMALLEST_BRACKET`)) the transport matrix at the occluder position is
formed, the scene fitted with λ_c fixed (the automatic λ at the nominal
exponent, dimensionless, so the same relative regularization) and the
blocked cross-validation of :mod:`~periscope.engine.inverse.cross_validation`
gives the held-out misfit

.. math::

    \\chi^2_{\\text{held}}(k) = \\frac{1}{C\\,m} \\sum_c \\sum_j
        \\frac{e_{j,c}(k)}{2 \\hat\\sigma_c^2},

e_{j,c} fold j's held-out squared error in the measurement's units, m the
differenced measurements, σ̂_c the pixel noise. k̂ is the vertex of the
parabola through the grid's lowest point and its two neighbours, kept where
it is lower still (else the grid's lowest point). Its uncertainty is the
spread of the folds' own vertices: σ_k = std_j(k̂_j) / √J over the J folds;
where the lowest point is an end of the grid (k = 0: an emitter without
fall-off) the fit is reported ``at_bound`` with σ_k half the grid's step,
its resolution there.
Each axis is fitted in turn (vertical first), the next one at the previous
one's fit; where both are fitted, the rounds repeat (up to
:data:`MAX_ROUNDS`, each on the re-fit's grid below) until neither moves by
more than its σ. Rendered with k_h = 3 against the preset's (20, 1)
(mushroom, 10⁶, at the true position), one round fitted k_v = 24.89 (the
vertical absorbing the wrong horizontal) and then k_h = 2.17; three rounds
(22.64, 2.50), still short of (20, 3), in 101 s. Fit the vertical alone
where the horizontal is not in doubt.

A re-fit at a moved position (``around``: the job fits once at stage 2's
estimate, localizes on that fit and fits again at the end) spans
:data:`REFIT_POINTS` exponents over the earlier fit ± max(5 σ, 1).

The first fit runs on stage 4's grids (52 × 126 wall pixels and 4 × 4
cells per patch for ``nature2019``: 14.39 against 14.47 on the full grids
on the capture below, 0.4 cm from the truth, in half the time); the
re-fit on the job's own.

Why the job fits before stages 3 and 4 rather than after them: a wrong
exponent moves the position as well as the image. On that capture the job
with k_v = 20 ended 0.41 cm off (PSNR 14.7 dB); the exponent fitted there
(14.5) gave 15.9 dB at that position; stage 4 re-run on the fit moved the
estimate to 0.09 cm off and the image to 21.3 dB.

Measured on a simulated ``nature2019`` capture (mushroom, 10⁶
photo-electrons) rendered with k_v = 14 and inverted with the preset's 20,
at the true position: χ²_held 1.078, 1.053, 1.045, 1.053, 1.076 at
k_v = 8, 11, 14, 17, 20 (red), and the image's PSNR 17.3, 19.9, 21.6,
21.3, 19.5 dB.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.inverse.cross_validation import build_folds, cross_validation_errors
from periscope.engine.inverse.noise import estimate_noise_sigma
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.reconstruct import reconstruct_scene
from periscope.engine.model.grids import FALLOFF_AXES
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel

#: Exponents of the grid per axis (including 0 and k_max).
GRID_POINTS = 7

#: k_max for a nominal exponent below half of it (a flat emitter, k = 0 or 1).
SMALLEST_BRACKET = 4.0

#: Rounds of fits in turn where both axes are fitted (each after the first on
#: the re-fit's grid around the round before).
MAX_ROUNDS = 3

#: Exponents of a re-fit around an earlier fit, and its half-width: this many of
#: the earlier fit's σ, at least :data:`REFIT_MIN_HALF_WIDTH`.
REFIT_POINTS = 5
REFIT_SIGMAS = 5.0
REFIT_MIN_HALF_WIDTH = 1.0


@dataclass(frozen=True)
class FalloffFit:
    """One axis's fitted exponent.

    Attributes
    ----------
    axis : {"vertical", "horizontal"}
    nominal, exponent, sigma : float
        The setup's exponent, the fit and its standard error (dimensionless).
    at_bound : bool
        The fit is an end of the searched range (σ is then half its grid step).
    exponents, heldout_chi2 : tuple of float
        Every exponent evaluated and its held-out χ² (module docstring).
    """

    axis: str
    nominal: float
    exponent: float
    sigma: float
    at_bound: bool
    exponents: tuple[float, ...]
    heldout_chi2: tuple[float, ...]

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly: the fields, and ``fitted`` true."""
        return {**dataclasses.asdict(self), "fitted": True}


@dataclass(frozen=True)
class FalloffCalibration:
    """The fall-off fitted to a capture: the setup it gives and each axis's fit."""

    setup: Setup
    fits: tuple[FalloffFit, ...]

    def to_dict(self) -> dict[str, object]:
        """``{"falloff_<axis>": fit}`` for every axis, fitted or fixed by the setup."""
        out: dict[str, object] = {}
        fitted = {f.axis: f for f in self.fits}
        for axis in FALLOFF_AXES:
            if axis in fitted:
                out[f"falloff_{axis}"] = fitted[axis].to_dict()
            else:
                value = getattr(self.setup.emitter, f"falloff_{axis}")
                out[f"falloff_{axis}"] = {"exponent": value, "fitted": False}
        return out


def _check_axis(axis: str) -> None:
    if axis not in FALLOFF_AXES:
        raise InputError(f"fall-off axis must be one of {', '.join(FALLOFF_AXES)}, got {axis!r}")


def with_falloff(setup: Setup, axis: str, exponent: float) -> Setup:
    """``setup`` with the ``axis`` fall-off exponent replaced by ``exponent``."""
    _check_axis(axis)
    if axis == "vertical":
        emitter = dataclasses.replace(setup.emitter, falloff_vertical=float(exponent))
    else:
        emitter = dataclasses.replace(setup.emitter, falloff_horizontal=float(exponent))
    return dataclasses.replace(setup, emitter=emitter)


def heldout_misfit(
    setup: Setup,
    measurement: NDArray,
    position: Sequence[float] | NDArray,
    lams: Sequence[float],
    *,
    sigma: NDArray | None = None,
) -> NDArray[np.float64]:
    """Each fold's held-out χ² at ``position`` with λ_c = ``lams[c]`` (module docstring).

    Returns an array (J,): fold j's Σ_c e_{j,c} / (2 σ̂_c²), divided by
    C times the fold's measurements (the folds' bands are of equal width);
    their mean over the folds is χ²_held.
    """
    y = np.asarray(measurement, dtype=np.float64)
    noise = estimate_noise_sigma(y) if sigma is None else np.asarray(sigma, dtype=np.float64)
    a = TransportModel(setup).matrix(tuple(float(v) for v in position))
    system = NormalSystem.build(a, setup.wall.shape, spectrum=False)
    channels = y.shape[2]
    data = [system.channel(y[:, :, c]) for c in range(channels)]
    folds = build_folds(system, y, data)
    per_fold = np.zeros(len(folds))
    for c, d in enumerate(data):
        own = [f.channels(slice(c, c + 1)) for f in folds]
        errors = cross_validation_errors(system, own, [d], setup.scene.shape, [float(lams[c])])[
            :, 0, 0
        ]
        unit = (system.sigma1 * d.scale) ** 2  # normalized → measurement units²
        per_fold += errors * unit / (2.0 * float(noise[c]) ** 2)
    counts = np.array([f.count for f in folds], dtype=np.float64)
    return per_fold / (channels * counts)


def _vertex(k: NDArray, v: NDArray) -> float:
    """The vertex of the parabola through three points (k, v), or NaN where it opens down."""
    coef = np.polyfit(k, v, 2)
    return float(-coef[1] / (2.0 * coef[0])) if coef[0] > 0 else float("nan")


def _lowest_with_vertex(k: NDArray, v: NDArray) -> tuple[int, float]:
    """The grid's lowest point and the vertex of the parabola through it and its neighbours,
    clipped to the neighbours' span (NaN at the grid's ends or where it opens down)."""
    i = int(np.argmin(v))
    if i == 0 or i == len(k) - 1:
        return i, float("nan")
    vertex = _vertex(k[i - 1 : i + 2], v[i - 1 : i + 2])
    return i, float(np.clip(vertex, k[i - 1], k[i + 1])) if np.isfinite(vertex) else vertex


def exponent_grid(nominal: float, earlier: FalloffFit | None = None) -> NDArray[np.float64]:
    """The exponents a fit evaluates first (module docstring): over [0, k_max], or
    around an ``earlier`` fit of the same axis."""
    if earlier is None:
        return np.linspace(0.0, max(2.0 * nominal, SMALLEST_BRACKET), GRID_POINTS)
    half = max(REFIT_SIGMAS * earlier.sigma, REFIT_MIN_HALF_WIDTH)
    lo = max(earlier.exponent - half, 0.0)
    return np.linspace(lo, lo + 2.0 * half, REFIT_POINTS)


def fit_falloff_axis(
    setup: Setup,
    measurement: NDArray,
    position: Sequence[float] | NDArray,
    axis: str,
    lams: Sequence[float],
    *,
    earlier: FalloffFit | None = None,
    sigma: NDArray | None = None,
    progress: Callable[[float], None] | None = None,
) -> FalloffFit:
    """Fit one axis's exponent (module docstring); λ_c = ``lams[c]`` throughout.

    ``earlier``, a fit of this axis at another position, centres the grid;
    ``sigma`` is the pixel noise per channel (estimated from the capture if
    omitted).
    """
    report = progress or (lambda fraction: None)
    y = np.asarray(measurement, dtype=np.float64)
    if sigma is None:
        sigma = estimate_noise_sigma(y)
    nominal = float(getattr(setup.emitter, f"falloff_{axis}"))
    if earlier is not None:
        nominal = earlier.nominal
    grid = exponent_grid(nominal, earlier)
    per_fold = []
    for i, k in enumerate(grid):
        per_fold.append(
            heldout_misfit(with_falloff(setup, axis, k), y, position, lams, sigma=sigma)
        )
        report((i + 1) / (len(grid) + 1))
    folds = np.array(per_fold)  # (points, J)
    totals = folds.mean(axis=1)
    exponents = list(grid)
    values = list(totals)
    best, vertex = _lowest_with_vertex(grid, totals)
    exponent = float(grid[best])
    if np.isfinite(vertex) and not np.any(np.isclose(vertex, grid)):
        at_vertex = heldout_misfit(
            with_falloff(setup, axis, vertex), y, position, lams, sigma=sigma
        )
        exponents.append(vertex)
        values.append(float(at_vertex.mean()))
        if values[-1] < totals[best]:
            exponent = vertex
    report(1.0)
    # the folds' own vertices around the common best: their spread over √J
    own = []
    for j in range(folds.shape[1]):
        i, v = _lowest_with_vertex(grid, folds[:, j])
        own.append(v if np.isfinite(v) else float(grid[i]))
    at_bound = exponent in (float(grid[0]), float(grid[-1]))
    if at_bound:
        sigma_k = 0.5 * float(grid[1] - grid[0])
    else:
        sigma_k = float(np.std(own, ddof=1) / np.sqrt(len(own)))
    order = np.argsort(exponents)
    return FalloffFit(
        axis=axis,
        nominal=nominal,
        exponent=exponent,
        sigma=sigma_k,
        at_bound=at_bound,
        exponents=tuple(float(exponents[i]) for i in order),
        heldout_chi2=tuple(float(values[i]) for i in order),
    )


def calibrate_falloff(
    setup: Setup,
    measurement: NDArray,
    position: Sequence[float] | NDArray,
    *,
    axes: Sequence[str] | None = None,
    lam: Sequence[float] | None = None,
    around: FalloffCalibration | None = None,
    progress: Callable[[float], None] | None = None,
) -> FalloffCalibration:
    """Fit the emitter's fall-off exponents to the capture at ``position``.

    .. math::

        \\hat k = \\arg\\min_k \\chi^2_{\\text{held}}(k)

    per axis in turn (module docstring).

    Parameters
    ----------
    setup : Setup
        The geometry; its exponents are the nominal values.
    measurement : ndarray, (rows, cols, C)
        The wall image at the setup's wall grid, linear.
    position : (x, y, z)
        The occluder's anchor, metres (the localization's estimate).
    axes : sequence of {"vertical", "horizontal"}, optional
        The axes to fit (default: the setup's ``[emitter] fit_falloff``).
    lam : sequence of float, optional
        λ per channel (dimensionless); default the automatic λ at the
        nominal exponents (at ``around``'s where given).
    around : FalloffCalibration, optional
        An earlier fit (at another position): each axis it fitted starts
        from its value and is re-fitted on a grid around it.
    progress : callable, optional
        ``progress(fraction)``.

    Returns
    -------
    FalloffCalibration
        The setup with the fitted exponents, and each axis's fit.
    """
    for fit in around.fits if around is not None else ():
        setup = with_falloff(setup, fit.axis, fit.exponent)
    chosen = tuple(setup.emitter.fit_falloff if axes is None else axes)
    for axis in chosen:
        _check_axis(axis)
    report = progress or (lambda fraction: None)
    y = np.asarray(measurement, dtype=np.float64)
    if not chosen:
        return FalloffCalibration(setup, ())
    if lam is None:
        a = TransportModel(setup).matrix(tuple(float(v) for v in position))
        system = NormalSystem.build(a, setup.wall.shape)
        lam = reconstruct_scene(system, y, scene_shape=setup.scene.shape).lam
    lams = [float(v) for v in lam]
    sigma = estimate_noise_sigma(y)
    current = setup
    ordered = [axis for axis in FALLOFF_AXES if axis in chosen]
    earlier = {f.axis: f for f in around.fits} if around is not None else {}
    # one axis is one fit; two are fitted in turn until neither moves by more
    # than its σ (a wrong horizontal exponent pulls the vertical fit with it)
    rounds = 1 if len(ordered) == 1 else MAX_ROUNDS
    steps = rounds * len(ordered)
    step = 0
    for _ in range(rounds):
        moved = False
        for axis in ordered:

            def axis_progress(f: float, k: int = step) -> None:
                report(min((k + f) / steps, 1.0))

            before = earlier.get(axis)
            fit = fit_falloff_axis(
                current,
                y,
                position,
                axis,
                lams,
                earlier=before,
                sigma=sigma,
                progress=axis_progress,
            )
            step += 1
            moved |= before is None or abs(fit.exponent - before.exponent) > max(
                fit.sigma, before.sigma
            )
            earlier[axis] = fit
            current = with_falloff(current, axis, fit.exponent)
        if not moved:
            break
    report(1.0)
    return FalloffCalibration(current, tuple(earlier[axis] for axis in ordered))
