"""Linear operators of the forward model, each with an adjoint and a dot test.

Modelled on PyLops: every operator is a :class:`scipy.sparse.linalg.LinearOperator`
implementing ``_matvec`` (forward) and ``_rmatvec`` (adjoint), so that solvers
see only operators, and :func:`dottest` checks ⟨Op x, y⟩ = ⟨x, Opᴴ y⟩ for
each of them.

* :class:`MatrixOperator` — the light-transport matrix A (M × N), dense.
* :class:`VerticalDifference` — D_v, the paper's background cancellation
  (equation 7): (D_v y)[r, c] = y[r + 1, c] − y[r, c] on the measurement
  image, shape ((rows − 1)·cols) × (rows·cols).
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

    Parameters
    ----------
    shape : (rows, cols)
        Measurement image shape; vectors are row-major images.
    """

    def __init__(self, shape: tuple[int, int]) -> None:
        self.image_shape = (int(shape[0]), int(shape[1]))
        rows, cols = self.image_shape
        super().__init__(dtype=np.float64, shape=((rows - 1) * cols, rows * cols))

    def _matvec(self, x: NDArray) -> NDArray:
        img = x.reshape(self.image_shape)
        return (img[1:] - img[:-1]).ravel()

    def _rmatvec(self, y: NDArray) -> NDArray:
        rows, cols = self.image_shape
        d = y.reshape(rows - 1, cols)
        out = np.zeros((rows, cols), dtype=np.result_type(y, np.float64))
        out[1:] += d
        out[:-1] -= d
        return out.ravel()

    def apply_rows(self, a: NDArray) -> NDArray:
        """D_v applied to every column of a matrix with M rows: (M', k)."""
        rows, cols = self.image_shape
        img = a.reshape(rows, cols, -1)
        return (img[1:] - img[:-1]).reshape((rows - 1) * cols, -1)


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
