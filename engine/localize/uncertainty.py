"""How well the occluder's position is determined, and whether to trust it.

The position's covariance comes from the curvature of the final
criterion, stage 4's evidence −2 log p(y | p) (:mod:`.curvature` measures
it). Near its minimum p̂ a likelihood is approximately Gaussian,

.. math::

    -2 \\log L(p) \\approx \\text{const} + (p - \\hat p)^T \\Sigma^{-1} (p - \\hat p),

so the Hessian of −2 log L is H = 2 Σ⁻¹ and the covariance Σ = 2 H⁻¹ (m²);
σ_i = √Σ_ii. The likelihood takes the misfit to be pixel noise; where the
fit leaves χ²/ν above 1 (on real photos the model's error, not the noise,
dominates the misfit) Σ is multiplied by χ²/ν, as if the noise variance
were that much larger (the Birge ratio): the Hessian of the data term scales
with 1/σ², the log-determinant's does not, so this is the inflation of the
data's part, the one that dominates.

The yardstick is the scene patch's shadow (:func:`shadow_scale`): the
occluder's move that shifts its shadow by one scene patch. Farther than
that, the reconstruction's pixels are misregistered by a patch or more, so
an estimate whose σ exceeds it on any axis, or with a position one shadow
away about as likely, is not trusted (:func:`from_curvature`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.localize.search import lattice_step
from periscope.engine.model.setup import Setup

#: Axis names in position order.
AXIS_NAMES = ("x", "y", "z")


def shadow_scale(setup: Setup, position: NDArray | Sequence[float]) -> NDArray[np.float64]:
    """The occluder's move (Δx, Δy, Δz), metres, that shifts its shadow by one scene patch.

    A ray from the wall point w through the occluder point o meets the scene
    plane at s = w + (o − w)·D/(D − y), D the wall's distance and y the
    occluder's depth (its anchor's, as :func:`lattice_step`).

    - Across (x, z), ∂s/∂o = D/(D − y): one patch (w_p × h_p) is
      Δx = w_p (D − y)/D and Δz = h_p (D − y)/D (:func:`lattice_step`).
    - Along depth, ∂s/∂y = (o − w)·D/(D − y)²: the shadow seen from w
      magnifies about w, by an amount that grows with the occluder's lateral
      distance from w. Δy is the depth move for which the root mean square
      over the wall's pixels of that shift, in patches, is one:

    .. math::

        \\Delta y = \\frac{(D - y)^2}{D} \\Big/ \\sqrt{
        \\frac{\\overline{(o_x - w_x)^2}}{w_p^2} + \\frac{\\overline{(o_z - w_z)^2}}{h_p^2}},

    the means over the wall grid's pixel centres and o the centre of the
    occluder's bounding box (stand included) at ``position``.
    """
    p = np.asarray(position, dtype=np.float64)
    d = setup.wall.distance
    lateral = lattice_step(setup, p)
    vertices = setup.occluder.triangles(p).reshape(-1, 3)
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    mean_dx2 = float(np.mean((setup.wall.column_x() - centre[0]) ** 2))
    mean_dz2 = float(np.mean((setup.wall.row_z() - centre[2]) ** 2))
    patches = np.sqrt(
        mean_dx2 / setup.scene.patch_width**2 + mean_dz2 / setup.scene.patch_height**2
    )
    depth = (d - float(p[1])) ** 2 / d / max(float(patches), 1e-12)
    return np.array([lateral[0], depth, lateral[1]])


@dataclass(frozen=True)
class QuadraticFit:
    """f(p) ≈ value + gradientᵀ u + ½ uᵀ hessian u, u = p − centre (metres).

    ``residual`` is the root mean square of the fit's residuals, in f's units.
    """

    centre: NDArray[np.float64]
    value: float
    gradient: NDArray[np.float64]
    hessian: NDArray[np.float64]
    residual: float


def fit_quadratic(
    points: NDArray,
    values: NDArray,
    *,
    centre: NDArray | Sequence[float],
    scale: NDArray | Sequence[float],
) -> QuadraticFit | None:
    """Least-squares quadratic through (point, value) pairs in 3-D.

    In scaled coordinates v = (p − centre)/scale, f ≈ c + bᵀv + ½ vᵀAv,
    10 coefficients; the gradient is b/scale and the Hessian
    H_ij = A_ij/(scale_i scale_j). Non-finite values are left out. None
    where fewer than 10 remain or the points do not determine every
    coefficient (the design matrix's rank is below 10).
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(values, dtype=np.float64)
    s = np.asarray(scale, dtype=np.float64)
    c = np.asarray(centre, dtype=np.float64)
    ok = np.isfinite(f)
    p, f = p[ok], f[ok]
    if f.size < 10:
        return None
    v = (p - c) / s
    pairs = [(0, 1), (0, 2), (1, 2)]
    design = np.column_stack(
        [np.ones(len(v)), v, 0.5 * v**2, *[v[:, i] * v[:, j] for i, j in pairs]]
    )
    if np.linalg.matrix_rank(design) < design.shape[1]:
        return None
    coef, *_ = np.linalg.lstsq(design, f, rcond=None)
    a = np.diag(coef[4:7])
    for k, (i, j) in enumerate(pairs):
        a[i, j] = a[j, i] = coef[7 + k]
    residual = float(np.sqrt(np.mean((design @ coef - f) ** 2)))
    return QuadraticFit(
        centre=c,
        value=float(coef[0]),
        gradient=coef[1:4] / s,
        hessian=a / np.outer(s, s),
        residual=residual,
    )


def covariance_from_hessian(
    hessian: NDArray, *, inflation: float = 1.0
) -> NDArray[np.float64] | None:
    """Σ = inflation · 2 H⁻¹ (m²) for the Hessian H of −2 log L (m⁻²).

    None where H (symmetrized) is not positive definite: the criterion is
    flat or falls along some direction and the position is not determined
    there.
    """
    h = 0.5 * (np.asarray(hessian, dtype=np.float64) + np.asarray(hessian).T)
    eigenvalues, vectors = np.linalg.eigh(h)
    if not np.all(np.isfinite(eigenvalues)) or eigenvalues.min() <= 0.0:
        return None
    return float(inflation) * 2.0 * (vectors / eigenvalues) @ vectors.T


def untrusted_axes(
    sigma: NDArray | Sequence[float], scale: NDArray | Sequence[float], *, threshold: float = 1.0
) -> list[str]:
    """The axes (of "x", "y", "z") along which σ exceeds ``threshold`` times the shadow scale."""
    s, k = np.asarray(sigma, dtype=np.float64), np.asarray(scale, dtype=np.float64)
    return [name for name, a, b in zip(AXIS_NAMES, s, k, strict=True) if not a <= threshold * b]


@dataclass(frozen=True)
class PositionUncertainty:
    """The position's uncertainty and whether the estimate is trusted.

    Attributes
    ----------
    covariance : ndarray (3, 3) or None
        Σ, m², inflated by ``inflation``; None where unknown or unbounded.
    shadow : ndarray (3,)
        The scene patch's shadow (:func:`shadow_scale`), m.
    trusted : bool or None
        Whether the estimate holds to within the patch's shadow
        (:func:`from_curvature`); None where no uncertainty was estimated
        (the position given, or stage 4 not run).
    method : str
        ``"evidence-curvature"`` or ``"none"``.
    reason : str or None
        Why there is no covariance, or why the estimate is not trusted.
    inflation : float or None
        The factor applied to 2 H⁻¹: max(1, χ²/ν) of the channel with the
        largest misfit at the estimate.
    misfit : list of float or None
        χ²/ν per channel at the estimate.
    contrast : float or None
        The smallest rise of −2 log p from the
        estimate to a stencil point, over the inflation and the point's
        squared distance in shadows; about min_i (shadow_i/σ_i)² for a
        quadratic criterion (:func:`from_curvature`).
    step : ndarray (3,) or None
        The stencil's half-step per axis, m.
    residual : float or None
        Root mean square of the quadratic fit's residuals (units of −2 log p).
    evaluations, seconds :
        What the estimate cost.
    """

    covariance: NDArray[np.float64] | None
    shadow: NDArray[np.float64]
    trusted: bool | None
    method: str
    reason: str | None = None
    inflation: float | None = None
    misfit: list[float] | None = None
    contrast: float | None = None
    step: NDArray[np.float64] | None = None
    residual: float | None = None
    evaluations: int = 0
    seconds: float = 0.0

    @property
    def sigma(self) -> NDArray[np.float64] | None:
        """σ per axis (x, y, z), m, or None."""
        if self.covariance is None:
            return None
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def warning(self) -> str | None:
        """One line for a user when the estimate is not trusted, else None."""
        if self.trusted is not False:
            return None
        return (
            f"the occluder position is not trusted: {self.reason}; the estimate (and the "
            "reconstruction) may be off by a scene patch or more"
        )

    def to_dict(self) -> dict[str, Any]:
        """The ``uncertainty`` section of ``result.json`` (cm and m² as named)."""
        sigma = self.sigma

        def cm(v: NDArray | None) -> list[float] | None:
            return None if v is None else (100.0 * v).tolist()

        return {
            "covariance_m2": None if self.covariance is None else self.covariance.tolist(),
            "sigma_cm": cm(sigma),
            "shadow_scale_cm": cm(self.shadow),
            "trusted": self.trusted,
            "method": self.method,
            "reason": self.reason,
            "warning": self.warning(),
            "misfit_inflation": self.inflation,
            "misfit": self.misfit,
            "shadow_contrast": self.contrast,
            "step_cm": cm(self.step),
            "quadratic_residual": self.residual,
            "evaluations": self.evaluations,
            "seconds": self.seconds,
        }


def _cm(values: NDArray) -> str:
    return ", ".join(f"{100.0 * float(v):.2f}" for v in values)


def unknown_uncertainty(
    setup: Setup, position: NDArray | Sequence[float], reason: str, *, trusted: bool | None = None
) -> PositionUncertainty:
    """No covariance, for ``reason``; ``trusted`` False where the reason is itself a doubt."""
    return PositionUncertainty(
        covariance=None,
        shadow=shadow_scale(setup, position),
        trusted=trusted,
        method="none",
        reason=reason,
    )


def from_curvature(
    setup: Setup,
    position: NDArray | Sequence[float],
    points: NDArray,
    values: NDArray,
    *,
    misfit: Sequence[float],
    step: NDArray | Sequence[float],
    threshold: float = 1.0,
    evaluations: int = 0,
    seconds: float = 0.0,
) -> PositionUncertainty:
    """The uncertainty at ``position`` from −2 log p at ``points`` around it (``points[0]`` is it).

    A quadratic is fitted (:func:`fit_quadratic`, scaled by ``step``) and
    Σ = max(1, max_c χ²_c/ν) · 2 H⁻¹ (:func:`covariance_from_hessian`),
    ``misfit`` the χ²_c/ν per channel. With κ the inflation, the shadow's
    contrast is

    .. math::

        C = \\min_{q \\ne \\hat p} \\frac{f(q) - f(\\hat p)}
        {\\kappa \\, \\lVert (q - \\hat p) / \\mathrm{shadow} \\rVert^2},

    the rise of f = −2 log p to each other point over the rise a Gaussian
    with σ_i = shadow_i would have there; C ≈ min_i (shadow_i/σ_i)² when f
    is quadratic, and it sees what a quadratic misses (a point one patch
    away about as likely, or more likely, than the estimate). Trusted
    when, with t = ``threshold``, σ_i ≤ t · shadow_i on every axis and
    C ≥ 1/t²; not trusted without a fit or where H is not positive definite
    (the evidence is flat or falls along some direction).
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(values, dtype=np.float64)
    centre = np.asarray(position, dtype=np.float64)
    ratios = [float(m) for m in misfit]
    inflation = max([1.0, *[m for m in ratios if np.isfinite(m)]])
    shadow = shadow_scale(setup, centre)
    fit = fit_quadratic(p, f, centre=centre, scale=step)
    covariance = None if fit is None else covariance_from_hessian(fit.hessian, inflation=inflation)
    distance2 = np.sum(((p - centre) / shadow) ** 2, axis=1)
    rise = (f - f[0]) / (inflation * np.where(distance2 > 0, distance2, np.nan))
    finite = np.isfinite(rise)
    contrast = float(np.min(rise[finite])) if np.isfinite(f[0]) and finite.any() else None
    if fit is None or contrast is None:
        reason: str | None = "too few finite evaluations of the evidence around it"
    elif covariance is None:
        reason = "the evidence is not convex around it (the position is not determined)"
    else:
        sigma = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
        wide = untrusted_axes(sigma, shadow, threshold=threshold)
        reason = None
        if wide:
            reason = (
                f"its sigma ({_cm(sigma)}) cm exceeds the scene patch's shadow "
                f"({_cm(shadow)}) cm along {', '.join(wide)}"
            )
        elif contrast < 1.0 / threshold**2:
            k = int(np.nanargmin(np.where(finite, rise, np.nan)))
            reason = (
                f"a position ({_cm(p[k] - centre)}) cm away is about as likely or more "
                f"(the scene patch's shadow: {_cm(shadow)} cm)"
            )
    return PositionUncertainty(
        covariance=covariance,
        shadow=shadow,
        trusted=reason is None,
        method="evidence-curvature",
        reason=reason,
        inflation=inflation,
        misfit=ratios,
        contrast=contrast,
        step=np.asarray(step, dtype=np.float64),
        residual=None if fit is None else fit.residual,
        evaluations=evaluations,
        seconds=seconds,
    )
