"""Blocked cross-validation of the reconstruction over bands of wall columns.

What the model cannot explain does not behave like the photon noise: on a
real photograph the scene absorbs part of it (the fit's own residual looks
almost white), and what is left is spatially correlated. A criterion that
needs no noise model asks instead how well the reconstruction from part of
the wall predicts the rest.

The measurements of the (differenced) wall grid are split by column into
``FOLDS × BANDS_PER_FOLD`` vertical bands of equal width; fold k holds
every band whose index is k modulo ``FOLDS`` (interleaved, so that each
fold spans the whole wall). With G, h, dᵀd the normalized normal system of
:mod:`~periscope.engine.inverse.normal` and G_k, h_k, (dᵀd)_k the same
sums over fold k's measurements alone, the fit without fold k and its
prediction error on fold k are

.. math::

    \\hat g_{-k}(\\lambda) = \\arg\\min_{g \\ge 0}
        g^T (G - G_k) g - 2 (h - h_k)^T g + \\lambda\\,\\mathrm{TV}(g),
    \\qquad
    e_k(\\lambda) = \\hat g_{-k}^T G_k \\hat g_{-k} - 2 h_k^T \\hat g_{-k} + (d^Td)_k,

and CV(λ) = Σ_k e_k(λ), in the normalized units of the reconstruction
(each channel scaled to its mean brightness, the λ comparable with the
full fit's). G_k = B_kᵀB_k is formed from fold k's rows of B = P D_v Â
(:func:`~periscope.engine.inverse.normal.background_gram`'s factors) by a
symmetric rank update, so the four folds cost about one Gram in all.

The bands are whole columns because the vertical difference couples
neighbouring rows, and wide (1/16 of the wall each) because a held-out
column next to a fitted one would be predicted through the same correlated
misfit. Measured at the known position of ``shared/real/snlls`` (a real
photograph, 128 × 128 wall): bands of 8 and 16 columns chose the same λ
within one step of 10^0.25, and bands of rows chose λ two to four steps
larger (rows share the vertical difference's coupling).

The model error. Under noise alone, a held-out differenced measurement
misses by the noise's own variance 2σ̂² (σ̂ the pixel noise,
:func:`~periscope.engine.inverse.noise.estimate_noise_sigma`) plus the
prediction's variance; :func:`estimate_model_error` reports CV/(2σ̂² m) per channel
(m the measurements), ≈ 1 when the misfit is noise, and its excess over 1
is the model error's share as the data reveal it (:class:`ModelError`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.inverse.noise import estimate_noise_sigma
from periscope.engine.inverse.normal import (
    ChannelData,
    NormalSystem,
    back_project,
    background_model,
    gram_matrix,
)
from periscope.engine.inverse.operators import BackgroundProjector, VerticalDifference
from periscope.engine.inverse.tv import solve_tv_normal

#: Folds of the cross-validation.
FOLDS = 4

#: Bands of wall columns per fold (the wall is cut into FOLDS × BANDS_PER_FOLD bands).
BANDS_PER_FOLD = 4

#: Standard errors by which τ̂² must exceed zero before λ is cross-validated.
MODEL_ERROR_SIGNIFICANCE = 2.0

#: Relative standard error of Immerkær's σ̂² times √n (n pixels): 2.9 % in σ̂
#: on 46 × 46 pixels of Gaussian noise (200 draws), 2 × 0.029 × 46 ≈ 2.7.
NOISE_VARIANCE_ERROR = 2.7


@dataclass(frozen=True)
class Fold:
    """One fold's sums over its held-out measurements, normalized like the system.

    Attributes
    ----------
    gram : ndarray (N, N)
        G_k, float64.
    rhs : ndarray (N, C)
        h_k per channel.
    dd : ndarray (C,)
        (dᵀd)_k per channel.
    count : int
        Measurements held out.
    """

    gram: NDArray[np.float64]
    rhs: NDArray[np.float64]
    dd: NDArray[np.float64]
    count: int

    def channels(self, which: slice) -> Fold:
        """This fold restricted to some of its channels (columns of ``rhs``)."""
        return Fold(self.gram, self.rhs[:, which], self.dd[which], self.count)

    def error(self, g: NDArray, channel: int) -> float:
        """e_k = gᵀG_k g − 2h_kᵀg + (dᵀd)_k for one channel's solution g (N,)."""
        g = np.asarray(g, dtype=np.float64).ravel()
        value = g @ (self.gram @ g) - 2.0 * self.rhs[:, channel] @ g + self.dd[channel]
        return float(max(value, 0.0))


def fold_of_column(cols: int, *, folds: int = FOLDS, bands: int = BANDS_PER_FOLD) -> NDArray:
    """The fold index of each wall column: band ⌊c · folds · bands / cols⌋ modulo ``folds``."""
    band = (np.arange(cols) * folds * bands) // cols
    return band % folds


def build_folds(
    system: NormalSystem,
    y: NDArray,
    data: Sequence[ChannelData],
    *,
    folds: int = FOLDS,
    bands: int = BANDS_PER_FOLD,
) -> list[Fold]:
    """The folds' held-out sums for the measurement ``y`` (rows, cols, C).

    B = P D_v Â is formed once in Â's precision (float32 from the kernels),
    as C − Q(QᵀC) with C = D_v Â and Q the background basis; each fold's
    rows give G_k by a rank update (:func:`~periscope.engine.inverse.normal.gram_matrix`).
    """
    rows, cols = system.wall_shape
    y = np.asarray(y, dtype=np.float64)
    nch = y.shape[2]
    a = system.transport
    if system.difference:
        c = VerticalDifference(system.wall_shape, system.smoothing).apply_rows(a)
        grid = (rows - 1, cols)
    else:
        c = np.array(a, copy=True)
        grid = (rows, cols)
    q = BackgroundProjector(grid).basis
    w = q.T.astype(c.dtype, copy=False) @ c
    c -= q.astype(c.dtype, copy=False) @ w  # B = P C
    d = background_model(
        y.reshape(-1, nch),
        system.wall_shape,
        difference=system.difference,
        smoothing=system.smoothing,
    )
    column = np.tile(fold_of_column(cols, folds=folds, bands=bands), grid[0])
    scales = np.array([dc.scale for dc in data])
    norm = system.sigma1 * scales  # d is normalized by σ₁ s_c, B by σ₁
    out = []
    for k in range(folds):
        held = column == k
        b_k = c[held]
        d_k = d[held] / norm[None, :]
        out.append(
            Fold(
                gram=gram_matrix(b_k) / system.sigma1**2,
                rhs=(b_k.T @ d_k.astype(b_k.dtype)).astype(np.float64) / system.sigma1,
                dd=(d_k**2).sum(axis=0),
                count=int(held.sum()),
            )
        )
    return out


def refill_folds(
    system: NormalSystem,
    folds: Sequence[Fold],
    y: NDArray,
    data: Sequence[ChannelData],
    *,
    bands: int = BANDS_PER_FOLD,
) -> list[Fold]:
    """``folds`` (:func:`build_folds`) with the sums of another measurement ``y``.

    G_k depends on Â alone and is kept; with m_k fold k's mask on the
    differenced grid, h_k = B_kᵀd_k = Âᵀ D_vᵀ P (m_k ⊙ d)/σ₁ takes one
    product with Âᵀ per fold (:func:`~periscope.engine.inverse.normal.back_project`),
    where forming B again would repeat the difference of Â and every G_k.
    """
    rows, cols = system.wall_shape
    y = np.asarray(y, dtype=np.float64)
    nch = y.shape[2]
    grid = (rows - 1, cols) if system.difference else (rows, cols)
    d = background_model(
        y.reshape(-1, nch),
        system.wall_shape,
        difference=system.difference,
        smoothing=system.smoothing,
    )
    d /= system.sigma1 * np.array([dc.scale for dc in data])[None, :]
    column = np.tile(fold_of_column(cols, folds=len(folds), bands=bands), grid[0])
    projector = BackgroundProjector(grid)
    out = []
    for k, fold in enumerate(folds):
        d_k = np.where((column == k)[:, None], d, 0.0)
        back = back_project(
            projector.apply_rows(d_k),
            system.wall_shape,
            difference=system.difference,
            dtype=system.transport.dtype,
            smoothing=system.smoothing,
        )
        rhs = (system.transport.T @ back).astype(np.float64) / system.sigma1
        out.append(Fold(fold.gram, rhs, (d_k**2).sum(axis=0), fold.count))
    return out


def cross_validation_errors(
    system: NormalSystem,
    folds: Sequence[Fold],
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    lams: Sequence[float],
    *,
    x0: NDArray | None = None,
    nonneg: bool = True,
    max_iter: int = 150,
) -> NDArray[np.float64]:
    """e_k(λ) per fold and channel (module docstring) for each λ of ``lams``.

    Each fold solves, in one batch, every channel at every λ, from ``x0``
    (N, C; default a uniform image of each channel's level). CV(λ) is the
    sum over the first axis.

    Returns
    -------
    ndarray, (folds, len(lams), C), normalized units
    """
    nch, nl = len(data), len(lams)
    if x0 is None:
        x0 = np.stack([np.full(system.n, system.uniform_level(d)) for d in data], axis=1)
    errors = np.zeros((len(folds), nl, nch))
    lam = np.tile(np.asarray(lams, dtype=np.float64), nch)
    for k, fold in enumerate(folds):
        gram = (system.gram - fold.gram).astype(np.float32)
        rhs = np.repeat(np.stack([d.rhs for d in data], axis=1) - fold.rhs, nl, axis=1)
        starts = np.repeat(x0, nl, axis=1)
        result = solve_tv_normal(
            gram,
            rhs,
            lam,
            shape,
            lipschitz=2.0,
            x0=starts,
            nonneg=nonneg,
            max_iter=max_iter,
            tol=1e-4,
            inner_iter=5,
        )
        images = result.images.reshape(system.n, nch * nl)
        for ch in range(nch):
            for i in range(nl):
                errors[k, i, ch] = fold.error(images[:, ch * nl + i], ch)
    return errors


@dataclass(frozen=True)
class ModelError:
    """What the held-out misfit says of the model error, per channel.

    With e_k the held-out error of fold k (m_k measurements) in the
    measurement's units squared, e*_k the same for a replica of the
    capture with noise alone (:func:`noise_replica`: the fit plus pixel
    noise of σ̂, so that e*_k holds the noise and the prediction's own
    variance), and v_n = 2σ̂² the noise's variance per differenced
    measurement (σ̂² without the difference, σ̂² Σ_j K_rj² averaged over the
    rows r of a difference K taken at a scale):

    .. math::

        \\chi^2_{\\rm held\\,out} = \\frac{\\sum_k e_k}{v_n \\sum_k m_k}, \\qquad
        \\hat\\tau^2 = \\max\\Big(\\frac1K \\sum_k \\frac{e_k - e^*_k}{m_k},\\; 0\\Big),

    τ̂² the variance per measurement that noise and estimation do not
    explain, with its standard error: the spread over the K folds and the
    uncertainty of σ̂² itself, in quadrature. It counts what a fit
    to the rest of the wall cannot predict; model error that the scene can
    absorb everywhere (a misfit in the range of Â) does not show in it, so
    τ̂² is what the data reveal of the model error, not all of it.

    Attributes
    ----------
    heldout_chi2, variance, variance_error, noise_variance : list of float
        Per channel; the last three in the measurement's units squared.
    """

    heldout_chi2: list[float]
    variance: list[float]
    variance_error: list[float]
    noise_variance: list[float]

    def to_dict(self) -> dict[str, list[float]]:
        """The fields as a JSON-ready dict."""
        return {
            "heldout_chi2": self.heldout_chi2,
            "variance": self.variance,
            "variance_error": self.variance_error,
            "noise_variance": self.noise_variance,
        }


def noise_replica(
    system: NormalSystem,
    images: NDArray,
    data: Sequence[ChannelData],
    sigma: NDArray,
    *,
    seed: int = 0,
) -> NDArray[np.float64]:
    """A capture with noise alone: Â(s_c ĝ_c) plus independent Gaussian pixel noise of σ̂_c.

    ``images`` (N, C) are normalized solutions ĝ_c; the result is a wall
    image (rows, cols, C) in the measurement's units.
    """
    rows, cols = system.wall_shape
    scales = np.array([d.scale for d in data])
    signal = np.asarray(system.transport, dtype=np.float64) @ (np.asarray(images) * scales)
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(signal.shape) * np.asarray(sigma, dtype=np.float64)[None, :]
    return (signal + noise).reshape(rows, cols, -1)


def estimate_model_error(
    fold_errors: NDArray,
    replica_errors: NDArray,
    folds: Sequence[Fold],
    data: Sequence[ChannelData],
    system: NormalSystem,
    sigma: NDArray,
) -> ModelError:
    """:class:`ModelError` from the folds' held-out errors at one λ per channel.

    ``fold_errors`` and ``replica_errors`` (K, C), normalized units: e_k of
    the capture and e*_k of its :func:`noise_replica`, each channel at its
    λ (:func:`cross_validation_errors`); ``sigma`` the pixel noise per
    channel in the measurement's units. The replica's noise is only as
    right as σ̂, so the standard error of σ̂² (:data:`NOISE_VARIANCE_ERROR`
    over √n, n the wall pixels less a border) is added in quadrature to the
    folds' spread.
    """
    per = (
        VerticalDifference(system.wall_shape, system.smoothing).noise_gain
        if system.difference
        else 1.0
    )
    counts = np.array([f.count for f in folds], dtype=np.float64)
    rows, cols = system.wall_shape
    relative = NOISE_VARIANCE_ERROR / np.sqrt(max((rows - 2) * (cols - 2), 1))
    chi2, tau2, tau2_err, noise = [], [], [], []
    for c, d in enumerate(data):
        unit = (system.sigma1 * d.scale) ** 2  # normalized → measurement units²
        held = np.asarray(fold_errors, dtype=np.float64)[:, c] * unit / counts
        baseline = np.asarray(replica_errors, dtype=np.float64)[:, c] * unit / counts
        v_n = per * float(sigma[c]) ** 2
        noise.append(v_n)
        mean = float(held @ counts / counts.sum())
        chi2.append(mean / v_n if v_n > 0 else float("inf"))
        excess = held - baseline
        tau2.append(float(max(excess.mean(), 0.0)))
        k = len(folds)
        spread = float(excess.std(ddof=1) / np.sqrt(k)) if k > 1 else 0.0
        spread = float(np.hypot(spread, v_n * relative))
        tau2_err.append(spread)
    return ModelError(chi2, tau2, tau2_err, noise)


def ascend_cross_validation(
    system: NormalSystem,
    folds: Sequence[Fold],
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    start: int,
    grid: NDArray,
    *,
    known: NDArray | None = None,
    x0: NDArray | None = None,
    nonneg: bool = True,
    reach_up: int = 2,
    band: int = 1,
) -> tuple[list[int], list[dict[int, float]]]:
    """Grid indices of λ per channel by CV, at or above ``start``: a shared ascent, then bands.

    From grid index ``start`` the shared λ moves to the lowest Σ_c CV_c
    among the current index and the ``reach_up`` above it, until the
    current one is lowest; each channel then takes its lowest CV_c within
    ``band`` steps of the shared index (never below ``start``). Only λ at or
    above ``start`` are evaluated: below the risk's choice CV is not used
    (:func:`~periscope.engine.inverse.reconstruct.cross_validate_lambda`).
    ``known`` (folds, C): the folds' errors at ``start``, if measured.

    Returns
    -------
    picks : grid index per channel
    errors : per channel, CV at each grid index evaluated
    """
    nch, nl = len(data), len(grid)
    errors: list[dict[int, float]] = [{} for _ in range(nch)]
    total: dict[int, float] = {}

    def record(i: int, per_fold: NDArray) -> None:
        cv = per_fold.sum(axis=0)
        for c in range(nch):
            errors[c][i] = float(cv[c])
        total[i] = float(cv.sum())

    if known is not None:
        record(int(start), np.asarray(known))
    current = int(start)
    while True:
        near = range(current - band, current + max(band, reach_up) + 1)
        todo = [i for i in near if start <= i < nl and i not in total]
        if todo:
            per_fold = cross_validation_errors(
                system, folds, data, shape, [float(grid[i]) for i in todo], x0=x0, nonneg=nonneg
            )
            for j, i in enumerate(todo):
                record(i, per_fold[:, j, :])
        ahead = [i for i in range(current, current + reach_up + 1) if i in total]
        best = min(ahead, key=total.__getitem__)
        if best == current:
            break
        current = best
    picks = []
    for c in range(nch):
        near_band = [i for i in range(current - band, current + band + 1) if i in errors[c]]
        picks.append(min(near_band, key=errors[c].__getitem__))
    return picks, errors


def select_lambda_by_cross_validation(
    system: NormalSystem,
    y: NDArray,
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    *,
    grid: Sequence[float],
    extension: Sequence[float] = (),
    nonneg: bool = True,
) -> tuple[list[float], NDArray, dict]:
    """λ per channel where the blocked cross-validation's held-out error is least.

    The rule of a difference taken at a scale (``system.smoothing`` > 0):
    CV(λ) of :mod:`~periscope.engine.inverse.cross_validation` on every λ of
    ``grid``, all channels and λ in one batch per fold, from a uniform
    image; where a channel's least CV lies on the smallest λ evaluated, the
    two next smaller λ of ``extension`` (the reconstruction's whole grid),
    until it does not or ``extension`` ends. The risk does not carry over:
    the smoothed difference leaves correlated noise, and its estimate ran
    to the grid's smallest λ.

    Returns
    -------
    lams : list of float, one per channel
    x0 : ndarray (N, C), the uniform images the folds started from
    info : dict
        ``lambda`` (the λ evaluated), ``error`` (CV per channel at each λ,
        normalized units), ``errors_at_picks`` (K, C) and ``folds`` (the
        capture's :class:`Fold`, for :func:`heldout_model_error`).
    """
    every = np.sort(np.asarray(extension, dtype=np.float64))
    folds = build_folds(system, y, data)
    x0 = np.stack([np.full(system.n, system.uniform_level(d)) for d in data], axis=1)
    evaluated: dict[float, NDArray] = {}  # λ → (K, C)

    def evaluate(lams: Sequence[float]) -> None:
        todo = [float(v) for v in lams if float(v) not in evaluated]
        if todo:
            errors = cross_validation_errors(system, folds, data, shape, todo, x0=x0, nonneg=nonneg)
            for i, lam in enumerate(todo):
                evaluated[lam] = errors[:, i, :]

    evaluate(sorted(float(v) for v in grid))
    while True:
        lams = np.array(sorted(evaluated))
        total = np.stack([evaluated[v].sum(axis=0) for v in lams])  # (λ, C)
        picks = [int(i) for i in np.argmin(total, axis=0)]
        # a pick on the lowest λ evaluated: extend two steps down the grid
        below = every[every < lams[0] * 0.999][-2:]
        if min(picks) > 0 or below.size == 0:
            break
        evaluate([float(v) for v in below])
    info = {
        "lambda": [float(v) for v in lams],
        "error": [[float(v) for v in total[:, c]] for c in range(len(data))],
        "errors_at_picks": np.stack(
            [evaluated[float(lams[i])][:, c] for c, i in enumerate(picks)], axis=1
        ),
        "folds": folds,
    }
    return [float(lams[i]) for i in picks], x0, info


def heldout_model_error(
    system: NormalSystem,
    y: NDArray,
    data: Sequence[ChannelData],
    folds: Sequence[Fold],
    shape: tuple[int, int],
    lams: Sequence[float],
    images: NDArray,
    errors: NDArray,
    *,
    nonneg: bool = True,
) -> dict:
    """:class:`~periscope.engine.inverse.cross_validation.ModelError` at each channel's λ.

    ``folds`` are the capture's, ``errors`` (K, C) its held-out errors at
    ``lams``; ``images`` (N, C) the normalized solutions, from which the
    noise-only replica is made (its folds by :func:`refill_folds`).
    """
    sigma = estimate_noise_sigma(y)
    replica = noise_replica(system, images, data, sigma)
    replica_data = [system.channel_at_scale(replica[:, :, c], d.scale) for c, d in enumerate(data)]
    replica_folds = refill_folds(system, folds, replica, replica_data)
    nch = len(data)
    per_lam = cross_validation_errors(
        system, replica_folds, replica_data, shape, list(lams), x0=images, nonneg=nonneg
    )
    at_picks = np.stack([per_lam[:, c, c] for c in range(nch)], axis=1)
    return estimate_model_error(errors, at_picks, replica_folds, data, system, sigma).to_dict()
