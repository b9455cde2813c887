"""The normal equations of the differenced data, shared by reconstruction, λ and the search.

With A the transport matrix (M, N), D_v the vertical difference of
equation 7 and P the projector that removes the plane a sloping room light
leaves after it, the solvers fit d = P D_v y with B = P D_v A. The normal
system holds G = BᵀB / σ₁(B)² (dimensionless, N × N) and, per channel,
h = Bᵀd / (σ₁ s_c), dᵀd and the brightness scale s_c, so that every λ and
every criterion sees the same, normalized problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import DTypeLike, NDArray
from periscope.engine.inverse.operators import BackgroundProjector, VerticalDifference


def background_model(
    a: NDArray, wall_shape: tuple[int, int], *, difference: bool, smoothing: float = 0.0
) -> NDArray:
    """P D_v applied to the columns of ``a`` (M, k): what the solver fits.

    With ``difference`` the vertical difference of equation 7 (taken at the
    scale ``smoothing``, σ in wall rows: :class:`VerticalDifference`)
    followed by the projector removing the plane it leaves of a smooth room
    light; without, only the projector removing a plane.
    """
    rows, cols = wall_shape
    if difference:
        # a new array: P may overwrite it
        a = VerticalDifference(wall_shape, smoothing).apply_rows(a)
        return BackgroundProjector((rows - 1, cols)).apply_rows(a, overwrite=True)
    return BackgroundProjector((rows, cols)).apply_rows(a)


def back_project(
    d: NDArray,
    wall_shape: tuple[int, int],
    *,
    difference: bool,
    dtype: DTypeLike = np.float32,
    smoothing: float = 0.0,
) -> NDArray:
    """D_vᵀ d (or d without ``difference``), (M, k) or (M,), for d = P d already projected.

    Then Bᵀd = Aᵀ(D_vᵀ d) for B = P D_v A: one product with A per
    right-hand side, without forming B. d is (M', k) or (M',) on the
    differenced grid; the result is in ``dtype``, A's precision (the
    kernels' float32 by default).
    """
    d = np.asarray(d, dtype=np.float64)
    if difference:
        op = VerticalDifference(wall_shape, smoothing)
        d = op.rmatvec(d) if d.ndim == 1 else op.rmatmat(d)
    return np.asarray(d, dtype=dtype)


def background_gram(
    a: NDArray, wall_shape: tuple[int, int], *, difference: bool, smoothing: float = 0.0
) -> NDArray:
    """BᵀB for B = P D_v A (as :func:`background_model`), without forming B.

    P = I − QQᵀ is an orthogonal projector, so with C = D_v A

    .. math::

        B^T B = C^T P C = C^T C - (Q^T C)^T (Q^T C),

    a rank-3 correction of CᵀC (:func:`gram_matrix`) by the 3 × N
    coefficients of C's columns on the background basis Q. That saves
    forming P C, a pass that reads C twice and writes a matrix of its size
    (a seventh of BᵀB's cost at 63 × 63 wall pixels); the entries agree
    with a float64 product to 1e-6 of the largest, as the direct ssyrk of B
    does. Without ``difference`` B = P A is formed (A's positive columns lie
    largely in the plane, and the subtraction would lose a digit). The
    right-hand sides need no B either (:func:`back_project`).

    Returns
    -------
    ndarray, (N, N), float64
    """
    a = np.asarray(a)
    if not difference:
        # A's columns lie largely in the plane P removes (they are all
        # positive): CᵀC − WᵀW would cancel ten-fold, so form P A instead
        return gram_matrix(background_model(a, wall_shape, difference=False))
    c = VerticalDifference(wall_shape, smoothing).apply_rows(a)
    q = BackgroundProjector((int(wall_shape[0]) - 1, int(wall_shape[1]))).basis
    # coefficients in C's precision (a float64 copy of C would cost more
    # than the product), the correction itself in float64
    w = (q.T.astype(c.dtype, copy=False) @ c).astype(np.float64)
    gram = gram_matrix(c)
    gram -= w.T @ w
    return gram


@dataclass(frozen=True)
class NormalSystem:
    """The normalized normal equations of Â, shared by the colour channels.

    ``gram`` = BᵀB with B = P D_vÂ/σ₁ (or PÂ/σ₁ without differencing), D_v
    taken at the scale ``smoothing`` (σ in wall rows,
    :class:`~periscope.engine.inverse.operators.VerticalDifference`); its
    eigendecomposition gives the exact least-squares residual.
    """

    transport: NDArray  # Â (M, N), float32 as the kernels give it, or float64
    wall_shape: tuple[int, int]
    difference: bool
    gram: NDArray[np.float64]
    sigma1: float
    eigvals: NDArray[np.float64]
    eigvecs: NDArray[np.float64]
    mean_column_sum: float
    smoothing: float = 0.0

    @classmethod
    def build(
        cls,
        a: NDArray,
        wall_shape: tuple[int, int],
        *,
        difference: bool = True,
        spectrum: bool = True,
        top: NDArray | None = None,
        smoothing: float = 0.0,
    ) -> NormalSystem:
        """Form BᵀB from Â (M, N) measured on ``wall_shape``.

        B = P D_v Â / σ₁, P the :class:`BackgroundProjector` of the
        differenced grid (the background the difference leaves, a plane).
        With ``spectrum=False`` the eigendecomposition (O(N³)) is skipped: σ₁
        comes from power iteration and :meth:`least_squares` is unavailable
        (what a search that only runs the TV solver needs); ``top`` (N,),
        the top eigenvector of a nearby system's BᵀB, then starts that
        power iteration and is updated in place (a search's successive
        positions are millimetres apart). A float32 Â
        (the kernels' output) stays in single precision, BᵀB formed by
        ssyrk (:func:`background_gram`); the normal system itself is float64.
        """
        a = np.asarray(a)
        if a.dtype != np.float32:
            a = a.astype(np.float64)
        gram = background_gram(a, wall_shape, difference=difference, smoothing=smoothing)
        if spectrum:
            w, v = np.linalg.eigh(gram)
        else:
            s2 = largest_eigenvalue(gram, start=top, rtol=0.0 if top is None else 1e-9)
            w, v = np.array([s2]), np.empty((gram.shape[0], 0))
        sigma1 = float(np.sqrt(max(w[-1], 1e-300)))
        return cls(
            a,
            (int(wall_shape[0]), int(wall_shape[1])),
            difference,
            gram / sigma1**2,
            sigma1,
            w / sigma1**2,
            v,
            float(a.sum(axis=1, dtype=np.float64).mean()),
            float(smoothing) if difference else 0.0,
        )

    @cached_property
    def gram32(self) -> NDArray[np.float32]:
        """``gram`` in single precision, what the TV solver multiplies by.

        G·X is the solver's whole cost per iteration and is bound by memory
        bandwidth (G is 4.4 MB in float32 for 1,044 patches, 8.7 MB in
        float64); in single precision the automatic reconstruction took
        2.6 s instead of 3.25 s (eight full-size captures, same λ everywhere,
        PSNR within 0.002 dB). Residuals and the least-squares start stay in
        float64.
        """
        return self.gram.astype(np.float32)

    @property
    def m(self) -> int:
        """Number of (differenced) measurements."""
        rows, cols = self.wall_shape
        return (rows - 1) * cols if self.difference else rows * cols

    @property
    def n(self) -> int:
        """Number of scene pixels."""
        return int(self.gram.shape[0])

    def channel(self, y: NDArray) -> ChannelData:
        """Normalized right-hand side of one channel's measurement image."""
        yv = np.asarray(y, dtype=np.float64).ravel()
        scale = yv.mean() / self.mean_column_sum if self.mean_column_sum > 0 else 1.0
        return self.channel_at_scale(yv, float(max(scale, 1e-30)))

    def channel_at_scale(self, y: NDArray, scale: float) -> ChannelData:
        """As :meth:`channel`, with the brightness scale s_c given.

        A perturbation of a channel's image (a noise probe) is normalized
        with that channel's scale, so that its right-hand side adds to the
        channel's own: h(y + n) = h(y) + h(n).
        """
        yv = np.asarray(y, dtype=np.float64).ravel()
        d = background_model(
            yv[:, None], self.wall_shape, difference=self.difference, smoothing=self.smoothing
        )[:, 0]
        norm = self.sigma1 * scale
        # Bᵀd = Âᵀ D_vᵀ P d and P d = d, so B itself is not needed here
        back = back_project(
            d,
            self.wall_shape,
            difference=self.difference,
            dtype=self.transport.dtype,
            smoothing=self.smoothing,
        )
        rhs = (self.transport.T @ back).astype(np.float64)
        return ChannelData(rhs / (self.sigma1 * norm), float(d @ d) / norm**2, scale)

    def uniform_level(self, data: ChannelData) -> float:
        """c ≥ 0 of the uniform image g = c·1 fitting one channel best: 1ᵀh / 1ᵀG1.

        What the λ searches start from when no nearer solution is known.
        """
        return max(float(data.rhs.sum() / self.gram.sum()), 0.0)

    def residual(self, g: NDArray, data: ChannelData) -> float:
        """‖B g − d‖² = gᵀGg − 2hᵀg + dᵀd for one channel."""
        g = g.ravel()
        return float(max(g @ (self.gram @ g) - 2.0 * data.rhs @ g + data.dd, 0.0))

    def least_squares(self, data: ChannelData, *, rcond: float = 1e-10) -> tuple[NDArray, float]:
        """The unregularized least-squares solution (pseudo-inverse) and its residual."""
        if self.eigvecs.shape[1] == 0:
            raise ValueError("least_squares needs a NormalSystem built with spectrum=True")
        keep = self.eigvals > rcond * self.eigvals[-1]
        coef = self.eigvecs[:, keep].T @ data.rhs
        g = self.eigvecs[:, keep] @ (coef / self.eigvals[keep])
        return g, float(max(data.dd - np.sum(coef**2 / self.eigvals[keep]), 0.0))


def gram_matrix(b: NDArray) -> NDArray[np.float64]:
    """BᵀB by a symmetric rank-k update (half the work of a general product).

    A float32 ``b`` (the kernels' output precision) is multiplied in single
    precision (ssyrk, twice the rate of dsyrk) and the result returned in
    float64: the relative error of an entry is about √M·2⁻²⁴ (< 1e-5 for
    M ≤ 16,000 wall pixels), far below the noise and the model error. A
    C-ordered ``b`` is passed to BLAS as its Fortran-ordered transpose (no
    copy), and the upper triangle BLAS fills is mirrored in one pass.
    """
    import scipy.linalg.blas

    b = np.asarray(b)
    single = b.dtype == np.float32
    syrk = scipy.linalg.blas.ssyrk if single else scipy.linalg.blas.dsyrk
    if not single:
        b = b.astype(np.float64, copy=False)
    if b.flags.c_contiguous:
        upper = syrk(1.0, b.T, trans=0)  # (bᵀ)(bᵀ)ᵀ, bᵀ Fortran-ordered
    else:
        upper = syrk(1.0, np.asfortranarray(b), trans=1)
    # syrk writes the upper triangle into a zero-initialized output
    gram = (upper + upper.T).astype(np.float64)
    np.fill_diagonal(gram, np.diagonal(upper))
    return gram


def largest_eigenvalue(
    gram: NDArray,
    iterations: int = 30,
    *,
    start: NDArray | None = None,
    rtol: float = 0.0,
) -> float:
    """λ_max of a symmetric positive semi-definite matrix by power iteration.

    A few digits are enough where only the scale of a regularization
    depends on it; a full eigensolver costs O(N³), an iteration O(N²).
    ``start`` (N,) is the starting vector (default: the row sums), updated
    in place with the last iterate, so a sequence of nearby matrices can be
    warm-started; the iteration stops early once the estimate changes by
    less than ``rtol`` relatively.
    """
    v = np.asarray(gram).sum(axis=1) if start is None else np.array(start, dtype=np.float64)
    lam = 0.0
    for _ in range(iterations):
        norm = float(np.linalg.norm(v))
        if norm == 0.0:
            return 1e-300
        v = gram @ (v / norm)
        previous, lam = lam, norm
        if rtol > 0 and abs(lam - previous) <= rtol * lam:
            break
    if start is not None:
        start[...] = v / max(float(np.linalg.norm(v)), 1e-300)
    return max(float(np.linalg.norm(v)), lam, 1e-300)


@dataclass(frozen=True)
class ChannelData:
    """One channel's normalized data: h = Bᵀd, dᵀd and the brightness scale s_c."""

    rhs: NDArray[np.float64]
    dd: float
    scale: float
