"""The evidence of an occluder position (engine/evidence.py) against dense formulas."""

from __future__ import annotations

import numpy as np
import pytest
from periscope.engine.inverse.evidence import SceneEvidence, room_light_basis, smoothness_precision

WALL = (9, 7)
SCENE = (3, 4)


def test_room_light_basis_is_orthonormal_and_holds_the_room_light() -> None:
    q = room_light_basis(WALL)
    rows, cols = WALL
    assert q.shape == (rows * cols, cols + 3)
    np.testing.assert_allclose(q.T @ q, np.eye(cols + 3), atol=1e-12)
    z, x = np.meshgrid(np.linspace(-1, 1, rows), np.linspace(-1, 1, cols), indexing="ij")
    rng = np.random.default_rng(0)
    light = rng.normal(size=cols)[None, :] + 0.3 * z - 0.2 * x * z + 0.1 * z * z
    rest = light.ravel() - q @ (q.T @ light.ravel())
    assert np.abs(rest).max() < 1e-12
    # a light varying along x within a row is not room light: it stays
    slope = np.tile(np.linspace(0, 1, cols), rows) * np.repeat(np.linspace(0, 1, rows) ** 3, cols)
    assert np.linalg.norm(slope - q @ (q.T @ slope)) > 0.01 * np.linalg.norm(slope)


def test_smoothness_precision_penalizes_differences_between_neighbours() -> None:
    eps = 0.1
    q = smoothness_precision(SCENE, eps)
    g = np.random.default_rng(1).normal(size=SCENE)
    diffs = np.sum(np.diff(g, axis=0) ** 2) + np.sum(np.diff(g, axis=1) ** 2)
    assert g.ravel() @ q @ g.ravel() == pytest.approx(diffs + eps * np.sum(g * g))
    assert np.linalg.eigvalsh(q).min() == pytest.approx(eps)  # the constant image


def _dense_minus_two_log_p(a, y, sigma, alpha, q_prec) -> float:
    """−2 log N(d; m B1, σ²I + s²BQ⁻¹Bᵀ) on the complement of the room light, m at its
    generalized-least-squares value, with explicit M × M matrices."""
    basis = room_light_basis(WALL)
    full, _ = np.linalg.qr(np.column_stack([basis, np.eye(basis.shape[0])]))
    comp = full[:, basis.shape[1] :]  # orthonormal complement of the room light
    d, b = comp.T @ y, comp.T @ a
    s2 = sigma**2 / alpha
    cov = sigma**2 * np.eye(len(d)) + s2 * b @ np.linalg.solve(q_prec, b.T)
    inv = np.linalg.inv(cov)
    b1 = b.sum(axis=1)
    m = (b1 @ inv @ d) / (b1 @ inv @ b1)
    r = d - m * b1
    return float(r @ inv @ r + np.linalg.slogdet(cov)[1])


def test_value_equals_the_dense_gaussian_likelihood() -> None:
    rng = np.random.default_rng(2)
    m, n = WALL[0] * WALL[1], SCENE[0] * SCENE[1]
    a = rng.uniform(0.0, 1.0, size=(m, n))
    y = rng.normal(size=(*WALL, 2)) + 3.0
    ev = SceneEvidence(
        y, SCENE, smoothness=0.2, noise=np.array([0.5, 0.8]), single_precision_gram=False
    )
    ev.alpha = np.array([0.3, 2.0])
    k = room_light_basis(WALL).shape[1]
    expected = sum(
        _dense_minus_two_log_p(a, y[:, :, c].ravel(), s, al, ev.precision) - (m - k) * np.log(s**2)
        for c, (s, al) in enumerate(zip(ev.noise, ev.alpha, strict=True))
    )
    assert ev.value(a) == pytest.approx(expected, rel=1e-10)


def test_a_single_precision_gram_changes_the_value_by_far_less_than_a_unit() -> None:
    """At a million photo-electrons ‖d‖²/σ² is above 10⁹: with a single-precision
    Gram (and B = ΠA projected in single precision where A is the kernel's
    float32) the minimum form used agrees with the double-precision value to 10⁻²
    (a change of 1 is a likelihood ratio of e^½), more than a hundred times closer than the
    difference form ‖r‖² − (Bᵀr)ᵀH⁻¹Bᵀr from the same Gram (0.06 here; it grows
    with ‖d‖²/σ²)."""
    rng = np.random.default_rng(7)
    wall, scene = (60, 60), (8, 10)
    m, n = wall[0] * wall[1], scene[0] * scene[1]
    a = rng.uniform(0.0, 1.0, size=(m, n)).astype(np.float32).astype(np.float64)
    g = rng.uniform(0.5, 1.5, size=(n, 3)) * 1e4
    sigma = np.sqrt((a @ g).mean(axis=0))  # shot noise at about 10⁶ photo-electrons
    y = (a @ g + sigma * rng.normal(size=(m, 3))).reshape(*wall, 3)
    double = SceneEvidence(y, scene, noise=sigma, single_precision_gram=False)
    single = SceneEvidence(y, scene, noise=sigma)
    single.alpha = double.calibrate(a)
    assert float(np.min((y.reshape(m, 3) ** 2).sum(axis=0) / sigma**2)) > 1e9
    exact = double.value(a)
    assert abs(single.value(a) - exact) < 1e-2
    # A in the kernel's single precision: B = ΠA is then projected in single too
    assert abs(single.value(a.astype(np.float32)) - exact) < 1e-2
    # the difference form with the single-precision Gram, for comparison
    b = single._project(a)
    gram = b.astype(np.float32).T @ b.astype(np.float32)
    naive = 0.0
    for c in range(3):
        h = gram.astype(np.float64) + single.alpha[c] * single.precision
        d = single.data[:, c]
        b1 = b.sum(axis=1)
        g1, bd = b.T @ b1, b.T @ d
        u, v = np.linalg.solve(h, np.column_stack([bd, g1])).T
        mean = (bd.sum() - g1 @ u) / (g1.sum() - g1 @ v)
        rr = d @ d - 2 * mean * bd.sum() + mean**2 * g1.sum()
        quad = rr - (bd - mean * g1) @ (u - mean * v)
        logdet = np.linalg.slogdet(h)[1] - n * np.log(single.alpha[c]) - single._logdet_q
        naive += quad / sigma[c] ** 2 + logdet
    assert abs(naive - exact) > 100 * abs(single.value(a) - exact)


def test_data_that_want_no_prior_fall_back_to_a_double_precision_gram() -> None:
    """Many more pixels than patches and almost no noise: the most likely α is so
    small that H = BᵀB + αQ is as ill-conditioned as a single-precision Gram's
    rounding. Calibration keeps double precision there, and the value equals the
    double-precision reference; on well-posed data it keeps single precision."""
    rng = np.random.default_rng(8)
    wall, scene = (16, 20), (6, 12)
    m, n = wall[0] * wall[1], scene[0] * scene[1]
    a = rng.uniform(0.0, 1.0, size=(m, n)).astype(np.float32).astype(np.float64)
    g = rng.uniform(0.5, 1.5, size=(n, 3))
    y = (a @ g + 1e-9 * rng.normal(size=(m, 3))).reshape(*wall, 3)
    single = SceneEvidence(y, scene, noise=np.full(3, 1e-9))
    double = SceneEvidence(y, scene, noise=np.full(3, 1e-9), single_precision_gram=False)
    alpha = single.calibrate(a)
    double.alpha = alpha
    assert float(alpha.max()) < 1e-6 * float(np.linalg.eigvalsh(a.T @ a).max())
    assert single.single_precision_gram is False
    assert single.at_calibration is not None
    assert single.value(a) == pytest.approx(double.value(a), rel=1e-9)
    assert single.at_calibration[0] == pytest.approx(double.value(a), rel=1e-9)
    # well-posed data keep the single-precision Gram
    noisy = (a @ g + 0.05 * rng.normal(size=(m, 3))).reshape(*wall, 3)
    posed = SceneEvidence(noisy, scene, noise=np.full(3, 0.05))
    posed.calibrate(a)
    assert posed.single_precision_gram is True


def test_calibrate_finds_the_scene_s_signal_to_noise() -> None:
    """Scenes drawn from the prior itself: the most likely α is the true σ²/s²."""
    rng = np.random.default_rng(3)
    wall, scene = (40, 40), (10, 12)
    n = scene[0] * scene[1]
    a = rng.uniform(0.0, 1.0, size=(wall[0] * wall[1], n))
    prec = smoothness_precision(scene, 0.1)
    chol = np.linalg.cholesky(np.linalg.inv(prec))
    sigma, s = 0.05, np.array([0.02, 0.2])
    scenes = 1.0 + s[None, :] * (chol @ rng.normal(size=(n, 2)))
    y = (a @ scenes + sigma * rng.normal(size=(wall[0] * wall[1], 2))).reshape(*wall, 2)
    ev = SceneEvidence(y, scene, smoothness=0.1, noise=np.full(2, sigma))
    alpha = ev.calibrate(a)
    np.testing.assert_allclose(np.log(alpha), np.log(sigma**2 / s**2), atol=np.log(2.0))


def test_the_true_transport_is_the_more_likely() -> None:
    rng = np.random.default_rng(4)
    wall, scene = (30, 30), (6, 8)
    a = rng.uniform(0.0, 1.0, size=(wall[0] * wall[1], scene[0] * scene[1]))
    other = a + 0.05 * rng.normal(size=a.shape)
    g = rng.uniform(0.5, 1.5, size=(a.shape[1], 3))
    y = (a @ g + 0.02 * rng.normal(size=(a.shape[0], 3))).reshape(*wall, 3)
    ev = SceneEvidence(y, scene)
    ev.calibrate(a)
    assert ev.value(a) < ev.value(other)


def test_misfit_is_one_where_the_grid_holds_the_scene_and_large_where_it_cannot() -> None:
    """χ²/ν of the posterior-mean fit: about 1 (between 1 − N/ν and 1.1) for data
    the transport can explain at the known noise,
    several times that when the scene has a column pattern the model's columns
    cannot represent (the data made with twice the scene columns)."""
    rng = np.random.default_rng(6)
    wall, scene = (40, 40), (6, 8)
    fine_cols = 2 * scene[1]
    m = wall[0] * wall[1]
    fine = rng.uniform(0.0, 1.0, size=(m, scene[0] * fine_cols))
    # the coarse transport: each coarse patch is two neighbouring fine columns
    coarse = fine.reshape(m, scene[0], scene[1], 2).sum(axis=3).reshape(m, -1)
    sigma = 0.01
    smooth = rng.uniform(0.5, 1.5, size=(scene[0], scene[1], 3))
    fine_smooth = np.repeat(smooth, 2, axis=1).reshape(-1, 3) * 0.5
    stripes = fine_smooth * (1.0 + 0.8 * np.tile([1.0, -1.0], scene[0] * scene[1])[:, None])
    dof = m - wall[1] - 3
    n = scene[0] * scene[1]
    for image, low, high in ((fine_smooth, 1.0 - n / dof - 0.1, 1.1), (stripes, 3.0, np.inf)):
        y = (fine @ image + sigma * rng.normal(size=(m, 3))).reshape(*wall, 3)
        ev = SceneEvidence(y, scene, noise=np.full(3, sigma))
        ev.calibrate(coarse)
        chi2 = ev.misfit(coarse)
        assert chi2.shape == (3,)
        print(f"misfit {chi2}")
        assert np.all((chi2 > low) & (chi2 < high)), chi2
