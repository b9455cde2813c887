"""λ by the reconstruction's risk in the scene domain: a weighted Stein estimate.

What a λ should minimize is the error of the image, ‖ĝ_λ − g‖², not the
fit to the data. For Gaussian noise n of covariance Σ on the normalized data
d = Bg + n (``reconstruct`` module), h = Bᵀd and G = BᵀB, the risk in the
metric W = G(G + μI)⁻¹ has an unbiased estimate from the data alone
(Stein 1981; the generalized SURE of Eldar, IEEE TSP 57:471, 2009, which is
the case μ = 0):

.. math::

    \\hat R(\\lambda) = \\hat g^T W \\hat g - 2\\,\\hat g^T t
    + 2\\,\\mathrm{tr}\\big(\\Sigma B (G + \\mu I)^{-1} J\\big),
    \\qquad t = (G + \\mu I)^{-1} h,\\quad J = \\partial \\hat g / \\partial d,

with E R̂ = E‖ĝ − g‖²_W − ‖g‖²_W (the last term does not depend on λ): t is
the Tikhonov solution, whose mean is W g, and Stein's lemma turns the
correlation of ĝ with the noise into the trace. The trace is estimated by
Monte Carlo (Ramani, Blu & Unser, IEEE TIP 17:1540, 2008) with K probes
b_k ~ N(0, Σ), pixel noise of the measurement's own level (Immerkær's
estimator, :mod:`periscope.engine.inverse.noise`) passed through P D_v like the
data, u_k = Bᵀb_k:

.. math::

    \\mathrm{tr}(\\dots) \\approx \\frac1K \\sum_k u_k^T (G + \\mu I)^{-1}
    \\big(\\hat g(h + u_k) - \\hat g(h)\\big),

each perturbed problem solved in the same batch and from the same start as
the unperturbed one, so the difference is the solver's response to that
noise alone.

μ, the weighting. In the eigenbasis of G (eigenvalues w_i) W weights
direction i by w_i/(w_i + μ); with μ = σ̂², the noise variance per normalized
measurement (R_LS/(M − N), as the discrepancy rule measures it), that is
the Wiener gain of a direction whose signal has unit variance — the
normalization makes g = 1 for a uniform scene of the channel's mean
brightness. Directions whose signal-to-noise ratio is below one, where the
data cannot tell the error of any estimate, then count little. Unweighted
(μ = 0) the estimate is dominated by noise amplified in those directions
and, measured on eight full-size finer-model captures at the true position,
picked λ of 10⁻⁶–10⁻⁴ (the noisiest images) in five of the 24 channels.

The search. R̂ is evaluated on the grid of λ starting from the
discrepancy principle's choice and descending: at each step it moves to the
lowest R̂ among the current λ, one grid step below it and two above it
(:func:`descent_step`), and stops where none of those is lower. Below the
discrepancy λ R̂ has a plateau where ĝ is barely regularized; its
Monte-Carlo noise can put a spurious global minimum there (two of eight
captures with K = 2), and a dim channel's R̂ can be as flat there as at the
best λ (W discounts the directions where such a λ amplifies noise:
mushroom at 1e5, blue, within 1 of its minimum from 10⁻⁵ to 2·10⁻²), so
the descent goes down one step at a time, only while R̂ falls. Upwards it
looks two steps ahead, over bumps of the estimate near the start: with a
one-step window on both sides, blobs at 1e5 reconstructed 1.8 mm from the
true position had a green R̂ higher at the discrepancy λ (3.2·10⁻³) than
at both neighbours, descended to 5.6·10⁻⁴ and gave 10.6 dB, where R̂'s
minimum (5.6·10⁻²) gives 25.3 dB. A two-step window on both sides fell
into the plateau instead (mushroom at 1e5, seed 2: blue 10⁻³, 12.1 dB
against 16.8).

One λ for the colour image, then a band per channel. The descent runs on
Σ_c R̂_c(λ), the three channels at one shared λ (each channel normalized
to its own mean brightness, so the sum is the risk of the normalized
colour image), from the geometric mean of the channels' discrepancy λ;
where it ends each channel takes the λ of its lowest R̂_c within one grid
step (a factor 10^±0.25) of the shared one (:func:`channel_picks`).
Descending each channel on its own R̂_c lets a bias of that channel's
estimate carry it far: where the model cannot fit the data, h = Bᵀd holds
the mismatch's back-projection and a smaller λ follows it. On rocket at
1e5 (a finer-model capture at the true position) the red R̂ was lowest at
1.8·10⁻³, with 4 probes or 16, where the true weighted risk (from the
known scene) is lowest at 1–1.8·10⁻² and 2.2 times as high at 1.8·10⁻³:
2.2 dB below a λ sweep, 4.6 dB with noise seed 2. Three channels give
three estimates of the shared λ's risk whose errors partly cancel, and
the band keeps a channel's own preference where its signal-to-noise
differs (bars at 1e5: one λ for all channels 0.9–1.0 dB below the sweep,
with the band 0.1–0.2 dB above it). Measured at the true position on 64
full-size finer-model captures (eight scenes, four drawn and four
photographs, 1e5 and 1e6 photo-electrons, noise seeds 0–3) against a
sweep of 15 λ shared by the channels: within 1 dB on all 64 (mean gap
0.13 dB, worst 0.88), against 59 of 64 for the per-channel descent
(worst 4.6 dB, rocket 1e5) and 63 for a band of two steps; the shared λ
alone was within 1 dB on all 64 but 0.9–1.0 dB below on bars 1e5.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from periscope.engine.inverse.noise import estimate_noise_sigma
from periscope.engine.inverse.tv import solve_tv_normal

if TYPE_CHECKING:
    from periscope.engine.inverse.normal import ChannelData, NormalSystem

#: Noise probes of the risk estimate (K).
RISK_PROBES = 4

#: Grid steps a channel's λ may move from the shared λ of the colour image.
CHANNEL_BAND = 1


def noise_probes(
    system: NormalSystem,
    y: NDArray,
    data: Sequence[ChannelData],
    *,
    count: int = RISK_PROBES,
    seed: int = 0,
    sigma: Sequence[float] | None = None,
) -> list[NDArray[np.float64]]:
    """K right-hand sides u_k = Bᵀb_k of pixel noise at the measurement's level.

    b_k = P D_v n_k / (σ₁ s_c), n_k independent Gaussian pixel noise of the
    standard deviation :func:`estimate_noise_sigma` finds in each channel
    of ``y`` (rows, cols, C), or of ``sigma`` (one per channel, the image's
    units) where the noise level is known. Returns K arrays (N, C).
    """
    y = np.asarray(y, dtype=np.float64)
    level = estimate_noise_sigma(y) if sigma is None else np.asarray(sigma, dtype=np.float64)
    rng = np.random.default_rng(seed)
    probes = []
    for _ in range(int(count)):
        z = rng.standard_normal(y.shape)
        probes.append(
            np.stack(
                [
                    system.channel_at_scale(level[c] * z[:, :, c], d.scale).rhs
                    for c, d in enumerate(data)
                ],
                axis=1,
            )
        )
    return probes


def weighted_risk(
    system: NormalSystem,
    h: NDArray,
    g: NDArray,
    perturbed: Sequence[NDArray],
    probes: Sequence[NDArray],
    mu: float,
) -> float:
    """R̂ of the module docstring for one channel (up to a constant).

    Parameters
    ----------
    system : NormalSystem
        With its spectrum (eigenvectors of G).
    h : ndarray (N,)
        Bᵀd.
    g : ndarray (N,)
        ĝ(h).
    perturbed : K arrays (N,)
        ĝ(h + u_k), solved from the same start as ``g``.
    probes : K arrays (N,)
        u_k.
    mu : float
        The weighting μ (normalized units).
    """
    v = system.eigvecs
    return _risk_in_eigenbasis(
        system.eigvals,
        mu,
        v.T @ h,
        v.T @ g,
        [v.T @ gk for gk in perturbed],
        [v.T @ u for u in probes],
    )


def _risk_in_eigenbasis(
    w: NDArray,
    mu: float,
    hc: NDArray,
    gc: NDArray,
    perturbed: Sequence[NDArray],
    probes: Sequence[NDArray],
) -> float:
    """:func:`weighted_risk` from coefficients on G's eigenvectors (eigenvalues ``w``)."""
    inv = 1.0 / (np.maximum(w, 0.0) + mu)
    value = float(gc @ (w * inv * gc) - 2.0 * gc @ (inv * hc))
    trace = 0.0
    for gk, u in zip(perturbed, probes, strict=True):
        trace += float((inv * u) @ (gk - gc))
    return value + 2.0 * trace / max(len(probes), 1)


def descend_risk(
    system: NormalSystem,
    data: Sequence[ChannelData],
    shape: tuple[int, int],
    start: int,
    grid: NDArray,
    probes: Sequence[NDArray],
    mu: Sequence[float],
    *,
    x0: NDArray | None = None,
    nonneg: bool = True,
    max_iter: int = 150,
    reach_up: int = 2,
    band: int = CHANNEL_BAND,
) -> tuple[list[int], list[NDArray], list[dict[int, float]]]:
    """Grid indices of λ per channel: a shared descent, then each channel's band.

    The descent (:func:`descent_step`, from grid index ``start``) runs on
    the colour image's risk, the sum over channels of R̂_c at one shared λ.
    Where it ends, at index j, each channel takes the λ of lowest R̂_c
    among j − ``band`` … j + ``band`` (:func:`channel_picks`; each round
    evaluates the band about the current index with the window).

    Each round solves, in one batch, the unperturbed and the K perturbed
    problems of every channel at each λ still to evaluate (first the start,
    one step below and ``reach_up`` above it, then what the move adds to
    the window), all of a channel from the same start ``x0[:, c]`` (N, C;
    default a uniform image). ``max_iter`` FISTA iterations at most per
    round: 150 left the eight full-size captures of seed 0 where 300 did
    (PSNR to 0.01 dB) for 31 % less time; 100 cost letters 1e6 2.2 dB.

    Returns
    -------
    picks : grid index per channel
    images : ĝ (N,) at each pick
    risks : per channel, R̂ at each grid index evaluated
    """
    nc, nl = len(data), len(grid)
    risks: list[dict[int, float]] = [{} for _ in range(nc)]
    solved: list[dict[int, NDArray]] = [{} for _ in range(nc)]
    total: dict[int, float] = {}

    def pending(window: list[int]) -> list[int]:
        """The descent's window and the band about ``current``, less what is evaluated."""
        return sorted(set(window) | {i for i in _span(current, nl, band, band) if i not in total})

    current, window = descent_step(total, int(start), nl, reach_up=reach_up)
    todo = pending(window)
    if x0 is None:
        x0 = np.stack([np.full(system.n, system.uniform_level(d)) for d in data], axis=1)
    copies = 1 + len(probes)
    # h and the probes on G's eigenvectors, once per channel (not per λ)
    v = system.eigvecs
    h_coef = [v.T @ d.rhs for d in data]
    probe_coef = [[v.T @ u[:, c] for u in probes] for c in range(nc)]
    while todo:
        jobs = [(c, i) for c in range(nc) for i in todo]
        rhs = np.empty((system.n, copies * len(jobs)))
        lam = np.empty(copies * len(jobs))
        starts = np.empty_like(rhs)
        for j, (c, i) in enumerate(jobs):
            for k in range(copies):
                col = k * len(jobs) + j
                rhs[:, col] = data[c].rhs + (probes[k - 1][:, c] if k else 0.0)
                lam[col] = grid[i]
                starts[:, col] = x0[:, c]
        result = solve_tv_normal(
            system.gram32,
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
        images = result.images.reshape(system.n, copies * len(jobs))
        coef = v.T @ images  # every solution of the batch in one product
        for j, (c, i) in enumerate(jobs):
            perturbed = [coef[:, k * len(jobs) + j] for k in range(1, copies)]
            risks[c][i] = _risk_in_eigenbasis(
                system.eigvals, mu[c], h_coef[c], coef[:, j], perturbed, probe_coef[c]
            )
            solved[c][i] = images[:, j]
        for i in todo:
            total[i] = sum(risks[c][i] for c in range(nc))
        current, window = descent_step(total, current, nl, reach_up=reach_up)
        todo = pending(window)
    picks = channel_picks(risks, current, band=band)
    return picks, [solved[c][picks[c]] for c in range(nc)], risks


def channel_picks(risks: Sequence[dict[int, float]], shared: int, *, band: int) -> list[int]:
    """Per channel, the grid index of lowest R̂ within ``band`` steps of ``shared``.

    ``risks``: per channel, grid index → R̂ (indices not evaluated are
    skipped; ``shared`` itself must be evaluated).
    """
    picks = []
    for r in risks:
        near = [i for i in range(shared - band, shared + band + 1) if i in r]
        picks.append(min(near, key=r.__getitem__))
    return picks


def _span(i: int, n: int, below: int, above: int) -> list[int]:
    """Indices of a grid of ``n`` from ``below`` steps under ``i`` to ``above`` steps over it."""
    return [j for j in range(i - below, i + above + 1) if 0 <= j < n]


def _window(i: int, n: int, reach_up: int) -> list[int]:
    """Grid indices a descent at ``i`` compares: one step down, ``reach_up`` steps up."""
    return _span(i, n, 1, reach_up)


def descent_step(
    risks: dict[int, float], current: int, n: int, *, reach_up: int = 2
) -> tuple[int, list[int]]:
    """One move of the λ descent over a grid of ``n`` values.

    Moves to the lowest R̂ evaluated (``risks``: grid index → R̂) among
    ``current``, its lower neighbour and the ``reach_up`` indices above it,
    and returns that index with the indices of its own window still to
    evaluate; an empty list means ``current`` is the descent's end. With
    nothing of that window evaluated yet (the start) it stays and returns
    the whole window.
    """
    near = [j for j in _window(current, n, reach_up) if j in risks]
    if not near:
        return current, _window(current, n, reach_up)
    best = min(near, key=lambda j: risks[j])
    return best, [j for j in _window(best, n, reach_up) if j not in risks]
