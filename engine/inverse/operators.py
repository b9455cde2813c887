"""Linear operators of the forward model, each with an adjoint and a dot test.

Modelled on PyLops: every operator is a :class:`scipy.sparse.linalg.LinearOperator`
implementing ``_matvec`` (forward) and ``_rmatvec`` (adjoint), so that solvers
see only operators, and :func:`dottest` checks ⟨Op x, y⟩ = ⟨x, Opᴴ y⟩ for
each of them.

* :class:`MatrixOperator` — the light-transport matrix A (M × N), dense.
* :class:`VerticalDifference` — D_v, the paper's background cancellation
  (equation 7): (D_v y)[r, c] = y[r + 1, c] − y[r, c] on the measurement
  image, shape ((rows − 1)·cols) × (rows·cols); optionally taken at a scale,
  D_v G_σ, G_σ a Gaussian of σ wall rows down each column.
* :class:`BackgroundProjector` — P = I − QQᵀ, removing a smooth background
  that survives the vertical difference (a room light sloping in z).
* :class:`Gradient2D` — forward differences of a scene image with Neumann
  boundaries (the discrete gradient of isotropic TV), shape (2·N) × N.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.linalg import LinearOperator


class MatrixOperator(LinearOperator):
    """A dense matrix as an operator: x ↦ A x, y ↦ Aᵀ y."""

    def __init__(self, matrix: NDArray) -> None:
        self.matrix = np.asarray(matrix)
        super().__init__(dtype=np.float64, shape=self.matrix.shape)

    def _matvec(self, x: NDArray) -> NDArray:
        return self.matrix @ x

    def _rmatvec(self, y: NDArray) -> NDArray:
        return self.matrix.T @ y


class VerticalDifference(LinearOperator):
    """Differences of vertically neighbouring measurement rows (equation 7).

    (D_v y)[r, c] = y[r + 1, c] − y[r, c]; with ``smoothing`` σ > 0 the
    difference is taken at that scale, K = D_v G_σ, G_σ the Gaussian of
    standard deviation σ (wall rows) down each column, truncated at 4σ and
    normalized, the column continued past its ends by point reflection
    (y[−j] = 2y[0] − y[j]), so that G_σ keeps constants and straight lines.
    K still cancels any background constant along a column (K 1 = 0) and
    leaves of a straight line in z a constant, as D_v does. A derivative of
    Gaussian rather than of neighbours: D_v weights vertical frequency f
    (cycles per row) by 4 sin²(πf), most where a capture holds the least
    signal; K weights it by 4 sin²(πf) exp(−4π²σ²f²).

    Parameters
    ----------
    shape : (rows, cols)
        Measurement image shape; vectors are row-major images.
    smoothing : float
        σ in wall rows (0: the plain difference).
    """

    def __init__(self, shape: tuple[int, int], smoothing: float = 0.0) -> None:
        self.image_shape = (int(shape[0]), int(shape[1]))
        self.smoothing = float(smoothing)
        if not np.isfinite(self.smoothing) or self.smoothing < 0:
            raise ValueError(f"smoothing must be a finite σ ≥ 0 in rows, got {smoothing!r}")
        rows, cols = self.image_shape
        self.kernel = None if self.smoothing == 0 else smoothed_difference(rows, self.smoothing)
        super().__init__(dtype=np.float64, shape=((rows - 1) * cols, rows * cols))

    @property
    def noise_gain(self) -> float:
        """Mean over the output rows of Σ_j K_rj²: white pixel noise σ² becomes σ² times this."""
        if self.kernel is None:
            return 2.0
        return float(np.mean(np.sum(self.kernel**2, axis=1)))

    def _matvec(self, x: NDArray) -> NDArray:
        return self.apply_rows(np.asarray(x)[:, None])[:, 0]

    def _rmatvec(self, y: NDArray) -> NDArray:
        return self._rmatmat(np.asarray(y).reshape(-1, 1)).ravel()

    def _rmatmat(self, y: NDArray) -> NDArray:
        rows, cols = self.image_shape
        d = np.asarray(y).reshape(rows - 1, -1)
        if self.kernel is not None:
            return (self.kernel.T @ d).reshape(rows * cols, -1)
        out = np.zeros((rows, d.shape[1]), dtype=np.result_type(y, np.float64))
        out[1:] += d
        out[:-1] -= d
        return out.reshape(rows * cols, -1)

    def apply_rows(self, a: NDArray) -> NDArray:
        """The operator applied to every column of a matrix with M rows: (M', k)."""
        rows, cols = self.image_shape
        img = np.asarray(a).reshape(rows, -1)
        if self.kernel is None:
            return (img[1:] - img[:-1]).reshape((rows - 1) * cols, -1)
        k = self.kernel.astype(np.result_type(img.dtype, np.float32), copy=False)
        return (k @ img).reshape((rows - 1) * cols, -1)


@functools.lru_cache(maxsize=32)
def smoothed_difference(rows: int, sigma: float) -> NDArray[np.float64]:
    """K = D_v G_σ as a ((rows − 1) × rows) matrix (:class:`VerticalDifference`), computed once."""
    half = max(int(np.ceil(4.0 * sigma)), 1)
    taps = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    taps /= taps.sum()
    g = np.zeros((rows, rows))
    for r in range(rows):
        for t, w in zip(range(r - half, r + half + 1), taps, strict=True):
            # past an end, y[-j] = 2 y[0] - y[j] (and likewise at the bottom)
            if t < 0:
                g[r, 0] += 2.0 * w
                g[r, min(-t, rows - 1)] -= w
            elif t >= rows:
                g[r, rows - 1] += 2.0 * w
                g[r, max(2 * (rows - 1) - t, 0)] -= w
            else:
                g[r, t] += w
    k = g[1:] - g[:-1]
    k.setflags(write=False)  # shared by every operator of this shape and σ
    return k


class BackgroundProjector(LinearOperator):
    """Orthogonal projector removing a low-order background from differenced data.

    The vertical difference cancels any background that is constant along
    each column. What it leaves of a smooth room light b(x, z) = b₀(x) +
    z·(β₀ + β₁x) + β₂z² is, on the differenced grid, a plane c₀ + c₁u + c₂v
    (u, v the column and row coordinates). This operator is P = I − QQᵀ with
    Q an orthonormal basis of {1, u, v} on the differenced grid (or on the
    plain grid when ``differenced`` is False, where it removes a plane).

    Parameters
    ----------
    shape : (rows, cols)
        Grid of the data the projector acts on.
    """

    def __init__(self, shape: tuple[int, int]) -> None:
        rows, cols = int(shape[0]), int(shape[1])
        self.basis = _plane_basis(rows, cols)
        super().__init__(dtype=np.float64, shape=(rows * cols, rows * cols))

    def _matvec(self, x: NDArray) -> NDArray:
        return x - self.basis @ (self.basis.T @ x)

    def _rmatvec(self, y: NDArray) -> NDArray:
        return self._matvec(y)

    def apply_rows(self, a: NDArray, *, overwrite: bool = False) -> NDArray:
        """P applied to every column of a matrix: a − Q(Qᵀa), in ``a``'s precision.

        With ``overwrite`` the result is written into ``a`` (which must then
        be a writable floating-point array) and returned.
        """
        q = self.basis.astype(np.result_type(a.dtype, np.float32), copy=False)
        if overwrite:
            a -= q @ (q.T @ a)
            return a
        return a - q @ (q.T @ a)


@functools.lru_cache(maxsize=32)
def _plane_basis(rows: int, cols: int) -> NDArray[np.float64]:
    """Orthonormal basis (rows·cols, 3) of {1, u, v} on a grid, computed once per shape."""
    v, u = np.meshgrid(np.linspace(-1, 1, rows), np.linspace(-1, 1, cols), indexing="ij")
    basis = np.stack([np.ones(rows * cols), u.ravel(), v.ravel()], axis=1)
    q, _ = np.linalg.qr(basis)
    q.setflags(write=False)  # shared by every projector of this shape
    return q


class Gradient2D(LinearOperator):
    """Forward-difference gradient of an image, Neumann boundary.

    ``(∇f)_v[r, c] = f[r + 1, c] − f[r, c]`` (0 on the last row) and
    ``(∇f)_h[r, c] = f[r, c + 1] − f[r, c]`` (0 on the last column); the
    output stacks the two fields, shape (2, rows, cols) flattened. The
    isotropic TV semi-norm is Σ sqrt((∇f)_v² + (∇f)_h²).
    """

    def __init__(self, shape: tuple[int, int]) -> None:
        self.image_shape = (int(shape[0]), int(shape[1]))
        n = self.image_shape[0] * self.image_shape[1]
        super().__init__(dtype=np.float64, shape=(2 * n, n))

    def _matvec(self, x: NDArray) -> NDArray:
        return gradient(x.reshape(self.image_shape)).ravel()

    def _rmatvec(self, y: NDArray) -> NDArray:
        return -divergence(y.reshape(2, *self.image_shape)).ravel()


def gradient(f: NDArray) -> NDArray:
    """Forward differences (2, rows, cols) of image f, Neumann boundary."""
    g = np.zeros((2, *f.shape), dtype=np.result_type(f, np.float64))
    g[0, :-1] = f[1:] - f[:-1]
    g[1, :, :-1] = f[:, 1:] - f[:, :-1]
    return g


def divergence(p: NDArray) -> NDArray:
    """The negative adjoint of :func:`gradient`: div = −∇ᵀ."""
    pv, ph = p[0], p[1]
    d = np.zeros(pv.shape, dtype=np.result_type(p, np.float64))
    d[:-1] += pv[:-1]
    d[1:] -= pv[:-1]
    d[:, :-1] += ph[:, :-1]
    d[:, 1:] -= ph[:, :-1]
    return d


def total_variation(f: NDArray) -> float:
    """Isotropic TV semi-norm Σ |∇f| of an image (rows, cols)."""
    g = gradient(f)
    return float(np.sqrt(g[0] ** 2 + g[1] ** 2).sum())


def dottest(
    op: LinearOperator, *, rng: np.random.Generator | None = None, rtol: float = 1e-10
) -> bool:
    """Adjoint test: |⟨Op x, y⟩ − ⟨x, Opᵀ y⟩| ≤ rtol · |⟨Op x, y⟩| for random x, y.

    Returns
    -------
    bool
        True when the test passes.

    Raises
    ------
    AssertionError
        When it fails, with both inner products in the message.
    """
    rng = rng or np.random.default_rng(0)
    m, n = op.shape
    x = rng.standard_normal(n)
    y = rng.standard_normal(m)
    lhs = float(np.dot(op.matvec(x), y))
    rhs = float(np.dot(x, op.rmatvec(y)))
    if abs(lhs - rhs) > rtol * max(abs(lhs), abs(rhs), 1e-300):
        raise AssertionError(f"dot test failed: <Ax, y> = {lhs!r}, <x, A^T y> = {rhs!r}")
    return True
