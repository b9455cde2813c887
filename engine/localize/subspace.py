"""Stage 1: the subspace score of the paper's equation 2 (the supplement's Algorithm 1).

For a candidate anchor p, with B(p) = P D_v A(p) and d = P D_v y (the
vertical difference removes room light constant along columns, equation 7;
P removes the plane it leaves of a light sloping in z),

.. math::

    S(p) = \\lVert U_K(p)^T d \\rVert^2 / \\lVert d \\rVert^2,

U_K the left singular vectors of B(p) whose singular values exceed κ·σ₁
(K ≤ ``max_rank``). The top singular triplets come from the eigenvectors of
BᵀB (N × N, only the top K + 1 computed), never a full SVD:
U_Kᵀd = Σ_K^{-1} V_Kᵀ Bᵀd. The search follows the published schedule: a
coarse joint grid over the setup's ``[search]`` box, then rounds of
coordinate-wise refinement over shrinking spans with κ falling; each colour
channel is searched separately and the estimates combined. It runs on
reduced grids: it only has to land in the residual's valley, which stage 2
follows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.inverse.normal import background_gram
from periscope.engine.localize.search import (
    AXES,
    ProgressFn,
    axis_candidates,
    block_resize,
    is_valid,
    projected_data,
    stage_setup,
)
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel


@dataclass(frozen=True)
class SubspaceConfig:
    """Knobs of stage 1 (defaults: the published schedule, made cheaper).

    Attributes
    ----------
    coarse_points : (nx, ny, nz)
        Joint grid over the search box (published: 5 × 5 × 5).
    coarse_kappa : float
        κ of the coarse grid (published 0.75).
    refine_spans, refine_kappas : tuples of float
        Half-widths (m) and κ of each coordinate-wise round (published
        ± 0.1, ± 0.05, ± 0.025 m with κ falling from 0.5 to 0.05).
    refine_points : int
        Points per axis and round (published 30; 11 suffice to land in the
        valley that stage 2 follows).
    axis_order : str
        Order of the coordinate-wise updates (published "xzy").
    max_rank : int
        Cap on K (published 10).
    wall_shape, scene_shape, subsamples :
        The stage's grids, each capped at the setup's (``None`` keeps the
        setup's). The wall is area-resampled to ``wall_shape``.
    combine : {"mean", "median"}
        How the per-channel estimates are combined (published: mean).
    """

    coarse_points: tuple[int, int, int] = (5, 5, 5)
    coarse_kappa: float = 0.75
    refine_spans: tuple[float, ...] = (0.1, 0.05, 0.025)
    refine_kappas: tuple[float, ...] = (0.5, 0.2, 0.05)
    refine_points: int = 11
    axis_order: str = "xzy"
    max_rank: int = 10
    wall_shape: tuple[int, int] | None = (42, 42)
    scene_shape: tuple[int, int] | None = (15, 18)
    subsamples: int | None = 2
    combine: str = "mean"


@dataclass(frozen=True)
class SubspaceResult:
    """What stage 1 found: per-channel and combined anchors, its landscape, its cost."""

    per_channel: NDArray[np.float64]
    position: NDArray[np.float64]
    landscape: dict
    evaluations: int


def search_subspace(
    setup: Setup,
    y: NDArray,
    *,
    config: SubspaceConfig,
    difference: bool = True,
    progress: ProgressFn | None = None,
) -> SubspaceResult:
    """Maximize S(p) per channel: the coarse grid, then the coordinate rounds.

    Parameters
    ----------
    setup : Setup
        The full setup; its ``[search]`` box bounds the anchor.
    y : ndarray, (rows, cols, C)
        The measurement (area-resized to the stage's wall grid).
    config : SubspaceConfig
    difference : bool
        Apply the vertical difference (equation 7).
    progress : callable, optional
        ``progress(stage, fraction)`` with stage "coarse" and "refine".

    Returns
    -------
    SubspaceResult
        ``landscape`` holds ``coarse`` (grid axes and scores per channel)
        and ``rounds`` (the score along each refined axis).
    """
    box = (setup.search.x, setup.search.y, setup.search.z)
    stage = stage_setup(setup, config.wall_shape, config.scene_shape, config.subsamples)
    scorer = SubspaceScorer(stage, y, config.max_rank, difference)
    nch = y.shape[2]
    report = progress or (lambda stage_name, fraction: None)

    # coarse joint grid
    axes = [np.linspace(lo, hi, n) for (lo, hi), n in zip(box, config.coarse_points, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    report("coarse", 0.0)
    coarse = scorer.scores(grid, config.coarse_kappa)
    if not np.isfinite(coarse).any():
        raise InputError("no position in the [search] box keeps the occluder between the planes")
    report("coarse", 1.0)
    landscape: dict = {
        "coarse": {
            "x": axes[0].tolist(),
            "y": axes[1].tolist(),
            "z": axes[2].tolist(),
            "scores": coarse.T.reshape(nch, *config.coarse_points).tolist(),
        },
        "rounds": [],
    }

    # coordinate-wise refinement per channel
    per_channel = []
    total = nch * len(config.refine_spans) * len(config.axis_order)
    step = 0
    for c in range(nch):
        current = grid[int(np.argmax(coarse[:, c]))].copy()
        for r, (span, kappa) in enumerate(
            zip(config.refine_spans, config.refine_kappas, strict=True)
        ):
            for axis_name in config.axis_order:
                axis = AXES[axis_name]
                cands = axis_candidates(current, axis, span, config.refine_points, box)
                sc = scorer.scores(cands, kappa)[:, c]
                if np.isfinite(sc).any():
                    current = cands[int(np.argmax(sc))].copy()
                landscape["rounds"].append(
                    {
                        "channel": c,
                        "round": r,
                        "axis": axis_name,
                        "values": cands[:, axis].tolist(),
                        "scores": np.where(np.isfinite(sc), sc, np.nan).tolist(),
                    }
                )
                step += 1
                report("refine", step / total)
        per_channel.append(current)
    pc = np.array(per_channel)
    combined = np.median(pc, axis=0) if config.combine == "median" else pc.mean(axis=0)
    return SubspaceResult(pc, combined, landscape, scorer.evaluations)


class SubspaceScorer:
    """Evaluates the subspace score of equation 2 for batches of candidates."""

    def __init__(self, setup: Setup, y: NDArray, max_rank: int, difference: bool) -> None:
        self.setup = setup
        self.model = TransportModel(setup)
        self.max_rank = max_rank
        yr = block_resize(y, setup.wall.shape).reshape(-1, y.shape[2])
        self.difference = difference
        self.d_norm2, self.back = projected_data(yr, setup.wall.shape, self.difference)
        self.evaluations = 0

    def scores(self, positions: NDArray, kappa: float) -> NDArray[np.float64]:
        """Scores (C, channels) of anchor positions (C, 3); −inf where invalid."""
        out = np.full((len(positions), self.back.shape[1]), -np.inf)
        ok = [i for i, p in enumerate(positions) if is_valid(self.setup, p)]
        for i, a in zip(ok, self.model.iter_matrices(positions[ok]), strict=True):
            out[i] = self._score(a, kappa)
        self.evaluations += len(ok)
        return out

    def _score(self, a: NDArray, kappa: float) -> NDArray:
        gram = background_gram(a, self.setup.wall.shape, difference=self.difference)
        n = gram.shape[0]
        k = min(self.max_rank, n)
        w, v = top_eigenpairs(gram, k)
        sv = np.sqrt(np.maximum(w, 0.0))
        keep = sv >= kappa * sv[0]
        bd = (a.T @ self.back).astype(np.float64)  # Bᵀd = Aᵀ D_vᵀ d (d = P d)
        proj = v[:, keep].T @ bd / sv[keep, None]  # U_Kᵀ d, (K, channels)
        return (proj**2).sum(axis=0) / self.d_norm2


def top_eigenpairs(gram: NDArray, k: int) -> tuple[NDArray, NDArray]:
    """The k largest eigenvalues (descending) and eigenvectors of a symmetric PSD matrix.

    Lanczos (ARPACK through :func:`scipy.sparse.linalg.eigsh`, started from
    the row sums, so the result does not depend on a random draw) where k is
    small against N: on the search's 270 × 270 Gram matrices it costs a
    third of LAPACK's subset solver (1.0 against 3.5 ms, eigenvalues and
    vectors equal to 1e-15), which has to tridiagonalize the whole matrix.
    LAPACK otherwise.
    """
    n = gram.shape[0]
    if n > 3 * k + 10:
        w, v = scipy.sparse.linalg.eigsh(gram, k=k, which="LA", tol=1e-10, v0=gram.sum(axis=1))
    else:
        w, v = scipy.linalg.eigh(gram, subset_by_index=[n - k, n - 1])
    order = np.argsort(w)[::-1]
    return w[order], v[:, order]
