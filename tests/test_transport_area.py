"""The exact-area visibility kernel (flat plate and stand) against its oracle and the rays.

``kernels/transport_area.cl`` integrates the visibility over each cell
exactly. It is checked three ways: entry by entry against the float64 NumPy
oracle :func:`oracle_area_transport` (a different computation: 3-D rays
through the rectangle's corners, explicit overlaps), against the ray-casting
kernel as both refine (the same integral), and for the property it exists
for: A(p_o) changes continuously with the position, where point sampling
jumps.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRUE_POSITION, free_transport, relative_error, small_setup
from periscope.engine.model.geometry import OccluderPart
from periscope.engine.model.oracle import oracle_area_transport
from periscope.engine.model.transport import TransportModel

TOL = 1e-4


def check_area_against_oracle(setup, position) -> np.ndarray:
    a = TransportModel(setup, visibility="area").matrix(position)
    o = oracle_area_transport(setup, position)
    assert a.shape == o.shape == (setup.wall.size, setup.scene.size)
    shadowed = float(np.mean(o < free_transport(setup) * (1 - 1e-3)))
    assert shadowed > 0.005, f"the occluder barely casts a shadow ({shadowed:.4f})"
    err = relative_error(a, o)
    assert err <= TOL, f"area kernel vs oracle: relative error {err:.2e}"
    return o


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("stand", [False, True])
def test_random_plates_against_the_oracle(seed: int, stand: bool) -> None:
    rng = np.random.default_rng(500 + seed)
    w, h = rng.uniform(0.03, 0.12, 2)
    part = OccluderPart.plate(w, h, stand_width=rng.uniform(0.004, 0.02) if stand else 0.0)
    setup = small_setup(parts=[part], subsamples=int(rng.integers(1, 5)))
    pos = np.array([rng.uniform(0.35, 0.6), rng.uniform(0.3, 0.75), rng.uniform(0.1, 0.3)])
    check_area_against_oracle(setup, pos)


@pytest.mark.parametrize("matlab_axis", [False, True])
def test_preset_plate_with_both_falloff_conventions(matlab_axis: bool) -> None:
    check_area_against_oracle(small_setup(matlab_vertical_axis=matlab_axis), TRUE_POSITION)


def test_plate_on_the_floor_has_an_empty_stand() -> None:
    setup = small_setup(parts=[OccluderPart.plate(0.08, 0.3, stand_width=0.01)])
    rects = setup.occluder.rectangles((0.45, 0.57, 0.0))
    assert rects.shape == (2, 5) and rects[1, 3] == rects[1, 2] == 0.0
    check_area_against_oracle(setup, (0.45, 0.57, 0.0))


def test_patches_wholly_in_the_shadow_are_exactly_dark_and_the_rest_is_unchanged() -> None:
    """A wide plate: the patches its projection covers whole are 0, those it misses keep W.

    The kernel sets a patch wholly inside a rectangle's projection to 0
    without evaluating its cells, and copies the unoccluded sum where no
    rectangle reaches; the oracle (different arithmetic) must agree on both.
    """
    setup = small_setup(parts=[OccluderPart.plate(0.14, 0.12)], subsamples=3)
    position = (0.40, 0.50, 0.15)
    a = TransportModel(setup, visibility="area").matrix(position)
    o = oracle_area_transport(setup, position)
    free = free_transport(setup)
    dark = o <= 1e-9 * float(free.max())
    lit = np.isclose(o, free, rtol=1e-12, atol=0.0)
    assert dark.mean() > 0.05 and lit.mean() > 0.05, (dark.mean(), lit.mean())
    assert np.all(a[dark] == 0.0)
    np.testing.assert_allclose(a[lit], free[lit], rtol=1e-6)
    assert relative_error(a, o) <= TOL


def test_converges_to_the_ray_cast_integral() -> None:
    """Both kernels evaluate one integral: area at S = 2 beats rays at S = 8 against rays at 48."""
    setup = small_setup(parts=[OccluderPart.plate(0.077, 0.075)])
    ref = TransportModel(setup.with_subsamples(48), visibility="rays").matrix(TRUE_POSITION)
    area2 = TransportModel(setup.with_subsamples(2), visibility="area").matrix(TRUE_POSITION)
    rays8 = TransportModel(setup.with_subsamples(8), visibility="rays").matrix(TRUE_POSITION)
    err_area = relative_error(area2, ref)
    err_rays = relative_error(rays8, ref)
    assert err_area < 0.02, err_area
    assert err_area < err_rays


def test_matrix_is_continuous_in_the_position() -> None:
    """A 10 µm move changes the area model by ~1e-4, the point-sampled one in steps."""
    setup = small_setup(subsamples=2)
    p = np.array(TRUE_POSITION)
    steps = p + np.array([1, 0, 0]) * np.linspace(0, 2e-3, 201)[:, None]
    area = TransportModel(setup, visibility="area").matrices(steps).astype(np.float64)
    rays = TransportModel(setup, visibility="rays").matrices(steps).astype(np.float64)
    scale = float(np.abs(area).max())
    jump_area = np.abs(np.diff(area, axis=0)).max() / scale
    jump_rays = np.abs(np.diff(rays, axis=0)).max() / scale
    assert jump_area < 5e-3, jump_area
    assert jump_rays > 10 * jump_area, (jump_rays, jump_area)


def test_auto_takes_area_for_a_plate_and_coverage_otherwise() -> None:
    assert TransportModel(small_setup()).visibility == "area"
    box = small_setup(parts=[OccluderPart.box((0.05, 0.05, 0.05))])
    assert TransportModel(box).visibility == "coverage"
    with pytest.raises(ValueError, match="flat plate"):
        TransportModel(box, visibility="area")
    with pytest.raises(ValueError, match="visibility"):
        TransportModel(small_setup(), visibility="exact")
