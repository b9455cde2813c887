"""The OpenCL transport kernel against the float64 NumPy oracle.

The issue's criterion: max |A_kernel − A_oracle| / max |A_oracle| ≤ 1e-4 on
randomized geometries. One sample classified differently (shadowed in one
implementation, lit in the other) changes an entry by about 1/L of a patch's
value, far above 1e-4 on these small grids, so every case below also checks
that the geometry really casts a shadow (a comparison of two unshadowed
matrices would test nothing but the D²/r⁴ weights).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import (
    CHAIR_BOXES,
    TRUE_POSITION,
    free_transport,
    relative_error,
    small_setup,
    wall_pixel_centres,
)
from periscope.engine.model import transport as transport_module
from periscope.engine.model.geometry import OccluderPart
from periscope.engine.model.grids import SceneGrid, WallGrid
from periscope.engine.model.oracle import (
    oracle_area_transport,
    oracle_coverage_transport,
    oracle_transport,
)
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel

TOL = 1e-4


def shadow_fraction(setup: Setup, a_oracle: np.ndarray) -> float:
    """Fraction of entries of A that the occluder darkens by more than 0.1 %."""
    free = free_transport(setup)
    return float(np.mean(a_oracle < free * (1 - 1e-3)))


def check_against_oracle(setup: Setup, position, *, min_shadow: float = 0.005) -> np.ndarray:
    a_kernel = TransportModel(setup, visibility="rays").matrix(position)
    a_oracle = oracle_transport(setup, position)
    assert a_kernel.shape == a_oracle.shape == (setup.wall.size, setup.scene.size)
    assert a_kernel.dtype == np.float32
    assert np.all(np.isfinite(a_kernel))
    frac = shadow_fraction(setup, a_oracle)
    assert frac >= min_shadow, f"the occluder barely casts a shadow ({frac:.4f}): vacuous case"
    err = relative_error(a_kernel, a_oracle)
    assert err <= TOL, f"kernel vs oracle: relative error {err:.2e} > {TOL}"
    return a_oracle


def anchor_in_cone(setup: Setup, rng: np.random.Generator, extent) -> np.ndarray:
    """An anchor that puts a part of ``extent`` (x, y, z) on a random scene–wall ray."""
    d = setup.wall.distance
    sx = rng.uniform(*setup.scene.x_range)
    sz = rng.uniform(*setup.scene.z_range)
    wx = rng.uniform(*setup.wall.x_range)
    wz = rng.uniform(*setup.wall.z_range)
    y = rng.uniform(0.25, 0.75) * d
    t = y / d
    centre = np.array([sx + t * (wx - sx), y, sz + t * (wz - sz)])
    return centre - 0.5 * np.asarray(extent, dtype=np.float64)


# ------------------------------------------------------------------ plates


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("stand", [False, True])
def test_random_plates(seed: int, stand: bool) -> None:
    rng = np.random.default_rng(100 + seed)
    w, h = rng.uniform(0.03, 0.12, 2)
    part = OccluderPart.plate(w, h, stand_width=rng.uniform(0.004, 0.02) if stand else 0.0)
    setup = small_setup(parts=[part])
    pos = anchor_in_cone(setup, rng, (w, 0.0, h))
    check_against_oracle(setup, pos)


def test_preset_plate_at_true_position() -> None:
    check_against_oracle(small_setup(), TRUE_POSITION)


def test_stand_casts_its_own_shadow() -> None:
    """The stand is part of the geometry: removing it changes A (and both agree)."""
    with_stand = small_setup(
        wall=(20, 20), parts=[OccluderPart.plate(0.077, 0.075, stand_width=0.02)]
    )
    without = small_setup(wall=(20, 20), parts=[OccluderPart.plate(0.077, 0.075)])
    a = check_against_oracle(with_stand, TRUE_POSITION)
    b = oracle_transport(without, TRUE_POSITION)
    assert np.mean(a < b * (1 - 1e-3)) > 0.005


# ------------------------------------------------------------------- boxes


@pytest.mark.parametrize("seed", range(4))
def test_random_boxes(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    size = (rng.uniform(0.02, 0.1), rng.uniform(0.01, 0.2), rng.uniform(0.02, 0.1))
    stand = 0.0 if seed % 2 else 0.01
    setup = small_setup(parts=[OccluderPart.box(size, stand_width=stand)])
    check_against_oracle(setup, anchor_in_cone(setup, rng, size))


# ----------------------------------------------------- random triangle meshes


def random_mesh(rng: np.random.Generator, n_tris: int, extent: float) -> np.ndarray:
    """``n_tris`` random triangles inside a cube of side ``extent``."""
    return rng.uniform(0.0, extent, size=(n_tris, 3, 3))


@pytest.mark.parametrize("seed", range(5))
def test_random_triangle_meshes(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    extent = rng.uniform(0.05, 0.15)
    tris = random_mesh(rng, int(rng.integers(3, 25)), extent)
    setup = small_setup(parts=[OccluderPart.mesh(tris)])
    check_against_oracle(setup, anchor_in_cone(setup, rng, (extent,) * 3))


@pytest.mark.parametrize("seed", range(3))
def test_multiple_parts(seed: int) -> None:
    rng = np.random.default_rng(400 + seed)
    parts = [
        OccluderPart.plate(0.05, 0.04, stand_width=0.006),
        OccluderPart.box((0.03, 0.05, 0.02), offset=rng.uniform(-0.08, 0.08, 3)),
        OccluderPart.mesh(random_mesh(rng, 6, 0.05), offset=rng.uniform(-0.08, 0.08, 3)),
    ]
    setup = small_setup(parts=parts)
    pos = anchor_in_cone(setup, rng, (0.05, 0.0, 0.04))
    pos[2] = max(pos[2], 0.1)  # keep the box above the floor
    check_against_oracle(setup, pos)


# ------------------------------------------ many samples per patch (S >= 6)
#
# From S = 6 the kernel ends a patch at a triangle covering its four corner
# samples and tests a partial triangle's bounding box of samples only.


@pytest.mark.parametrize("subsamples", [6, 7, 8])
@pytest.mark.parametrize("seed", range(2))
def test_many_samples_per_patch(seed: int, subsamples: int) -> None:
    rng = np.random.default_rng(700 + 10 * subsamples + seed)
    extent = rng.uniform(0.05, 0.15)
    parts = [
        OccluderPart.mesh(random_mesh(rng, int(rng.integers(8, 40)), extent)),
        OccluderPart.box((0.04, 0.03, 0.05), offset=rng.uniform(-0.05, 0.05, 3)),
    ]
    setup = small_setup(wall=(12, 14), scene=(5, 6), subsamples=subsamples, parts=parts)
    check_against_oracle(setup, anchor_in_cone(setup, rng, (extent,) * 3))


def test_patches_covered_by_one_triangle_are_dark() -> None:
    """A plate far wider than the cone at S = 8: whole patches shadowed by one triangle."""
    setup = small_setup(parts=[OccluderPart.plate(2.0, 0.08)], subsamples=8)
    a = check_against_oracle(setup, (-0.5, 0.5, 0.22))
    assert np.mean(a == 0) > 0.05


# ----------------------------------------------- partly outside the field of view


@pytest.mark.parametrize("corner", [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_occluder_partly_outside_field_of_view(corner: tuple[int, int]) -> None:
    """A plate on the ray towards a corner of the field of view: its shadow is cut off."""
    setup = small_setup(wall=(20, 16), parts=[OccluderPart.plate(0.08, 0.08)])
    d = setup.wall.distance
    wx = setup.wall.x_range[corner[0]]
    wz = setup.wall.z_range[corner[1]]
    sx, sz = np.mean(setup.scene.x_range), np.mean(setup.scene.z_range)
    y = 0.5 * d
    pos = (sx + 0.5 * (wx - sx) - 0.04, y, sz + 0.5 * (wz - sz) - 0.04)
    a = check_against_oracle(setup, pos)
    shadowed = (a < free_transport(setup) * (1 - 1e-3)).reshape(*setup.wall.shape, -1)
    per_pixel = shadowed.any(axis=2)
    edge_col = 0 if corner[0] == 0 else -1
    edge_row = -1 if corner[1] == 0 else 0  # row 0 is the top (largest z)
    assert per_pixel[:, edge_col].any() and per_pixel[edge_row, :].any()
    assert not per_pixel.all(), "shadow should be cut off by the field of view, not cover it"


def test_plate_wider_than_the_light_cone() -> None:
    """A plate much wider than the cone between scene and wall (a horizontal band)."""
    setup = small_setup(parts=[OccluderPart.plate(2.0, 0.05)])
    check_against_oracle(setup, (-0.5, 0.5, 0.25))


# ------------------------------------------------------------- grazing rays


def facing_setup(parts, subsamples: int = 3) -> Setup:
    """Wall field of view overlapping the scene region in x: some rays nearly parallel to x = c."""
    base = small_setup(parts=parts, subsamples=subsamples)
    scene = SceneGrid((0.1, 0.4), (0.1, 0.4), (6, 7), subsamples)
    wall = WallGrid(1.03, (0.13, 0.43), (0.12, 0.42), (18, 16))
    return dataclasses.replace(base, scene=scene, wall=wall)


@pytest.mark.parametrize("seed", range(3))
def test_grazing_box_faces(seed: int) -> None:
    """Thin deep slabs: rays with scene x ≈ wall x run almost inside their x = const faces."""
    rng = np.random.default_rng(500 + seed)
    size = (rng.uniform(0.002, 0.01), rng.uniform(0.3, 0.6), rng.uniform(0.05, 0.2))
    setup = facing_setup([OccluderPart.box(size)])
    pos = (rng.uniform(0.15, 0.35), rng.uniform(0.1, 0.3), rng.uniform(0.12, 0.25))
    check_against_oracle(setup, pos, min_shadow=0.002)


@pytest.mark.parametrize("seed", range(3))
def test_grazing_thin_tilted_triangles(seed: int) -> None:
    """Long slivers whose planes nearly contain the rays (tilted ~1e-3 to 1e-2 rad)."""
    rng = np.random.default_rng(600 + seed)
    setup = small_setup(wall=(16, 16))
    d = setup.wall.distance
    tris = []
    for _ in range(8):
        p = np.array([rng.uniform(*setup.scene.x_range), 0.0, rng.uniform(*setup.scene.z_range)])
        w = np.array([rng.uniform(*setup.wall.x_range), d, rng.uniform(*setup.wall.z_range)])
        u = (w - p) / np.linalg.norm(w - p)
        side = np.cross(u, rng.normal(size=3))
        side /= np.linalg.norm(side)
        normal = np.cross(u, side)
        tilt = rng.uniform(1e-3, 1e-2)
        a = p + rng.uniform(0.3, 0.4) * (w - p)
        b = a + 0.25 * u
        c = a + 0.1 * u + 0.04 * side + 0.04 * tilt * normal
        tris.append([a, b, c])
    triangles = np.asarray(tris)
    anchor = triangles.reshape(-1, 3).min(axis=0)
    part = OccluderPart.mesh(triangles - anchor)
    setup = dataclasses.replace(setup, occluder=dataclasses.replace(setup.occluder, parts=(part,)))
    check_against_oracle(setup, anchor, min_shadow=0.002)


def test_chair_like_mesh_across_grids() -> None:
    """A 3-D occluder (seat, back, legs, cross bar) on a non-square wall and scene."""
    boxes = [*CHAIR_BOXES, ((0.0, 0.02, 0.02), (0.06, 0.004, 0.004))]  # and a cross bar
    parts = [OccluderPart.box(size, offset=off) for off, size in boxes]
    setup = small_setup(wall=(18, 12), scene=(6, 4), subsamples=2, parts=parts)
    check_against_oracle(setup, (0.46, 0.55, 0.17))


# ------------------------------------------------------ emitter and grid shapes


def test_matlab_vertical_axis_switch() -> None:
    consistent = small_setup(wall=(16, 16))
    matlab = small_setup(wall=(16, 16), matlab_vertical_axis=True)
    a_matlab = check_against_oracle(matlab, TRUE_POSITION)
    a_consistent = oracle_transport(consistent, TRUE_POSITION)
    # the switch must change A noticeably (the wall's vertical axis is mirrored)
    assert relative_error(a_matlab, a_consistent) > 0.05


@pytest.mark.parametrize("falloff", [(0.0, 0.0), (20.0, 1.0), (5.0, 3.0)])
def test_falloff_exponents(falloff: tuple[float, float]) -> None:
    setup = small_setup(wall=(16, 16), falloff=falloff)
    check_against_oracle(setup, TRUE_POSITION)


@pytest.mark.parametrize(
    ("wall", "scene", "subsamples"),
    [((24, 16), (8, 5), 2), ((16, 24), (5, 8), 4), ((17, 19), (7, 6), 1)],
)
def test_non_square_grids(wall, scene, subsamples) -> None:
    setup = small_setup(wall=wall, scene=scene, subsamples=subsamples)
    check_against_oracle(setup, TRUE_POSITION)


def test_kernel_orderings_match_the_documented_grids() -> None:
    """A single column of A: shadowed wall pixels form the plate's projected rectangle.

    Independent of the oracle: the wall pixels darkened for scene patch (0, 0)
    are those whose ray to that patch's (single) sample crosses the plate.
    """
    setup = small_setup(
        wall=(20, 24), scene=(5, 6), subsamples=1, parts=[OccluderPart.plate(0.1, 0.1)]
    )
    pos = np.array([0.5, 0.55, 0.2])
    a = TransportModel(setup, visibility="rays").matrix(pos).reshape(*setup.wall.shape, -1)
    d = setup.wall.distance
    w, h = setup.scene.patch_width, setup.scene.patch_height
    px, pz = setup.scene.x_range[1] - w / 2, setup.scene.z_range[1] - h / 2  # row 0, col 0
    wx, wz = wall_pixel_centres(setup)
    t = pos[1] / d
    cross_x = px + t * (wx - px)
    cross_z = pz + t * (wz - pz)
    inside = (
        (cross_x > pos[0])
        & (cross_x < pos[0] + 0.1)
        & (cross_z > pos[2])
        & (cross_z < pos[2] + 0.1)
    )
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(a[:, :, 0] == 0, inside)


# ------------------------------------------------------------- batching


@pytest.mark.parametrize("visibility", ["rays", "area", "coverage"])
def test_batched_matrices_equal_single_evaluations(visibility: str) -> None:
    setup = small_setup(wall=(16, 16))
    model = TransportModel(setup, visibility=visibility)
    oracle = {
        "rays": oracle_transport,
        "area": oracle_area_transport,
        "coverage": oracle_coverage_transport,
    }[visibility]
    rng = np.random.default_rng(7)
    positions = np.array(TRUE_POSITION) + rng.uniform(-0.05, 0.05, size=(5, 3))
    batch = model.matrices(positions)
    assert batch.shape == (5, setup.wall.size, setup.scene.size) and batch.dtype == np.float32
    for p, a in zip(positions, batch, strict=True):
        np.testing.assert_array_equal(a, model.matrix(p))
    # and the batch is not five copies of one matrix
    assert relative_error(batch[0], batch[1]) > 1e-3
    assert relative_error(batch[2], oracle(setup, positions[2])) <= TOL


@pytest.mark.parametrize("visibility", ["rays", "area", "coverage"])
def test_batches_split_across_launches(monkeypatch: pytest.MonkeyPatch, visibility: str) -> None:
    """Batches larger than one launch's output budget are split, with progress reports."""
    setup = small_setup(wall=(16, 16))
    model = TransportModel(setup, visibility=visibility)
    m, n = model.shape
    positions = np.array(TRUE_POSITION) + np.linspace(-0.04, 0.04, 5)[:, None] * [1, 0.5, 1]
    whole = model.matrices(positions)
    monkeypatch.setattr(transport_module, "MAX_LAUNCH_BYTES", 4 * m * n * 2)  # two per launch
    calls: list[tuple[int, int]] = []
    split = model.matrices(positions, progress=lambda done, total: calls.append((done, total)))
    np.testing.assert_array_equal(split, whole)
    assert calls == [(2, 5), (4, 5), (5, 5)]


@pytest.mark.parametrize("visibility", ["rays", "area", "coverage"])
def test_model_reuse_does_not_leak_between_calls(visibility: str) -> None:
    """Evaluating other positions in between does not change A at a given position."""
    setup = small_setup(wall=(16, 16))
    model = TransportModel(setup, visibility=visibility)
    first = model.matrix(TRUE_POSITION)
    model.matrices([(0.3, 0.4, 0.15), (0.5, 0.7, 0.25)])
    np.testing.assert_array_equal(model.matrix(TRUE_POSITION), first)
