"""The exact-coverage kernel for meshes against its polygon oracle, the rays and the plate.

``kernels/transport_mesh.cl`` integrates the visibility of any triangle mesh
over each cell exactly (a sweep over the z-events of the union of the
triangles' shadows). It is checked against :func:`oracle_coverage_transport`,
which unions the projected triangles and intersects them with every cell as
polygons in float64 (Shapely/GEOS: nothing in common with the kernel's
sweep), on random soups and closed solids, partly outside the field of view,
grazing, on meshes that overflow the kernel's capacities and its culling
lists; against the area kernel on a plate given as a mesh; and for the
property it exists for: A(p_o) is continuous in the position.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import CHAIR_BOXES, TRUE_POSITION, free_transport, relative_error, small_setup
from periscope.engine.model import transport as transport_module
from periscope.engine.model.adjacency import edge_neighbours
from periscope.engine.model.geometry import (
    OccluderPart,
    closed_surface_orientation,
    rectangle_xz,
)
from periscope.engine.model.oracle import oracle_coverage_transport
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import (
    TransportModel,
    cluster_triangles,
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
        {"EDGE_CAP": 2, "LEFT_CAP": 1, "EVENT_CAP": 8},  # each overflows, redone
        {"ROW_CAP": 1, "BIN_CAP": 1},  # every row walks the clusters
    ],
    ids=["redo-past-capacity", "walk-past-lists"],
)
def test_kernel_capacities_and_culling_lists_change_nothing(
    monkeypatch: pytest.MonkeyPatch, capacity: dict[str, int]
) -> None:
    """A mesh of 160 small triangles in two groups, with capacities set too small."""
    rng = np.random.default_rng(1100)
    centres = rng.uniform(0.0, 0.1, size=(160, 1, 3))
    tris = centres + rng.normal(scale=0.008, size=(160, 3, 3))
    tris -= tris.reshape(-1, 3).min(0)
    setup = small_setup(wall=(8, 8), parts=[OccluderPart.mesh(tris)], subsamples=2)
    sized = TransportModel(setup, visibility="coverage")
    reference = sized.matrix((0.4, 0.5, 0.2))
    # the row's lists are sized to the mesh: 160 triangles binned, 20 clusters kept
    assert sized._capacity["BIN_CAP"] == 160 and sized._capacity["ROW_CAP"] == 32
    monkeypatch.setattr(
        transport_module, "COVERAGE_CAPACITY", transport_module.COVERAGE_CAPACITY | capacity
    )
    monkeypatch.setattr(
        transport_module,
        "LIST_CAP_MAX",
        {k: min(v, capacity.get(k, v)) for k, v in transport_module.LIST_CAP_MAX.items()},
    )
    model = TransportModel(setup, visibility="coverage")
    builds = []
    build = model._build_kernel
    monkeypatch.setattr(model, "_build_kernel", lambda: builds.append(1) or build())
    a = model.matrix((0.4, 0.5, 0.2))
    np.testing.assert_allclose(a, reference, rtol=0, atol=1e-6 * float(reference.max()))
    grown = {k: v for k, v in model._capacity.items() if k in capacity and v > capacity[k]}
    if "EDGE_CAP" in capacity:
        assert set(grown) == {"EDGE_CAP", "LEFT_CAP", "EVENT_CAP"}, model._capacity
        # the kernel reports what it needed: at most one rebuild per capacity
        # (events are counted once the edges fit), not one per doubling
        assert 1 <= len(builds) <= 3, (len(builds), model._capacity)
    else:
        assert not grown
    assert relative_error(a, oracle_coverage_transport(setup, (0.4, 0.5, 0.2))) <= TOL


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


def test_edge_neighbours_of_closed_surfaces_only() -> None:
    rng = np.random.default_rng(1500)
    box = OccluderPart.box((0.05, 0.04, 0.06)).local_triangles
    tets = tetrahedra(rng, 2, 0.05) + 1.0  # apart from the box
    tris = np.concatenate([box, tets])
    facing = closed_surface_orientation(tris)
    assert facing is not None
    nb = edge_neighbours(tris, facing)
    assert nb.shape == (len(tris), 3) and np.all(nb >= 0)
    for t in range(len(tris)):
        for e in range(3):
            u = nb[t, e]
            assert t in nb[u] and u != t
            # the two share the edge's end points
            edge = {tuple(tris[t, e]), tuple(tris[t, (e + 1) % 3])}
            assert edge <= {tuple(v) for v in tris[u]}
            # and stay within one surface: the box's 12, the tetrahedra's 4 each
            assert (t < 12) == (u < 12) and (t < 12 or (t - 12) // 4 == (u - 12) // 4)
    # a triangle missing: the three edges it shared lose their neighbour
    assert np.sum(edge_neighbours(box[:-1], facing[:11]) == -1) == 3
    # a mesh not declared closed (facing 0): no neighbours
    assert np.all(edge_neighbours(tris, np.zeros(len(tris), np.int8)) == -1)
    # a flipped triangle (an orientation that disagrees across its edges) loses them
    flipped = facing.copy()
    flipped[0] *= -1
    assert np.all(edge_neighbours(tris, flipped)[0] == -1)


def test_distinct_triangles_and_clusters() -> None:
    rng = np.random.default_rng(1400)
    tris = rng.uniform(size=(50, 3, 3))
    flat = np.array([[[0, 0, 0], [1, 1, 1], [2, 2, 2]]], dtype=float)  # no area
    doubled = np.concatenate([tris, tris[:10, ::-1], flat])
    kept = distinct_triangles(doubled)
    np.testing.assert_array_equal(kept, np.arange(50))
    order, cluster_start, group_start = cluster_triangles(tris, cluster_size=8, group_size=4)
    np.testing.assert_array_equal(np.sort(order), np.arange(50))
    assert cluster_start[0] == 0 and cluster_start[-1] == 50 and np.all(np.diff(cluster_start) > 0)
    assert group_start[-1] == len(cluster_start) - 1 and len(group_start) == 3
    # clusters are compact: their boxes are smaller than boxes of arbitrary runs
    centroids = tris[order].mean(1)
    spans = [
        np.ptp(centroids[a:b], 0).sum()
        for a, b in zip(cluster_start[:-1], cluster_start[1:], strict=True)
    ]
    shuffled = [
        np.ptp(tris.mean(1)[a:b], 0).sum()
        for a, b in zip(cluster_start[:-1], cluster_start[1:], strict=True)
    ]
    assert np.mean(spans) < 0.8 * np.mean(shuffled)
