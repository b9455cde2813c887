"""The Cramér–Rao bound of the occluder's position (engine/information.py)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRUE_POSITION, small_setup
from periscope.engine.errors import InputError
from periscope.engine.inverse.information import estimate_position_information


def _scene(shape: tuple[int, int], seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.2, 1.0, size=(*shape, 3))


def test_bound_scales_as_one_over_root_photons_and_read_noise_widens_it():
    setup = small_setup()
    scene = _scene(setup.scene.shape)
    bright = estimate_position_information(setup, TRUE_POSITION, scene, photons=1e6, ambient=0.2)
    dim = estimate_position_information(setup, TRUE_POSITION, scene, photons=1e4, ambient=0.2)
    np.testing.assert_allclose(dim.standard_deviation, 10 * bright.standard_deviation, rtol=1e-6)
    noisy = estimate_position_information(
        setup, TRUE_POSITION, scene, photons=1e4, ambient=0.2, read_noise=30.0
    )
    assert np.all(noisy.standard_deviation > 1.01 * dim.standard_deviation)
    assert np.all(np.linalg.eigvalsh(bright.fisher) > 0)
    np.testing.assert_allclose(bright.covariance @ bright.fisher, np.eye(3), atol=1e-8)


def test_an_unknown_scene_costs_information():
    # the Schur complement never exceeds the known-scene information
    setup = small_setup()
    info = estimate_position_information(
        setup, TRUE_POSITION, _scene(setup.scene.shape), photons=1e6
    )
    gap = np.linalg.eigvalsh(info.known_scene_fisher - info.fisher)
    assert gap.min() > -1e-9 * gap.max()
    assert np.trace(info.fisher) < 0.5 * np.trace(info.known_scene_fisher)


def test_a_finer_scene_basis_can_only_lose_information():
    # the same radiance on 2 × 2 pixels per patch, integrated on the same cells
    # (4 per patch axis): the signal and its derivative are identical, and the
    # patch columns lie in the span of the pixel columns
    setup = small_setup(subsamples=4)
    coarse = _scene(setup.scene.shape)
    fine = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)
    on_patches = estimate_position_information(setup, TRUE_POSITION, coarse, photons=1e6)
    on_pixels = estimate_position_information(setup, TRUE_POSITION, fine, photons=1e6)
    known = on_patches.known_scene_fisher  # the matrices are float32: 1e-5 of the largest entry
    np.testing.assert_allclose(
        on_pixels.known_scene_fisher, known, rtol=1e-4, atol=1e-5 * np.abs(known).max()
    )
    gap = np.linalg.eigvalsh(on_patches.fisher - on_pixels.fisher)
    assert gap.min() > -1e-9 * gap.max()
    assert np.trace(on_pixels.fisher) < np.trace(on_patches.fisher)


def test_bad_input_is_refused():
    setup = small_setup()
    scene = _scene(setup.scene.shape)
    with pytest.raises(InputError, match="whole multiple"):
        estimate_position_information(setup, TRUE_POSITION, scene[:-1], photons=1e6)
    with pytest.raises(InputError, match="photons"):
        estimate_position_information(setup, TRUE_POSITION, scene, photons=0.0)
    with pytest.raises(InputError, match="no light"):
        estimate_position_information(setup, TRUE_POSITION, 0 * scene, photons=1e6)
