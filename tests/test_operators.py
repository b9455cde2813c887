"""Linear operators of the forward model: definitions, adjoints, and the dot test itself.

Every operator the solvers see (the transport matrix A, the vertical
difference D_v of equation 7, the TV gradient) must pass the adjoint test
⟨Op x, y⟩ = ⟨x, Opᵀ y⟩; and ``dottest`` must be able to fail, so it is fed
deliberately broken operators too.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRUE_POSITION, small_setup
from periscope.engine.inverse import operators
from periscope.engine.inverse.operators import (
    Gradient2D,
    MatrixOperator,
    VerticalDifference,
    divergence,
    dottest,
    gradient,
    total_variation,
)
from periscope.engine.model.transport import TransportModel
from scipy.sparse.linalg import LinearOperator

SHAPES = [(1, 1), (1, 7), (7, 1), (2, 3), (16, 20), (29, 36)]


@pytest.fixture(scope="module")
def transport_matrix() -> np.ndarray:
    """A real transport matrix: the plate at the preset position, small grids."""
    a = TransportModel(small_setup()).matrix(TRUE_POSITION).astype(np.float64)
    assert np.count_nonzero(a) > 0.5 * a.size
    return a


# ------------------------------------------------------------ dot tests


@pytest.mark.parametrize("shape", [s for s in SHAPES if s[0] > 1])
def test_vertical_difference_dot_test(shape: tuple[int, int]) -> None:
    op = VerticalDifference(shape)
    assert op.shape == ((shape[0] - 1) * shape[1], shape[0] * shape[1])
    for seed in range(3):
        assert dottest(op, rng=np.random.default_rng(seed))


@pytest.mark.parametrize("sigma", [0.4, 1.0, 2.5, 9.0])
@pytest.mark.parametrize("shape", [(2, 3), (16, 20), (29, 36)])
def test_smoothed_difference_dot_test(shape: tuple[int, int], sigma: float) -> None:
    op = VerticalDifference(shape, sigma)
    assert op.shape == ((shape[0] - 1) * shape[1], shape[0] * shape[1])
    for seed in range(3):
        assert dottest(op, rng=np.random.default_rng(seed))
    y = np.random.default_rng(9).standard_normal((op.shape[0], 4))
    np.testing.assert_allclose(op.rmatmat(y), np.stack([op.rmatvec(c) for c in y.T], axis=1))


@pytest.mark.parametrize("shape", SHAPES)
def test_gradient_dot_test(shape: tuple[int, int]) -> None:
    op = Gradient2D(shape)
    assert op.shape == (2 * shape[0] * shape[1], shape[0] * shape[1])
    for seed in range(3):
        assert dottest(op, rng=np.random.default_rng(seed))


def test_transport_matrix_operator_dot_test(transport_matrix: np.ndarray) -> None:
    op = MatrixOperator(transport_matrix)
    assert op.shape == transport_matrix.shape
    for seed in range(3):
        assert dottest(op, rng=np.random.default_rng(seed))
    x = np.random.default_rng(5).standard_normal(op.shape[1])
    np.testing.assert_allclose(op.matvec(x), transport_matrix @ x)


def test_composed_operator_of_the_solver_dot_test(transport_matrix: np.ndarray) -> None:
    """B = D_v A, the operator the reconstruction inverts, as a composition."""
    op = VerticalDifference(small_setup().wall.shape) @ MatrixOperator(transport_matrix)
    assert dottest(op)


@pytest.mark.skipif(
    not hasattr(operators, "BackgroundProjector"), reason="no BackgroundProjector in this version"
)
@pytest.mark.parametrize("shape", [(15, 20), (4, 3)])
def test_background_projector_dot_test_and_projection(shape: tuple[int, int]) -> None:
    op = operators.BackgroundProjector(shape)  # type: ignore[attr-defined]
    assert dottest(op)
    x = np.random.default_rng(1).standard_normal(op.shape[1])
    px = op.matvec(x)
    np.testing.assert_allclose(op.matvec(px), px, atol=1e-12)  # idempotent


# ------------------------------------------------- the dot test can fail


class _BrokenAdjoint(LinearOperator):
    """A matrix whose 'adjoint' is the transpose of a slightly different matrix."""

    def __init__(self, a: np.ndarray, b: np.ndarray) -> None:
        self.a, self.b = a, b
        super().__init__(dtype=np.float64, shape=a.shape)

    def _matvec(self, x: np.ndarray) -> np.ndarray:
        return self.a @ x

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        return self.b.T @ y


class _GradientWithWrongDivergence(Gradient2D):
    """The TV gradient with the classic sign error in its adjoint (+div instead of −div)."""

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        return divergence(y.reshape(2, *self.image_shape)).ravel()


class _DifferenceWithShiftedAdjoint(VerticalDifference):
    """D_v whose adjoint scatters the differences one row off."""

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        rows, cols = self.image_shape
        d = y.reshape(rows - 1, cols)
        out = np.zeros((rows, cols))
        out[1:] -= d
        out[:-1] += d
        return np.roll(out, 1, axis=0).ravel()


def test_dottest_detects_a_perturbed_adjoint() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((30, 12))
    b = a.copy()
    b[3, 4] += 0.05  # one entry off
    with pytest.raises(AssertionError, match="dot test failed"):
        dottest(_BrokenAdjoint(a, b))
    assert dottest(_BrokenAdjoint(a, a.copy()))


def test_dottest_detects_a_sign_error_in_the_gradient_adjoint() -> None:
    with pytest.raises(AssertionError):
        dottest(_GradientWithWrongDivergence((9, 11)))


def test_dottest_detects_an_off_by_one_adjoint() -> None:
    with pytest.raises(AssertionError):
        dottest(_DifferenceWithShiftedAdjoint((9, 11)))


def test_dottest_detects_a_wrong_scale(transport_matrix: np.ndarray) -> None:
    with pytest.raises(AssertionError):
        dottest(_BrokenAdjoint(transport_matrix, transport_matrix * (1 + 1e-6)))


# ------------------------------------------- definitions, independently


def test_vertical_difference_definition() -> None:
    """(D_v y)[r, c] = y[r + 1, c] − y[r, c] on the row-major measurement image."""
    rng = np.random.default_rng(2)
    img = rng.standard_normal((6, 5))
    op = VerticalDifference(img.shape)
    np.testing.assert_allclose(op.matvec(img.ravel()), np.diff(img, axis=0).ravel())
    dense = op @ np.eye(img.size)
    expected = np.zeros((5 * 5, 6 * 5))
    for r in range(5):
        for c in range(5):
            expected[r * 5 + c, (r + 1) * 5 + c] = 1.0
            expected[r * 5 + c, r * 5 + c] = -1.0
    np.testing.assert_array_equal(dense, expected)
    # a background constant along each column is cancelled exactly
    background = np.tile(rng.uniform(1, 2, 5), (6, 1))
    np.testing.assert_allclose(op.matvec(background.ravel()), 0.0, atol=1e-15)


def test_smoothed_difference_definition() -> None:
    """K = D_v G_σ: the difference of a Gaussian-smoothed column, continued by point reflection.

    Checked against scipy's Gaussian filter on a column padded by hand
    (y[−j] = 2y[0] − y[j]), which keeps constants and straight lines: K
    cancels a column-constant background and turns a straight line in z
    into a constant, as D_v does; white noise of variance 1 comes out with
    the variance ``noise_gain``.
    """
    import scipy.ndimage

    rng = np.random.default_rng(4)
    rows, cols, sigma = 40, 3, 1.7
    op = VerticalDifference((rows, cols), sigma)
    img = rng.standard_normal((rows, cols))
    half = int(np.ceil(4 * sigma))
    top = 2 * img[:1] - img[half:0:-1]
    bottom = 2 * img[-1:] - img[-2 : -half - 2 : -1]
    padded = np.concatenate([top, img, bottom])
    # scipy truncates at 4σ too; "constant" padding is never reached here
    smooth = scipy.ndimage.gaussian_filter1d(padded, sigma, axis=0, mode="constant", truncate=4.0)
    expected = np.diff(smooth[half : half + rows], axis=0)
    np.testing.assert_allclose(op.matvec(img.ravel()), expected.ravel(), atol=1e-12)
    background = np.tile(rng.uniform(1, 2, cols), (rows, 1))
    np.testing.assert_allclose(op.matvec(background.ravel()), 0.0, atol=1e-12)
    line = np.outer(np.arange(rows), rng.uniform(1, 2, cols)) + background
    out = op.matvec(line.ravel()).reshape(rows - 1, cols)
    np.testing.assert_allclose(out, np.tile(out[:1], (rows - 1, 1)), atol=1e-12)
    noise = rng.standard_normal((rows, 4000))
    column = VerticalDifference((rows, 1), sigma)
    variance = column.apply_rows(noise).var(axis=1).mean()
    assert variance == pytest.approx(column.noise_gain, rel=0.05)
    assert column.noise_gain < 0.1 * VerticalDifference((rows, 1)).noise_gain
    assert VerticalDifference((rows, 1)).noise_gain == 2.0
    with pytest.raises(ValueError, match="smoothing"):
        VerticalDifference((rows, cols), -1.0)


def test_vertical_difference_apply_rows_matches_matvec(transport_matrix: np.ndarray) -> None:
    shape = small_setup().wall.shape
    for op in (VerticalDifference(shape), VerticalDifference(shape, 1.3)):
        applied = op.apply_rows(transport_matrix)
        for j in (0, 7, transport_matrix.shape[1] - 1):
            np.testing.assert_allclose(applied[:, j], op.matvec(transport_matrix[:, j]))


def test_gradient_definition_and_total_variation() -> None:
    """Forward differences, zero on the last row / column (Neumann); isotropic TV."""
    rng = np.random.default_rng(3)
    f = rng.standard_normal((5, 7))
    g = gradient(f)
    assert g.shape == (2, 5, 7)
    np.testing.assert_allclose(g[0, :-1], f[1:] - f[:-1])
    np.testing.assert_allclose(g[1, :, :-1], f[:, 1:] - f[:, :-1])
    assert np.all(g[0, -1] == 0) and np.all(g[1, :, -1] == 0)
    tv = np.sum(np.sqrt(g[0] ** 2 + g[1] ** 2))
    assert total_variation(f) == pytest.approx(tv)
    # constants have zero TV; a unit step across a column boundary costs its length
    assert total_variation(np.full((4, 6), 3.0)) == 0.0
    step = np.zeros((4, 6))
    step[:, 3:] = 1.0
    assert total_variation(step) == pytest.approx(4.0)
    # isotropic, not anisotropic: a pixel with unit steps both down and right costs sqrt(2)
    assert total_variation(np.array([[0.0, 1.0], [1.0, 1.0]])) == pytest.approx(np.sqrt(2.0))


def test_divergence_is_the_negative_adjoint_of_the_gradient() -> None:
    rng = np.random.default_rng(4)
    f = rng.standard_normal((6, 8))
    p = rng.standard_normal((2, 6, 8))
    assert np.sum(gradient(f) * p) == pytest.approx(-np.sum(f * divergence(p)), rel=1e-12)
