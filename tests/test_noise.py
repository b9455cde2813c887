"""The model-free noise estimate behind the Stein correction of stage 3."""

from __future__ import annotations

import numpy as np
import pytest
from periscope.engine.inverse.noise import estimate_noise_sigma


def _smooth_image(shape=(63, 63)) -> np.ndarray:
    r, c = np.mgrid[0 : shape[0], 0 : shape[1]] / 63.0
    plane = 1.0 + 0.5 * r - 0.3 * c + 0.2 * r * c
    bump = 0.4 * np.exp(-((r - 0.5) ** 2 + (c - 0.4) ** 2) / 0.05)
    return plane + bump


def test_noise_level_of_a_smooth_image_with_gaussian_noise() -> None:
    rng = np.random.default_rng(0)
    sigmas = np.array([1e-3, 3e-3, 1e-2])
    clean = np.repeat(_smooth_image()[:, :, None], 3, axis=2)
    noisy = clean + sigmas * rng.standard_normal(clean.shape)
    est = estimate_noise_sigma(noisy)
    assert est.shape == (3,)
    np.testing.assert_allclose(est, sigmas, rtol=0.05)
    # what the smooth signal itself contributes is far below these levels
    assert estimate_noise_sigma(clean)[0] < 0.02 * sigmas[0]


def test_noise_level_ignores_planes_and_takes_two_dimensional_images() -> None:
    rng = np.random.default_rng(1)
    r, c = np.mgrid[0:40, 0:50]
    plane = 5.0 + 0.1 * r + 0.07 * c + 0.003 * r * c
    noise = 0.02 * rng.standard_normal(plane.shape)
    a, b = estimate_noise_sigma(noise), estimate_noise_sigma(plane + noise)
    np.testing.assert_allclose(a, b, rtol=1e-9)
    assert a.shape == (1,) and a[0] == pytest.approx(0.02, rel=0.06)


def test_noise_level_needs_three_by_three_pixels() -> None:
    with pytest.raises(ValueError, match="3 x 3"):
        estimate_noise_sigma(np.zeros((2, 5, 3)))
