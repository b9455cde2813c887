"""Physics with known answers: point sources, shadow edges, area scaling, the shift property.

Every expectation here is derived from the geometry (similar triangles, the
closed-form integral of D²/r⁴ over a rectangle), not from the oracle.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import (
    FAR_AWAY,
    TRUE_POSITION,
    free_transport,
    relative_error,
    small_setup,
    wall_pixel_centres,
)
from periscope.engine.model.geometry import OccluderPart
from periscope.engine.model.grids import SceneGrid
from periscope.engine.model.oracle import oracle_transport
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim.simulate import CaptureModel, simulate_capture

TINY_FAR_PLATE = OccluderPart.plate(0.01, 0.01)


def with_scene(setup: Setup, x_range, z_range, shape, subsamples) -> Setup:
    return dataclasses.replace(
        setup, scene=SceneGrid(tuple(x_range), tuple(z_range), tuple(shape), subsamples)
    )


def patch_centre(setup: Setup, row: int, col: int) -> tuple[float, float]:
    """(x, z) of scene pixel (row, col): row 0 top (largest z), col 0 largest x."""
    (x0, x1), (z0, z1) = setup.scene.x_range, setup.scene.z_range
    rows, cols = setup.scene.shape
    return x1 - (col + 0.5) * (x1 - x0) / cols, z1 - (row + 0.5) * (z1 - z0) / rows


# ---------------------------------------------------------- point sources


@pytest.mark.parametrize("falloff", [(0.0, 0.0), (20.0, 1.0)])
def test_point_source_gives_d2_over_r4(falloff) -> None:
    """One sample per patch, nothing in the way: A[m, n] = W·H·D²/r⁴ · μ."""
    setup = small_setup(
        wall=(16, 20), scene=(5, 6), subsamples=1, parts=[TINY_FAR_PLATE], falloff=falloff
    )
    a = TransportModel(setup).matrix(FAR_AWAY)
    d = setup.wall.distance
    area = setup.scene.patch_width * setup.scene.patch_height
    wx, wz = wall_pixel_centres(setup)
    for row in range(setup.scene.shape[0]):
        for col in range(setup.scene.shape[1]):
            sx, sz = patch_centre(setup, row, col)
            dx, dz = sx - wx, sz - wz
            r2 = d**2 + dx**2 + dz**2
            mu = (d**2 / (d**2 + dx**2)) ** (falloff[1] / 2) * (d**2 / (d**2 + dz**2)) ** (
                falloff[0] / 2
            )
            expected = area * d**2 / r2**2 * mu
            n = row * setup.scene.shape[1] + col
            np.testing.assert_allclose(a[:, n].reshape(setup.wall.shape), expected, rtol=1e-5)


def test_point_like_patch_with_many_subsamples() -> None:
    """A 1 mm patch sampled 4×4 is a point source: D²/r⁴ · area at every wall pixel."""
    base = small_setup(wall=(16, 16), parts=[TINY_FAR_PLATE], falloff=(0.0, 0.0))
    setup = with_scene(base, (0.25, 0.253), (0.3, 0.302), (2, 3), 4)  # 1 mm × 1 mm patches
    a = TransportModel(setup).matrix(FAR_AWAY)
    d = setup.wall.distance
    wx, wz = wall_pixel_centres(setup)
    for n in range(6):
        sx, sz = patch_centre(setup, n // 3, n % 3)
        expected = 1e-6 * d**2 / (d**2 + (sx - wx) ** 2 + (sz - wz) ** 2) ** 2
        np.testing.assert_allclose(a[:, n].reshape(16, 16), expected, rtol=1e-4)


def test_matlab_vertical_axis_mirrors_the_falloff_only() -> None:
    """With the switch, μ_v uses the wall z mirrored about the field of view's centre."""
    setup = small_setup(
        wall=(16, 16),
        subsamples=1,
        parts=[TINY_FAR_PLATE],
        falloff=(20.0, 0.0),
        matlab_vertical_axis=True,
    )
    a = TransportModel(setup).matrix(FAR_AWAY)
    d = setup.wall.distance
    area = setup.scene.patch_width * setup.scene.patch_height
    wx, wz = wall_pixel_centres(setup)
    wz_mirror = setup.wall.z_range[0] + setup.wall.z_range[1] - wz
    sx, sz = patch_centre(setup, 0, 0)
    r2 = d**2 + (sx - wx) ** 2 + (sz - wz) ** 2
    expected = area * d**2 / r2**2 * (d**2 / (d**2 + (sz - wz_mirror) ** 2)) ** 10
    np.testing.assert_allclose(a[:, 0].reshape(16, 16), expected, rtol=1e-5)


# -------------------------------------------------------- shadow edges


def test_plate_shadow_edges_follow_similar_triangles() -> None:
    """For each point-like scene pixel, the dark wall pixels are the plate's projection.

    A ray from source P to wall point w crosses the plate plane y = y_o at
    P + (w − P)·y_o/D; the wall pixel is dark exactly when that point lies
    on the plate. Pixels within 2 % of a pixel of the predicted edge are left out.
    """
    plate = OccluderPart.plate(0.12, 0.10)
    setup = small_setup(wall=(24, 24), scene=(6, 7), subsamples=1, parts=[plate])
    x0, y0, z0 = 0.45, 0.55, 0.18
    a = TransportModel(setup, visibility="rays").matrix((x0, y0, z0))
    free = free_transport(setup)
    d = setup.wall.distance
    wx, wz = wall_pixel_centres(setup)
    px_w = (setup.wall.x_range[1] - setup.wall.x_range[0]) / setup.wall.shape[1]
    margin = 0.02 * px_w * d / y0  # 2 % of a wall pixel, measured in the plate plane
    columns_with_edge = 0
    for n in range(setup.scene.size):
        sx, sz = patch_centre(setup, n // 7, n % 7)
        cx = sx + (wx - sx) * y0 / d
        cz = sz + (wz - sz) * y0 / d
        inside = (cx > x0 + margin) & (cx < x0 + 0.12 - margin)
        inside &= (cz > z0 + margin) & (cz < z0 + 0.10 - margin)
        outside = (cx < x0 - margin) | (cx > x0 + 0.12 + margin)
        outside |= (cz < z0 - margin) | (cz > z0 + 0.10 + margin)
        col = a[:, n].reshape(setup.wall.shape)
        free_col = free[:, n].reshape(setup.wall.shape)
        assert np.all(col[inside] == 0), f"scene pixel {n}: light inside the predicted shadow"
        np.testing.assert_allclose(col[outside], free_col[outside], rtol=1e-5)
        columns_with_edge += bool(inside.any() and outside.any())
    assert columns_with_edge == setup.scene.size, "every shadow should fall partly on the wall"


def test_top_left_scene_pixel_lights_the_wall_where_geometry_says() -> None:
    """Scene row 0, column 0 (top, largest x) alone: its shadow and its brightest pixel.

    The source is the patch with the largest z and the largest x (a viewer at
    the wall facing the scene has +x on the left). A plate casts a shadow
    whose position on the wall follows from similar triangles; flipping any
    axis (scene rows or columns, measurement rows or columns) moves the
    shadow elsewhere or off the wall.
    """
    setup = small_setup(
        wall=(24, 24), scene=(5, 6), subsamples=1, parts=[OccluderPart.plate(0.05, 0.05)]
    )
    d = setup.wall.distance
    sx, sz = patch_centre(setup, 0, 0)
    assert sx > np.mean(setup.scene.x_range) and sz > np.mean(setup.scene.z_range)
    y0 = 0.55
    # plate placed on the line from the source to wall point (0.70, 0.25), as its centre
    x0 = sx + (0.70 - sx) * y0 / d - 0.025
    z0 = sz + (0.25 - sz) * y0 / d - 0.025
    scene = np.zeros((5, 6, 3))
    scene[0, 0] = 1.0
    capture = simulate_capture(
        setup,
        scene,
        (x0, y0, z0),
        model=CaptureModel(photons=np.inf, fine=1, wall_oversample=1, visibility="rays"),
    )
    assert capture.shape == (24, 24, 3)
    image = capture[:, :, 0]

    wx, wz = wall_pixel_centres(setup)
    cx = sx + (wx - sx) * y0 / d
    cz = sz + (wz - sz) * y0 / d
    dark = (cx > x0) & (cx < x0 + 0.05) & (cz > z0) & (cz < z0 + 0.05)
    assert 4 <= dark.sum() <= 60
    np.testing.assert_array_equal(image == 0, dark)
    # centred near wall point (0.70, 0.25): column index grows with x, row index with −z
    rows, cols = np.nonzero(dark)
    (wx0, wx1), (wz0, wz1) = setup.wall.x_range, setup.wall.z_range
    assert abs(cols.mean() - ((0.70 - wx0) / (wx1 - wx0) * 24 - 0.5)) < 1.0
    assert abs(rows.mean() - ((wz1 - 0.25) / (wz1 - wz0) * 24 - 0.5)) < 1.0
    # brightest pixel: the wall pixel nearest to the source in (x, z)
    lit = np.where(dark, 0, image)
    r_peak, c_peak = np.unravel_index(np.argmax(lit), lit.shape)
    assert c_peak == np.argmin(np.abs(wx[0] - sx)) == 0
    assert r_peak == np.argmin(np.abs(wz[:, 0] - sz))
    assert r_peak < 4  # near the top: the source is at the top of the scene


# ------------------------------------------------- area and subsample scaling


def test_splitting_patches_preserves_the_integral() -> None:
    """(3, 4) patches × 4² samples ≡ (6, 8) patches × 2² samples summed over 2×2 blocks.

    Both use the same sample points, so A must agree block for block, with
    the occluder in place: A is area-weighted, not a per-sample sum or mean.
    """
    coarse = small_setup(wall=(16, 16), scene=(3, 4), subsamples=4)
    fine = small_setup(wall=(16, 16), scene=(6, 8), subsamples=2)
    a_coarse = TransportModel(coarse).matrix(TRUE_POSITION)
    a_fine = TransportModel(fine).matrix(TRUE_POSITION).reshape(-1, 3, 2, 4, 2).sum(axis=(2, 4))
    assert np.mean(a_coarse < free_transport(coarse) * 0.999) > 0.02  # shadows present
    assert relative_error(a_fine.reshape(a_coarse.shape), a_coarse) < 1e-5


@pytest.mark.parametrize(("sx", "sz", "ratio"), [(2, 2, 4.0), (3, 1, 3.0), (1, 0.5, 0.5)])
def test_a_scales_linearly_with_patch_area(sx: float, sz: float, ratio: float) -> None:
    """A small patch grown by (sx, sz) about its centre: A grows by sx·sz."""
    base = small_setup(wall=(16, 16), parts=[TINY_FAR_PLATE])
    cx, cz, half = 0.25, 0.3, 0.001

    def column(kx: float, kz: float) -> np.ndarray:
        s = with_scene(
            base, (cx - kx * half, cx + kx * half), (cz - kz * half, cz + kz * half), (1, 1), 3
        )
        return TransportModel(s).matrix(FAR_AWAY)[:, 0].astype(np.float64)

    np.testing.assert_allclose(column(sx, sz) / column(1, 1), ratio, rtol=2e-4)


def exact_rectangle_integral(setup: Setup) -> np.ndarray:
    """∫∫ D²/r⁴ over the (single) scene patch, per wall pixel, in closed form."""
    d = setup.wall.distance

    def corner(x, z):  # ∫_0^x ∫_0^z D² / (D² + u² + v²)² dv du
        a, b = x / d, z / d
        return 0.5 * (
            a / np.sqrt(1 + a * a) * np.arctan(b / np.sqrt(1 + a * a))
            + b / np.sqrt(1 + b * b) * np.arctan(a / np.sqrt(1 + b * b))
        )

    wx, wz = wall_pixel_centres(setup)
    (x0, x1), (z0, z1) = setup.scene.x_range, setup.scene.z_range
    return (
        corner(x1 - wx, z1 - wz)
        - corner(x0 - wx, z1 - wz)
        - corner(x1 - wx, z0 - wz)
        + corner(x0 - wx, z0 - wz)
    ).ravel()


def test_a_converges_to_the_exact_integral_as_subsamples_grow() -> None:
    """One 20 cm × 15 cm patch: the midpoint rule converges (≈ 4× per doubling of S)."""
    base = small_setup(wall=(16, 16), parts=[TINY_FAR_PLATE], falloff=(0.0, 0.0))
    errors = []
    for s in (1, 2, 4, 8):
        setup = with_scene(base, (0.1, 0.3), (0.15, 0.3), (1, 1), s)
        exact = exact_rectangle_integral(setup)
        a = TransportModel(setup).matrix(FAR_AWAY)[:, 0]
        errors.append(relative_error(a, exact))
    assert errors[-1] < 2e-3, errors
    for coarse, finer in zip(errors, errors[1:], strict=False):
        assert finer < coarse / 3, errors


# ------------------------------------------------------------ shift property


def shifted_visibility(setup: Setup, position, h: int, v: int, *, wall_y: bool = True):
    """Visible fractions V = A/A_free at p and at p shifted for an (h, v)-pixel shift.

    The shift is Δ = (h·W·(D − y)/D, 0, v·H·(D − y)/D) in the project frame
    (y = distance from the scene plane). The paper writes (p_o)_y there, but
    its frame has the scene at y = D, so its y is the occluder-to-wall
    distance, D − y here (the published code agrees: its shift is W/scale
    with scale = D/(D − y)); ``wall_y=False`` uses y instead (a negative
    control).

    Returns (V(p + Δ), V(p)), each shaped (M, rows, cols).
    """
    d = setup.wall.distance
    y = position[1]
    lever = (d - y) if wall_y else y
    shift = np.array(
        [h * setup.scene.patch_width * lever / d, 0.0, v * setup.scene.patch_height * lever / d]
    )
    model = TransportModel(setup, visibility="rays")
    free = free_transport(setup)
    rows, cols = setup.scene.shape
    v0 = (model.matrix(position) / free).reshape(-1, rows, cols)
    v1 = (model.matrix(np.asarray(position) + shift) / free).reshape(-1, rows, cols)
    return v1, v0


def corresponding(v_new, v_old, h: int, v: int):
    """Columns of A(p + Δ) and the columns of A(p) they should equal.

    Moving the occluder by +Δx hides, from each wall pixel, what lay δ = h·W
    further towards −x, i.e. h scene columns further right (column 0 is the
    largest x); +Δz likewise maps to v rows further down (row 0 is the top).
    So scene pixel (r, c) under A(p + Δ) sees what (r + v, c + h) saw under A(p).
    """
    _, rows, cols = v_old.shape
    r_new = slice(max(0, -v), rows - max(0, v))
    c_new = slice(max(0, -h), cols - max(0, h))
    r_old = slice(max(0, v), rows + min(0, v))
    c_old = slice(max(0, h), cols + min(0, h))
    return v_new[:, r_new, c_new], v_old[:, r_old, c_old], v_old[:, r_new, c_new]


SHIFTS = [(2, 0), (0, -2), (1, 2), (-3, 1)]


@pytest.mark.parametrize(("h", "v"), SHIFTS)
def test_occluder_shift_moves_the_shadow_by_whole_scene_pixels(h: int, v: int) -> None:
    """One sample per patch: the shifted visibility is exactly the column-shifted one."""
    setup = small_setup(wall=(24, 24), scene=(8, 8), subsamples=1)
    new, old, unshifted = corresponding(*shifted_visibility(setup, TRUE_POSITION, h, v), h, v)
    assert np.mean(old < 0.5) > 0.02  # some shadow on the compared columns
    np.testing.assert_allclose(new, old, atol=1e-5)
    assert np.max(np.abs(new - unshifted)) > 0.5  # the correspondence is not trivial
    # negative control: the same shift measured with y (not D − y) does not line up
    new_bad, old_bad, _ = corresponding(
        *shifted_visibility(setup, TRUE_POSITION, h, v, wall_y=False), h, v
    )
    assert np.max(np.abs(new_bad - old_bad)) > 0.5


@pytest.mark.parametrize(("h", "v"), SHIFTS[:2])
def test_occluder_shift_with_subsampled_patches(h: int, v: int) -> None:
    """With 3×3 samples the correspondence holds to within the weights' variation."""
    setup = small_setup(wall=(24, 24), scene=(8, 8), subsamples=3)
    new, old, unshifted = corresponding(*shifted_visibility(setup, TRUE_POSITION, h, v), h, v)
    assert np.max(np.abs(new - old)) < 0.02
    assert np.max(np.abs(new - unshifted)) > 0.3


def test_shadow_oracle_agrees_on_shift() -> None:
    """The oracle obeys the same shift (guards against a kernel-only convention)."""
    setup = small_setup(wall=(16, 16), scene=(6, 6), subsamples=1)
    d, y = setup.wall.distance, TRUE_POSITION[1]
    p = np.array(TRUE_POSITION)
    q = p + [2 * setup.scene.patch_width * (d - y) / d, 0, 0]
    free = free_transport(setup)
    v0 = (oracle_transport(setup, p) / free).reshape(-1, 6, 6)
    v1 = (oracle_transport(setup, q) / free).reshape(-1, 6, 6)
    np.testing.assert_allclose(v1[:, :, :4], v0[:, :, 2:], atol=1e-9)
    assert np.max(np.abs(v1[:, :, :4] - v0[:, :, :4])) > 0.5
