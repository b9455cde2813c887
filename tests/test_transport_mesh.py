"""The exact-coverage kernel for meshes against its polygon oracle, the rays and the plate.

``kernels/transport_mesh.cl`` integrates the visibility of any triangle mesh
over each cell exactly (a sweep over the z-events of the union of the
triangles' shadows). It is checked against :func:`oracle_coverage_transport`,
which unions the projected triangles and intersects them with every cell as
polygons in float64 (Shapely/GEOS: nothing in common with the kernel's
sweep), on random soups, closed solids and open sheets, partly outside the
field of view, grazing, on meshes that overflow the kernel's capacities;
against the area kernel on a plate given as a mesh; and for the property
it exists for: A(p_o) is continuous in the position.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import CHAIR_BOXES, TRUE_POSITION, free_transport, relative_error, small_setup
from periscope.engine.errors import InputError
from periscope.engine.model import transport as transport_module
from periscope.engine.model.adjacency import edge_list
from periscope.engine.model.geometry import (
    OccluderPart,
    closed_surface_orientation,
    rectangle_xz,
)
from periscope.engine.model.oracle import oracle_coverage_transport
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import (
    TransportModel,
    distinct_triangles,
)

#: float32 arithmetic relative to the patch centre; measured 3e-7 to 6e-7
TOL = 1e-5


def check_coverage(setup: Setup, position, *, min_shadow: float = 0.005) -> np.ndarray:
    a = TransportModel(setup, visibility="coverage").matrix(position)
    o = oracle_coverage_transport(setup, position)
    assert a.shape == o.shape == (setup.wall.size, setup.scene.size) and a.dtype == np.float32
    shadowed = float(np.mean(o < free_transport(setup) * (1 - 1e-3)))
    assert shadowed >= min_shadow, f"the occluder barely casts a shadow ({shadowed:.4f})"
    err = relative_error(a, o)
    assert err <= TOL, f"coverage kernel vs polygon oracle: relative error {err:.2e}"
    return o


def rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def tetrahedra(rng: np.random.Generator, count: int, extent: float) -> np.ndarray:
    """``count`` random closed tetrahedra (4 triangles each) inside a cube of side ``extent``."""
    tris = []
    for _ in range(count):
        v = rng.uniform(0.0, extent, size=(4, 3))
        tris += [v[[0, 1, 2]], v[[0, 3, 1]], v[[1, 3, 2]], v[[2, 3, 0]]]
    return np.asarray(tris)


@pytest.mark.parametrize("seed", range(3))
def test_random_triangle_soups(seed: int) -> None:
    rng = np.random.default_rng(900 + seed)
    extent = rng.uniform(0.05, 0.15)
    tris = rng.uniform(0.0, extent, size=(int(rng.integers(3, 30)), 3, 3))
    setup = small_setup(parts=[OccluderPart.mesh(tris)], subsamples=int(rng.integers(1, 6)))
    check_coverage(setup, np.array([0.45, 0.5, 0.2]) - extent / 2)


@pytest.mark.parametrize("seed", range(2))
def test_rotated_boxes_and_tetrahedra(seed: int) -> None:
    """Closed solids: overlapping front and back faces, shared and folded edges."""
    rng = np.random.default_rng(950 + seed)
    box = OccluderPart.box((0.05, 0.04, 0.06)).local_triangles @ rotation(rng).T
    parts = [
        OccluderPart.mesh(box - box.reshape(-1, 3).min(0)),
        OccluderPart.mesh(tetrahedra(rng, 3, 0.06), offset=rng.uniform(-0.04, 0.04, 3)),
    ]
    setup = small_setup(wall=(14, 12), parts=parts, subsamples=int(rng.integers(2, 5)))
    check_coverage(setup, (0.42, rng.uniform(0.4, 0.6), 0.2))


def wavy_sheet(rng: np.random.Generator, n: int, size: float) -> np.ndarray:
    """An open sheet: an n × n grid over x, z, its depth y a random wave deep enough
    that it folds as seen from the wall (front and back faces, shared edges)."""
    u = np.linspace(0.0, size, n + 1)
    x, z = np.meshgrid(u, u, indexing="ij")
    k = rng.uniform(20, 40, size=2)
    y = 0.5 * size * np.sin(k[0] * x + rng.uniform(0, 6)) * np.cos(k[1] * z) + size
    v = np.stack([x, y, z], axis=-1)
    quads = [
        (v[i, j], v[i + 1, j], v[i + 1, j + 1], v[i, j + 1]) for i in range(n) for j in range(n)
    ]
    return np.asarray([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


@pytest.mark.parametrize("seed", range(2))
def test_open_sheets_folded_and_with_holes(seed: int) -> None:
    """Shared edges between front- and back-facing triangles of an open surface.

    Its outline is its border and its silhouette folds; a closed box with
    triangles taken out is an open surface too (holes where they were).
    """
    rng = np.random.default_rng(1050 + seed)
    sheet = wavy_sheet(rng, 6, 0.06)
    box = OccluderPart.box((0.05, 0.04, 0.06)).local_triangles @ rotation(rng).T
    holed = np.delete(box, rng.choice(12, size=2, replace=False), axis=0)
    parts = [
        OccluderPart.mesh(sheet),
        OccluderPart.mesh(holed - holed.reshape(-1, 3).min(0), offset=(0.07, 0.0, 0.0)),
    ]
    setup = small_setup(wall=(14, 12), parts=parts, subsamples=int(rng.integers(2, 5)))
    assert not np.any(setup.occluder.shadow_facing_signs())
    check_coverage(setup, (0.40, rng.uniform(0.4, 0.6), 0.2))


def test_chair_of_boxes_with_a_stand_on_a_non_square_grid() -> None:
    parts = [OccluderPart.box(size, offset=off) for off, size in CHAIR_BOXES]
    parts.append(OccluderPart.plate(0.03, 0.02, stand_width=0.01, offset=(0.08, 0.02, 0.05)))
    setup = small_setup(wall=(18, 12), scene=(6, 4), subsamples=3, parts=parts)
    check_coverage(setup, (0.46, 0.55, 0.17))


@pytest.mark.parametrize("corner", [(0, 0), (1, 1)])
def test_mesh_partly_outside_the_field_of_view(corner: tuple[int, int]) -> None:
    rng = np.random.default_rng(990 + corner[0])
    setup = small_setup(wall=(20, 16), parts=[OccluderPart.mesh(tetrahedra(rng, 4, 0.08))])
    d = setup.wall.distance
    wx, wz = setup.wall.x_range[corner[0]], setup.wall.z_range[corner[1]]
    sx, sz = np.mean(setup.scene.x_range), np.mean(setup.scene.z_range)
    check_coverage(setup, (sx + 0.5 * (wx - sx) - 0.04, 0.5 * d, sz + 0.5 * (wz - sz) - 0.04))


@pytest.mark.parametrize("seed", range(2))
def test_grazing_slivers_and_edge_on_faces(seed: int) -> None:
    """Triangles whose planes nearly contain the rays, and boxes seen edge-on."""
    rng = np.random.default_rng(1000 + seed)
    setup = small_setup(wall=(16, 16), subsamples=3)
    d = setup.wall.distance
    tris = []
    for _ in range(8):
        p = np.array([rng.uniform(*setup.scene.x_range), 0.0, rng.uniform(*setup.scene.z_range)])
        w = np.array([rng.uniform(*setup.wall.x_range), d, rng.uniform(*setup.wall.z_range)])
        u = (w - p) / np.linalg.norm(w - p)
        side = np.cross(u, rng.normal(size=3))
        side /= np.linalg.norm(side)
        a = p + rng.uniform(0.3, 0.4) * (w - p)
        tris.append([a, a + 0.25 * u, a + 0.1 * u + 0.04 * side + 1e-4 * np.cross(u, side)])
    triangles = np.asarray(tris)
    anchor = triangles.reshape(-1, 3).min(axis=0)
    parts = (
        OccluderPart.mesh(triangles - anchor),
        OccluderPart.box((0.004, 0.4, 0.1), offset=(0.25 - anchor[0], 0.1, 0.2 - anchor[2])),
    )
    setup = dataclasses.replace(setup, occluder=dataclasses.replace(setup.occluder, parts=parts))
    check_coverage(setup, anchor, min_shadow=0.002)


def test_plate_as_a_mesh_equals_the_exact_area_kernel() -> None:
    """Two kernels, one integral: a plate's two triangles (shared diagonal) in coverage."""
    plate = small_setup(parts=[OccluderPart.plate(0.077, 0.075)], subsamples=4)
    mesh = small_setup(
        parts=[OccluderPart.mesh(rectangle_xz(0.0, 0.077, 0.0, 0.075, 0.0))], subsamples=4
    )
    area = TransportModel(plate, visibility="area").matrix(TRUE_POSITION)
    coverage = TransportModel(mesh, visibility="coverage").matrix(TRUE_POSITION)
    assert TransportModel(mesh).visibility == "coverage"
    assert TransportModel(plate).visibility == "area"
    assert np.mean(area < free_transport(plate) * (1 - 1e-3)) > 0.01
    assert relative_error(coverage, area) <= TOL


def test_patches_inside_the_shadow_are_exactly_dark() -> None:
    """Patches inside one triangle's shadow, inside a union of several, inside a closed box: 0.

    The two halves lie in planes 1 mm apart (one plane's would be merged
    into one rectangle); the box's patches are dark through the kernel's
    interior test (no silhouette edge meets them), the others through the
    sweep.
    """
    big = rectangle_xz(0.0, 1.2, 0.0, 0.1, 0.0)
    split = np.concatenate(
        [rectangle_xz(0.0, 0.6, 0.0, 0.1, 0.0), rectangle_xz(0.6, 1.2, 0.0, 0.1, 0.001)]
    )
    box = OccluderPart.box((1.2, 0.05, 0.1)).local_triangles
    for tris in (big, split, box):
        setup = small_setup(parts=[OccluderPart.mesh(tris)], subsamples=3)
        a = TransportModel(setup, visibility="coverage").matrix((-0.3, 0.5, 0.2))
        o = oracle_coverage_transport(setup, (-0.3, 0.5, 0.2))
        dark = o <= 1e-9 * float(o.max())
        assert dark.mean() > 0.05
        assert np.all(a[dark] == 0.0)
        assert relative_error(a, o) <= TOL


@pytest.mark.parametrize(
    "capacity",
    [
        {"OUTLINE_CAP": 4},
        {"ROW_EDGE_CAP": 2},
        {"EDGE_CAP": 2},
        {"EVENT_CAP": 8},
        {"OUTLINE_CAP": 4, "ROW_EDGE_CAP": 2, "EDGE_CAP": 2, "EVENT_CAP": 8},
    ],
    ids=["outline", "row", "patch", "events", "all"],
)
def test_kernel_capacities_change_nothing(
    monkeypatch: pytest.MonkeyPatch, capacity: dict[str, int]
) -> None:
    """A soup of 160 small triangles and a closed box, with capacities set too small.

    Each overflowing launch is redone with the capacity grown to the count
    the kernel reported, so the rebuilds are at most one per capacity and
    one more for the events of patches whose edges did not fit at first,
    not one per doubling.
    """
    rng = np.random.default_rng(1100)
    centres = rng.uniform(0.0, 0.1, size=(160, 1, 3))
    tris = centres + rng.normal(scale=0.008, size=(160, 3, 3))
    tris -= tris.reshape(-1, 3).min(0)
    box = OccluderPart.box((0.05, 0.04, 0.06), offset=(0.1, 0.02, 0.0))
    setup = small_setup(wall=(8, 8), parts=[OccluderPart.mesh(tris), box], subsamples=2)
    reference = TransportModel(setup, visibility="coverage").matrix((0.4, 0.5, 0.2))
    monkeypatch.setattr(
        transport_module, "COVERAGE_CAPACITY", transport_module.COVERAGE_CAPACITY | capacity
    )
    model = TransportModel(setup, visibility="coverage")
    builds = []
    build = model._build_kernel
    monkeypatch.setattr(model, "_build_kernel", lambda: builds.append(1) or build())
    a = model.matrix((0.4, 0.5, 0.2))
    np.testing.assert_allclose(a, reference, rtol=0, atol=1e-6 * float(reference.max()))
    grown = {k for k, v in model._capacity.items() if k in capacity and v > capacity[k]}
    assert grown == set(capacity), model._capacity
    assert 1 <= len(builds) <= len(transport_module.NEEDED_CAPACITIES) + 1, len(builds)
    assert relative_error(a, oracle_coverage_transport(setup, (0.4, 0.5, 0.2))) <= TOL


def test_a_shadow_past_the_private_arrays_is_a_clear_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Capacities grow only to PRIVATE_CAP_MAX; past it the one-line InputError names it."""
    rng = np.random.default_rng(1100)
    tris = rng.uniform(0.0, 0.1, size=(60, 1, 3)) + rng.normal(scale=0.01, size=(60, 3, 3))
    setup = small_setup(wall=(6, 6), parts=[OccluderPart.mesh(tris)], subsamples=2)
    monkeypatch.setattr(transport_module, "PRIVATE_CAP_MAX", 8)
    monkeypatch.setattr(
        transport_module,
        "COVERAGE_CAPACITY",
        transport_module.COVERAGE_CAPACITY | {"EDGE_CAP": 4, "EVENT_CAP": 8},
    )
    with pytest.raises(InputError, match=r"entries of \w+_CAP .* more than the kernel's private"):
        TransportModel(setup, visibility="coverage").matrix((0.4, 0.5, 0.2))


def test_transport_is_continuous_in_the_position() -> None:
    """|A(p + δ) − A(p)| shrinks with δ for coverage, where point-sampled rays jump."""
    rng = np.random.default_rng(1200)
    setup = small_setup(wall=(12, 12), parts=[OccluderPart.mesh(tetrahedra(rng, 3, 0.06))])
    p = np.array([0.43, 0.5, 0.2])
    direction = np.array([1.0, 0.3, -0.6]) / np.linalg.norm([1.0, 0.3, -0.6])
    steps = [1e-4, 1e-5, 1e-6]

    def jumps(visibility: str) -> list[float]:
        model = TransportModel(setup, visibility=visibility)
        a0 = model.matrix(p)
        mats = model.matrices(p + np.outer(steps, direction))
        return [relative_error(a, a0) for a in mats]

    coverage = jumps("coverage")
    assert coverage[0] > 0
    assert coverage[1] < 0.2 * coverage[0] and coverage[2] < 0.2 * coverage[1] + 1e-6
    rays = jumps("rays")
    assert max(rays) > 20 * coverage[0]  # a sample changed sides: a jump


def test_coverage_at_4_cells_beats_rays_at_8_against_rays_at_32() -> None:
    """One integral: exact coverage on few cells is closer to it than point samples on more."""
    rng = np.random.default_rng(1300)
    base = small_setup(
        wall=(10, 10), scene=(4, 5), parts=[OccluderPart.mesh(tetrahedra(rng, 3, 0.07))]
    )

    def transport(s: int, visibility: str) -> np.ndarray:
        setup = base.with_subsamples(s)
        return TransportModel(setup, visibility=visibility).matrix((0.42, 0.5, 0.2))

    limit = transport(32, "rays")
    assert relative_error(transport(4, "coverage"), limit) < 0.5 * relative_error(
        transport(8, "rays"), limit
    )


def test_edge_list_pairs_each_edge_used_twice_once() -> None:
    rng = np.random.default_rng(1500)
    box = OccluderPart.box((0.05, 0.04, 0.06)).local_triangles
    tets = tetrahedra(rng, 2, 0.05) + 1.0  # apart from the box
    tris = np.concatenate([box, tets])
    edges = edge_list(tris)
    # closed solids: every edge used twice, listed once
    assert edges.shape == (3 * len(tris) // 2, 5) and np.all(edges[:, 2] >= 0)
    uses = {(t, e) for t, e, *_ in edges} | {(u, g) for _, _, u, g, _ in edges}
    assert uses == {(t, e) for t in range(len(tris)) for e in range(3)}
    for t, e, u, g, same in edges:
        a, b = tris[t, e], tris[t, (e + 1) % 3]
        expected = [a, b] if same == 1 else [b, a]
        np.testing.assert_array_equal([tris[u, g], tris[u, (g + 1) % 3]], expected)
        # within one surface: the box's 12, the tetrahedra's 4 each
        assert (t < 12) == (u < 12) and (t < 12 or (t - 12) // 4 == (u - 12) // 4)
    # oriented as the surface's orientation says, the two run an edge opposite ways
    facing = closed_surface_orientation(tris)
    assert facing is not None
    np.testing.assert_array_equal(edges[:, 4], -facing[edges[:, 0]] * facing[edges[:, 2]])
    # a triangle missing: the three edges it shared are listed alone
    assert np.sum(edge_list(box[:-1])[:, 2] == -1) == 3

    # a triangle's vertex order reversed: its three edges change direction
    def direction(mesh: np.ndarray) -> dict:
        return {
            frozenset((tuple(mesh[t, e]), tuple(mesh[t, (e + 1) % 3]))): same
            for t, e, _, _, same in edge_list(mesh)
        }

    flipped = tris.copy()
    flipped[0] = flipped[0, ::-1]
    before, after = direction(tris), direction(flipped)
    assert sum(before[k] != after[k] for k in before) == 3
    # an isolated triangle and an edge used three times: each use alone
    fan = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[1, 0, 0], [0, 0, 0], [0, 0, 1]]])
    fan = np.concatenate([fan, [[[0, 0, 0], [1, 0, 0], [0, -1, 0]]]]).astype(float)
    listed = edge_list(fan)
    assert len(listed) == 9 and np.all(listed[:, 2] == -1)


def test_distinct_triangles() -> None:
    rng = np.random.default_rng(1400)
    tris = rng.uniform(size=(50, 3, 3))
    flat = np.array([[[0, 0, 0], [1, 1, 1], [2, 2, 2]]], dtype=float)  # no area
    doubled = np.concatenate([tris, tris[:10, ::-1], flat])
    kept = distinct_triangles(doubled)
    np.testing.assert_array_equal(kept, np.arange(50))
