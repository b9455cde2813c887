"""The TV solver's iterations on the OpenCL device against the NumPy loop (the oracle).

kernels/tv_gram_product.cl, tv_fista_step.cl and tv_converged.cl, driven by
engine/tv_device.py, run the same FISTA/FGP scheme as the NumPy loop of
``solve_tv_normal``; both multiply by the same float32 G, so they differ by
the order of the single-precision sums in G·Y (~1e-7 of the products) and the
device's own rounding elsewhere.
"""

from __future__ import annotations

import numpy as np
import pytest
from periscope.engine.inverse import tv_device
from periscope.engine.inverse.operators import total_variation
from periscope.engine.inverse.tv import solve_tv_normal


def _problem(rng: np.random.Generator, shape: tuple[int, int], nb: int, m: int = 0):
    """A float32 Gram matrix G = BᵀB (σ₁ = 1), right-hand sides of blocky images, λ per problem."""
    n = shape[0] * shape[1]
    m = m or 2 * n
    b = rng.standard_normal((m, n)) / np.sqrt(m)
    b /= np.linalg.norm(b, 2)
    images = np.zeros((nb, *shape))
    for k in range(nb):
        r0, c0 = rng.integers(0, shape[0] // 2), rng.integers(0, shape[1] // 2)
        images[k, r0 : r0 + shape[0] // 2, c0 : c0 + shape[1] // 2] = rng.uniform(0.5, 2.0)
    d = b @ images.reshape(nb, n).T + 0.05 * rng.standard_normal((m, nb))
    lam = 10.0 ** rng.uniform(-3.5, -1.5, nb)
    return (b.T @ b).astype(np.float32), b.T @ d, lam


def _objective(gram: np.ndarray, h: np.ndarray, lam: float, g: np.ndarray, shape) -> float:
    """gᵀGg − 2hᵀg + λ TV(g), in float64."""
    g64 = gram.astype(np.float64)
    return float(g @ g64 @ g - 2 * h @ g + lam * total_variation(g.reshape(shape)))


@pytest.mark.parametrize("group", [1, 16, 64])
@pytest.mark.parametrize("seed", range(6))
def test_device_iterations_equal_the_numpy_iterations(
    seed: int, group: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fixed number of iterations from a random start and dual: every kernel's arithmetic.

    Work-groups of 16 and 64 items run here the code a GPU runs (several
    items per problem, the barriers and the group sums) on PoCL's CPU device.
    """
    monkeypatch.setattr(tv_device, "CPU_LOCAL_SIZE", group)
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(3, 12)), int(rng.integers(3, 14)))  # odd sizes, N not a multiple of 8
    nb = int(rng.choice([1, 3, 4, 5, 9]))  # one, partial and several blocks of four problems
    gram, h, lam = _problem(rng, shape, nb)
    n = gram.shape[0]
    x0 = rng.uniform(-0.5, 1.5, (n, nb))
    dual0 = rng.uniform(-1, 1, (2, *shape, nb))
    nonneg = bool(seed % 2)
    iterations = int(rng.integers(1, 20))  # also counts that are not a multiple of a queued batch
    inner = int(rng.integers(0, 6))
    out = {
        backend: solve_tv_normal(
            gram,
            h,
            lam,
            shape,
            lipschitz=2.0,
            x0=x0,
            dual0=dual0,
            nonneg=nonneg,
            max_iter=iterations,
            tol=0.0,
            inner_iter=inner,
            backend=backend,
        )
        for backend in ("numpy", "opencl")
    }
    ref, dev = out["numpy"], out["opencl"]
    assert dev.iterations == ref.iterations == iterations and not dev.converged
    scale = np.abs(ref.images).max()
    np.testing.assert_allclose(dev.images, ref.images, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(dev.dual, ref.dual, rtol=0, atol=1e-4)
    if nonneg:
        assert dev.images.min() >= 0.0


@pytest.mark.parametrize("nonneg", [False, True])
def test_device_solve_reaches_the_numpy_minimum_and_stops_with_it(nonneg: bool) -> None:
    rng = np.random.default_rng(7)
    shape = (9, 11)
    gram, h, lam = _problem(rng, shape, 3)
    out = {
        backend: solve_tv_normal(
            gram, h, lam, shape, nonneg=nonneg, max_iter=3000, tol=1e-6, backend=backend
        )
        for backend in ("numpy", "opencl")
    }
    ref, dev = out["numpy"], out["opencl"]
    assert ref.converged and dev.converged
    # the same stopping test on nearly the same iterates: the same iteration, give or take
    assert abs(dev.iterations - ref.iterations) <= max(3, ref.iterations // 20)
    for k in range(3):
        a = ref.images[:, :, k].ravel()
        b = dev.images[:, :, k].ravel()
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-3 * np.abs(a).max())
        fa = _objective(gram, h[:, k], lam[k], a, shape)
        fb = _objective(gram, h[:, k], lam[k], b, shape)
        assert abs(fb - fa) <= 1e-5 * abs(fa)


def test_the_backend_follows_the_gram_matrix_precision_unless_named() -> None:
    """float32 G: the device; float64 G: the NumPy loop (double products, bit-for-bit its own)."""
    rng = np.random.default_rng(3)
    shape = (5, 6)
    gram, h, lam = _problem(rng, shape, 2)
    g64 = gram.astype(np.float64)
    auto64 = solve_tv_normal(g64, h, lam, shape, max_iter=40, tol=0.0)
    numpy64 = solve_tv_normal(g64, h, lam, shape, max_iter=40, tol=0.0, backend="numpy")
    np.testing.assert_array_equal(auto64.images, numpy64.images)
    auto32 = solve_tv_normal(gram, h, lam, shape, max_iter=40, tol=0.0)
    device32 = solve_tv_normal(gram, h, lam, shape, max_iter=40, tol=0.0, backend="opencl")
    np.testing.assert_array_equal(auto32.images, device32.images)
    with pytest.raises(ValueError, match="backend"):
        solve_tv_normal(gram, h, lam, shape, backend="cuda")
