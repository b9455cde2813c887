"""Hidden-scene reconstruction: equations 3–8 of the paper, with λ chosen automatically.

Per colour channel c, with B = P D_v Â / σ₁ and d = P D_v y_c / (σ₁ s_c),

.. math::

    \\hat g_c = \\arg\\min_{g \\ge 0} \\lVert B g - d \\rVert^2 + \\lambda_c\\,\\mathrm{TV}(g),
    \\qquad \\hat f_c = s_c \\hat g_c

where D_v is the vertical difference (equation 7; background cancellation,
optional), taken at the scale of one scene patch's shadow on the wall
(``NormalSystem.smoothing``, σ rows of a Gaussian down each column:
:mod:`~periscope.engine.inverse.difference_scale`), P the projector
removing the plane that D_v leaves of a smooth room light sloping in z
(:class:`~periscope.engine.inverse.operators.BackgroundProjector`), σ₁ the
largest singular value of P D_vÂ and s_c the brightness of a uniform scene
giving the channel's mean wall irradiance, so that λ is
dimensionless and comparable across channels and exposures.

λ rule (``choose_lambda``): the λ whose image has the least estimated
error. From the discrepancy principle's λ (below), the grid of λ is
descended (one step down or up to two steps up at a time, while it falls)
on a Stein estimate of the error ‖ĝ_λ − g‖² in the scene domain, weighted
towards the directions the data determine (:mod:`periscope.engine.inverse.risk`:
W = G(G + μI)⁻¹, μ the noise variance per normalized measurement, the trace
term by four Monte-Carlo noise probes), summed over the three channels at
one shared λ; each channel then takes its own lowest estimate within one
grid step of the shared λ.
Measured at the true position on 64 full-size finer-model captures (four
drawn scenes and four photographs, 1e5 and 1e6 photo-electrons, noise
seeds 0–3): within 1 dB of the best of a λ sweep on all 64 (mean gap
0.13 dB, worst 0.88), against 59 of 64 for a descent per channel (worst
4.6 dB, rocket 1e5: :mod:`periscope.engine.inverse.risk`), and, on the 24 drawn
captures of seeds 0–2, 11 of 24 for the discrepancy rule alone (blobs at
1e5: 17.8 → 26.0 dB, the sweep's best 26.1).
The risk needs the truth only through its expectation; it is a fit to no
capture, and μ has no tuned constant. Tried on the same captures: the
unweighted estimate (μ = 0, Eldar's generalized SURE) and its global
minimum picked λ 10⁻⁶–10⁻⁴ (the noisiest images) in five of 24 channels,
its noise being that of the least-squares solution in directions the data
do not determine; the weighted estimate's global minimum, with two probes,
missed by 2.9–3.3 dB on two of eight captures (a spurious minimum on the
plateau below the discrepancy λ, where ĝ is barely regularized), hence the
descent from the discrepancy λ and four probes.

Model error (``lambda_rule="cross_validation"``, the default;
:func:`cross_validate_lambda`). The risk reads the whole misfit as noise of
Immerkær's level. At the risk's λ the fit from three of four folds of wall
column bands predicts the fourth (:mod:`periscope.engine.inverse.cross_validation`),
and a noise-only replica of the capture through the same folds gives the
held-out error that noise and estimation alone leave; the excess is the
model error τ̂² per channel, reported with its standard error. Where no
channel's τ̂² exceeds two standard errors the risk's λ stands; otherwise λ
ascends on the held-out error, and each channel keeps the larger of that
pick and the risk's. On the real capture ``shared/real/snlls`` at its
recorded position the risk picked 3·10⁻³ (correlation with the displayed
image 0.635); cross-validation picks 3·10⁻² (0.792; the best λ of a sweep
0.80). On the simulations the held-out misfit is the noise on most
channels, and where the scene's detail is finer than the patches (letters
at 1e6, red: held-out χ²/ν 1.29) the ascent kept the risk's λ.

λ of a difference taken at a scale (``system.smoothing`` > 0, the job's
default): the held-out error's minimum over a grid
(:func:`~periscope.engine.inverse.cross_validation.select_lambda_by_cross_validation`),
since the smoothed difference leaves correlated noise, which the risk's
estimate mistakes (it ran to the grid's smallest λ: ``docs/decisions.md``);
the model error is then measured at that λ against a noise-only replica.

The discrepancy principle (``discrepancy_lambda``), the start: a
discrepancy principle with the noise measured
from the data. Model mismatch on real photos keeps the residual far above
the photon noise, so a discrepancy target computed from the photon noise
alone is unreachable (and picks the smallest λ). Instead the noise variance
is estimated from the data by the residual of the unregularized
least-squares fit, σ̂² = R_LS / (M − N) (unbiased under the linear model; it
absorbs whatever the model cannot explain, so mismatch raises the target
with the floor), and λ is the largest value of a logarithmic sweep whose
residual satisfies R(λ) ≤ R_LS + α·N·σ̂²: the regularized fit may give back
a fraction α of the N degrees of freedom the least-squares fit used (counted
from the non-negative fit's own floor where that lies above the target).
α = 0.3 was calibrated on simulations with a finer model than the
inversion's, four scenes, 1e5 and 1e6 photo-electrons (the best-PSNR λ of
each channel had R/R_LS between 1.016 and 1.053, median 1.022, i.e. α ≈ 0.3).
On its own it is within 1 dB of the best of a sweep on only 11 of the 24
captures above: the α that would give the best PSNR differs between scenes
(0.23 for letters to 0.36 for blobs), and smooth or noisy captures want far
more regularization than any discrepancy budget resolves. The L-curve
corner and quasi-optimality picked λ 1–2 decades off; Mallows' C_p and
generalized cross-validation, which estimate the error of the fit to the
data rather than of the image, picked λ 3–10× too large (1.1–4.6 dB below
the best of the sweep).

Colour balance: A is the same for the three channels, so f̂_c are in the
channel's own radiometric units; a capture's white-balance gains (from raw
metadata, when present) are applied to the result, and the display image
(``to_display``) is scaled jointly over channels so that colour ratios are
kept; no hand-tuned gains.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.inverse.cross_validation import (
    MODEL_ERROR_SIGNIFICANCE,
    ascend_cross_validation,
    build_folds,
    cross_validation_errors,
    estimate_model_error,
    heldout_model_error,
    noise_replica,
    select_lambda_by_cross_validation,
)
from periscope.engine.inverse.noise import estimate_noise_sigma
from periscope.engine.inverse.normal import ChannelData, NormalSystem
from periscope.engine.inverse.risk import RISK_PROBES, descend_risk, noise_probes
from periscope.engine.inverse.tv import solve_tv_normal

#: λ values of the automatic sweep (dimensionless, see module docstring).
LAMBDA_GRID = np.logspace(-6, -0.5, 23)

#: The λ the cross-validation of a smoothed difference evaluates (10⁻⁴ to 10^−0.5).
CROSS_VALIDATION_GRID = LAMBDA_GRID[LAMBDA_GRID >= 0.99e-4]

#: The automatic λ's criteria (``lambda_rule``), see the module docstring.
LAMBDA_RULES = ("cross_validation", "risk")


@dataclass(frozen=True)
class Reconstruction:
    """A reconstructed hidden scene.

    Attributes
    ----------
    image : ndarray, (rows, cols, 3)
        Linear radiance, non-negative, scene-image orientation.
    lam : list of float
        λ per channel (dimensionless).
    diagnostics : dict
        Per channel: relative residual, σ̂, iterations, the λ sweep.
    """

    image: NDArray[np.float64]
    lam: list[float]
    diagnostics: dict = field(default_factory=dict)


def choose_lambda(
    system: NormalSystem,
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    probes: Sequence[NDArray],
    *,
    grid: Sequence[float] = tuple(LAMBDA_GRID),
    nonneg: bool = True,
) -> tuple[list[float], NDArray, list[dict]]:
    """The automatic λ per channel (see module docstring) and its solutions.

    The discrepancy principle (:func:`discrepancy_lambda`) gives the start;
    from their geometric mean the grid is descended
    (:func:`~periscope.engine.inverse.risk.descend_risk`) on the weighted Stein risk
    of :mod:`periscope.engine.inverse.risk` summed over channels, each channel then
    taking its lowest risk within one step of the shared λ, with ``probes``
    (K arrays (N, C), :func:`~periscope.engine.inverse.risk.noise_probes`) for its
    Monte-Carlo trace and μ = σ̂² = R_LS/(M − N) per channel. Without probes
    the discrepancy λ is returned.

    Returns
    -------
    lams : list of float, one per channel
    images : ndarray (rows, cols, channels), normalized solutions at those λ
    info : list of dict per channel: the discrepancy rule's λ tried, their
        residuals and target, its λ, and the risk at each λ evaluated
    """
    grid_arr = np.asarray(sorted(grid), dtype=np.float64)
    lams, images, infos = discrepancy_lambda(
        system, data, shape, grid=tuple(grid_arr), nonneg=nonneg
    )
    for lam, info in zip(lams, infos, strict=True):
        info["discrepancy_lambda"] = lam
    if not probes:
        return lams, images, infos
    # the shared descent starts at the geometric mean of the channels' discrepancy λ
    start = int(np.argmin(np.abs(np.log(grid_arr) - np.mean(np.log(lams)))))
    # σ̂² from the least-squares residual the discrepancy rule already measured
    mu = [info["least_squares_residual"] / max(system.m - system.n, 1) for info in infos]
    # every λ of a channel starts from the discrepancy rule's solution
    picks, solutions, risks = descend_risk(
        system,
        data,
        shape,
        start,
        grid_arr,
        probes,
        mu,
        x0=images.reshape(-1, len(data)),
        nonneg=nonneg,
    )
    for c, info in enumerate(infos):
        order = sorted(risks[c])
        info["risk"] = {
            "lambda": [float(grid_arr[k]) for k in order],
            "value": [risks[c][k] for k in order],
            "mu": float(mu[c]),
        }
    out = np.stack([g.reshape(shape) for g in solutions], axis=-1)
    return [float(grid_arr[i]) for i in picks], out, infos


def cross_validate_lambda(
    system: NormalSystem,
    y: NDArray,
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    start: Sequence[float],
    *,
    x0: NDArray,
    grid: Sequence[float] = tuple(LAMBDA_GRID),
    nonneg: bool = True,
) -> tuple[list[float], dict]:
    """λ per channel, raised by blocked cross-validation where the data show model error.

    At the grid value nearest the geometric mean of ``start`` (the risk's
    picks), the folds measure the capture and a noise-only replica of it
    made from the images ``x0`` (N, C;
    :func:`~periscope.engine.inverse.cross_validation.noise_replica`): the
    model error τ̂² of
    :class:`~periscope.engine.inverse.cross_validation.ModelError`. Where
    no channel's τ̂² exceeds ``MODEL_ERROR_SIGNIFICANCE`` standard errors
    (:mod:`.cross_validation`), the misfit is the noise the risk assumes and ``start``
    is returned. Otherwise the shared λ ascends on CV from there
    (:func:`~periscope.engine.inverse.cross_validation.ascend_cross_validation`)
    and each channel takes the larger of its CV pick and its ``start``: an
    error the model makes on top of the noise only ever calls for more
    regularization than the noise alone.

    Returns
    -------
    lams : list of float, one per channel
    info : dict
        ``lambda`` (the grid values evaluated), ``error`` (CV per channel
        at each, normalized units), ``cross_validation_lambda`` (the CV
        picks, or None where CV was not needed) and ``model_error`` (at the
        start: :class:`~periscope.engine.inverse.cross_validation.ModelError`'s fields).
    """
    grid_arr = np.asarray(sorted(grid), dtype=np.float64)
    nch = len(data)
    first = int(np.argmin(np.abs(np.log(grid_arr) - np.mean(np.log(np.asarray(start))))))
    sigma = estimate_noise_sigma(y)
    replica = noise_replica(system, x0, data, sigma)
    replica_data = [system.channel_at_scale(replica[:, :, c], d.scale) for c, d in enumerate(data)]
    both = build_folds(system, np.concatenate([y, replica], axis=2), [*data, *replica_data])
    # the capture and its replica in one batch per fold, at the start
    lam0 = [float(grid_arr[first])]
    twice = np.hstack([x0, x0])
    at_start = cross_validation_errors(
        system, both, [*data, *replica_data], shape, lam0, x0=twice, nonneg=nonneg
    )[:, 0, :]
    model_error = estimate_model_error(
        at_start[:, :nch], at_start[:, nch:], both, data, system, sigma
    )
    info: dict = {"model_error": model_error.to_dict(), "cross_validation_lambda": None}
    significant = [
        tau2 > MODEL_ERROR_SIGNIFICANCE * err
        for tau2, err in zip(model_error.variance, model_error.variance_error, strict=True)
    ]
    if not any(significant):
        info["lambda"] = [float(grid_arr[first])]
        info["error"] = [[float(at_start[:, c].sum())] for c in range(nch)]
        return [float(v) for v in start], info
    folds = [f.channels(slice(0, nch)) for f in both]
    picks, errors = ascend_cross_validation(
        system, folds, data, shape, first, grid_arr, known=at_start[:, :nch], x0=x0, nonneg=nonneg
    )
    chosen = [float(grid_arr[i]) for i in picks]
    order = sorted(errors[0])
    info["lambda"] = [float(grid_arr[k]) for k in order]
    info["error"] = [[errors[c][k] for k in order] for c in range(nch)]
    info["cross_validation_lambda"] = chosen
    return [max(c, float(r)) for c, r in zip(chosen, start, strict=True)], info


def discrepancy_lambda(
    system: NormalSystem,
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    *,
    grid: Sequence[float] = tuple(LAMBDA_GRID),
    alpha: float = 0.3,
    nonneg: bool = True,
    max_iter: int = 300,
) -> tuple[list[float], NDArray, list[dict]]:
    """The discrepancy principle's λ per channel (see module docstring) and its solutions.

    The rule picks the largest λ of ``grid`` whose residual R(λ) meets the
    target. R grows with λ, so that λ is found by bisection over the grid:
    ⌈log₂(len(grid) + 1)⌉ rounds (5 for the default 23 values) instead of
    a solve per value, each round one batch with the three channels' middle
    λ, warm-started from the solution at the nearest λ already solved.
    Where even the smallest λ misses the target (non-negativity alone keeps
    the fit's residual R₀ above R_LS + α·N·σ̂², e.g. a channel that is dark
    over much of the scene), the target becomes R₀ + α·N·σ̂² and the
    bisection runs again for that channel, instead of returning the smallest
    λ, the noisiest image (letters at 1e6, full size, red channel: λ 10⁻⁶ →
    10⁻², PSNR at the true position 22.1 → 23.9 dB).

    Returns
    -------
    lams : list of float, one per channel
    images : ndarray (rows, cols, channels), normalized solutions at those λ
    info : list of dict per channel: the λ tried, their residuals, the target
    """
    grid_arr = np.asarray(sorted(grid), dtype=np.float64)
    nl, nc = grid_arr.size, len(data)
    targets: list[tuple[float, float]] = []
    for d in data:
        _, r_ls = system.least_squares(d)
        sigma2 = r_ls / max(system.m - system.n, 1)
        targets.append((r_ls, r_ls + alpha * system.n * sigma2))
    lo = np.full(nc, -1)  # largest index known to meet the target
    hi = np.full(nc, nl)  # smallest index known to miss it
    tried: list[dict[int, tuple[float, NDArray]]] = [{} for _ in range(nc)]
    uniform = [system.uniform_level(d) for d in data]
    refloored = [False] * nc
    while True:
        for c in range(nc):
            if hi[c] == 0 and not refloored[c]:
                # even the smallest λ misses: non-negativity alone keeps the
                # residual above the target; measure the budget from that floor
                r_floor = tried[c][0][0]
                targets[c] = (targets[c][0], r_floor + (targets[c][1] - targets[c][0]))
                lo[c], hi[c], refloored[c] = 0, nl, True
        if not np.any(hi - lo > 1):
            break
        active = [c for c in range(nc) if hi[c] - lo[c] > 1]
        mids = [(lo[c] + hi[c]) // 2 for c in active]
        rhs = np.stack([data[c].rhs for c in active], axis=1)
        x0 = np.empty_like(rhs)
        for j, (c, i) in enumerate(zip(active, mids, strict=True)):
            if tried[c]:
                near = min(tried[c], key=lambda k: abs(k - i))
                x0[:, j] = tried[c][near][1]
            else:
                x0[:, j] = uniform[c]
        result = solve_tv_normal(
            system.gram32,
            rhs,
            grid_arr[mids],
            shape,
            lipschitz=2.0,
            x0=x0,
            nonneg=nonneg,
            max_iter=max_iter,
            tol=1e-4,
            inner_iter=5,
        )
        for j, (c, i) in enumerate(zip(active, mids, strict=True)):
            g = result.images[:, :, j].ravel()
            res = system.residual(g, data[c])
            tried[c][i] = (res, g)
            if res <= targets[c][1]:
                lo[c] = i
            else:
                hi[c] = i
    lams, picks, infos = [], [], []
    for c in range(nc):
        # none meets the target: the smallest λ (the lowest residual)
        i = int(lo[c]) if lo[c] >= 0 else min(tried[c])
        lams.append(float(grid_arr[i]))
        picks.append(tried[c][i][1].reshape(shape))
        order = sorted(tried[c])
        infos.append(
            {
                "lambda": [float(grid_arr[k]) for k in order],
                "residual": [tried[c][k][0] for k in order],
                "least_squares_residual": targets[c][0],
                "target": float(targets[c][1]),
            }
        )
    return lams, np.stack(picks, axis=-1), infos


def channel_lambdas(lam: float | Sequence[float]) -> list[float]:
    """λ per colour channel from one value or three; InputError unless all are ≥ 0."""
    values = [float(lam)] * 3 if np.ndim(lam) == 0 else [float(v) for v in lam]  # type: ignore[arg-type, union-attr]
    if len(values) != 3 or any(not np.isfinite(v) or v < 0 for v in values):
        raise InputError("lambda must be one or three non-negative numbers")
    return values


def reconstruct_scene(
    a: NDArray | NormalSystem,
    y: NDArray,
    *,
    scene_shape: tuple[int, int],
    lam: float | Sequence[float] | None = None,
    difference: bool = True,
    nonneg: bool = True,
    channel_gains: Sequence[float] | None = None,
    max_iter: int = 500,
    lambda_rule: str = "cross_validation",
) -> Reconstruction:
    """Reconstruct the hidden scene from a measurement (equations 3–7).

    Solves, per channel, min_{f ≥ 0} ‖D_v(Â f − y)‖² + λ TV(f) in the
    normalized form of the module docstring.

    Parameters
    ----------
    a : ndarray (M, N) or NormalSystem
        Â = A(p̂_o), or its prepared normal system (reused across frames).
    y : ndarray, (rows, cols, 3)
        Measurement at the wall grid.
    scene_shape : (rows, cols)
    lam : float or three floats, optional
        λ (dimensionless); chosen automatically when omitted.
    difference : bool
        Vertical-difference background cancellation (default, equation 7).
    nonneg : bool
        Constrain f ≥ 0.
    channel_gains : three floats, optional
        White-balance gains applied to the result (e.g. from raw metadata).
    lambda_rule : {"cross_validation", "risk"}
        The automatic λ's criterion (module docstring): the risk's descent
        alone, or followed by the blocked cross-validation's.
    """
    if lambda_rule not in LAMBDA_RULES:
        raise InputError(f"lambda_rule must be one of {', '.join(LAMBDA_RULES)}")
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 3 or y.shape[2] != 3:
        raise InputError(f"measurement must be (rows, cols, 3), got {y.shape}")
    wall_shape = (y.shape[0], y.shape[1])
    if isinstance(a, NormalSystem):
        system = a
    else:
        if a.shape != (wall_shape[0] * wall_shape[1], scene_shape[0] * scene_shape[1]):
            raise InputError(f"transport matrix {a.shape} does not match measurement {y.shape}")
        system = NormalSystem.build(a, wall_shape, difference=difference)
    data = [system.channel(y[:, :, c]) for c in range(3)]
    infos: list[dict] = [{}, {}, {}]
    if lam is None and system.smoothing > 0:
        lams, x0, cv_info = select_lambda_by_cross_validation(
            system,
            y,
            data,
            scene_shape,
            grid=tuple(CROSS_VALIDATION_GRID),
            extension=tuple(LAMBDA_GRID),
            nonneg=nonneg,
        )
        for c, info in enumerate(infos):
            info["cross_validation"] = {
                "lambda": cv_info["lambda"],
                "error": cv_info["error"][c],
                "pick": lams[c],
            }
    elif lam is None:
        probes = noise_probes(system, y, data, count=RISK_PROBES)
        lams, g0, infos = choose_lambda(system, data, scene_shape, probes, nonneg=nonneg)
        x0 = g0.reshape(-1, 3)
        for info, value in zip(infos, lams, strict=True):
            info["risk_lambda"] = value
        if lambda_rule == "cross_validation":
            lams, cv_info = cross_validate_lambda(
                system, y, data, scene_shape, lams, x0=x0, nonneg=nonneg
            )
            picks = cv_info["cross_validation_lambda"]
            for c, info in enumerate(infos):
                info["cross_validation"] = {
                    "lambda": cv_info["lambda"],
                    "error": cv_info["error"][c],
                    "pick": None if picks is None else picks[c],
                }
    else:
        lams = channel_lambdas(lam)
        x0 = np.maximum(np.stack([system.least_squares(d)[0] for d in data], axis=1), 0.0)
    rhs = np.stack([d.rhs for d in data], axis=1)
    result = solve_tv_normal(
        system.gram32,
        rhs,
        np.asarray(lams),
        scene_shape,
        lipschitz=2.0,
        x0=x0,
        nonneg=nonneg,
        max_iter=max_iter,
        tol=1e-6,
    )
    image = np.zeros((*scene_shape, 3))
    channels = []
    for c, d in enumerate(data):
        g = result.images[:, :, c]
        image[:, :, c] = d.scale * g
        _, r_ls = system.least_squares(d)
        channels.append(
            {
                "lambda": lams[c],
                "relative_residual": float(np.sqrt(system.residual(g, d) / max(d.dd, 1e-300))),
                "noise_estimate": float(
                    d.scale * system.sigma1 * np.sqrt(r_ls / max(system.m - system.n, 1))
                ),
                "sweep": infos[c],
            }
        )
    if channel_gains is not None:
        image *= np.asarray(channel_gains, dtype=np.float64)[None, None, :]
    diag = {"channels": channels, "iterations": result.iterations, "converged": result.converged}
    if lam is None and system.smoothing > 0:
        diag["model_error"] = heldout_model_error(
            system,
            y,
            data,
            cv_info["folds"],
            scene_shape,
            lams,
            result.images.reshape(system.n, -1),
            cv_info["errors_at_picks"],
            nonneg=nonneg,
        )
    elif lam is None and lambda_rule == "cross_validation":
        diag["model_error"] = cv_info["model_error"]
    return Reconstruction(np.maximum(image, 0.0), lams, diag)


def to_display(image: NDArray, *, percentile: float = 99.5) -> NDArray[np.uint8]:
    """8-bit sRGB for display: one scale for all channels (colour ratios kept)."""
    img = np.maximum(np.asarray(image, dtype=np.float64), 0.0)
    top = np.percentile(img, percentile)
    img = np.clip(img / top, 0.0, 1.0) if top > 0 else img
    srgb = np.where(img <= 0.0031308, 12.92 * img, 1.055 * img ** (1 / 2.4) - 0.055)
    return np.round(255 * srgb).astype(np.uint8)
