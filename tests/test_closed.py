"""Walls between touching solids dropped (engine/model/closed.py): closed surfaces, same shadow.

The winding number is checked against point-in-box tests in NumPy; the
dropping against meshes where it must not happen (a plate listed twice, a
listed-twice square outside the solid, a triangle listed three times, voxels
that touch along an edge only); and the coverage kernel on the closed
remainder against the polygon oracle on the original triangles.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import small_setup
from periscope.engine.model import closed
from periscope.engine.model.closed import (
    closed_surface_orientation,
    drop_interior_faces,
    surface_components,
    winding_numbers,
)
from periscope.engine.model.geometry import OccluderPart
from test_coplanar import voxel_soup
from test_transport_mesh import check_coverage

SIZE = (0.02, 0.015, 0.015)


def test_winding_number_is_one_inside_a_closed_box_and_zero_outside(monkeypatch) -> None:
    rng = np.random.default_rng(31)
    box = OccluderPart.box((0.3, 0.2, 0.1)).local_triangles
    signs = closed_surface_orientation(box)
    assert signs is not None
    points = rng.uniform(-0.1, 0.4, size=(400, 3))
    inside = np.all((points > 0) & (points < [0.3, 0.2, 0.1]), axis=1)
    w = winding_numbers(box, signs, points)
    assert inside.any() and (~inside).any()
    # ±1 inside (one orientation of the two), 0 outside, integers off the surface
    assert np.allclose(np.abs(w[inside]), 1.0, atol=1e-9)
    assert np.allclose(w[~inside], 0.0, atol=1e-9)
    assert len(np.unique(np.sign(w[inside]))) == 1
    # the same in chunks of a few points (the memory bound of large meshes)
    monkeypatch.setattr(closed, "WINDING_CHUNK", 5 * len(box))
    assert np.allclose(winding_numbers(box, signs, points), w, atol=1e-12)


def test_surface_components_count_separate_solids() -> None:
    a = OccluderPart.box((0.1, 0.1, 0.1)).local_triangles
    b = a + [0.5, 0.0, 0.0]
    labels = surface_components(np.concatenate([a, b]))
    assert len(np.unique(labels)) == 2 and len(np.unique(labels[:12])) == 1


def test_the_walls_of_a_voxel_pi_are_dropped_and_the_rest_is_closed() -> None:
    rng = np.random.default_rng(2301)
    voxels = [(0, 0, z) for z in range(3)] + [(2, 0, z) for z in range(3)]
    voxels += [(x, 0, 3) for x in range(3)]
    soup = voxel_soup(rng, voxels, SIZE)
    dropped = drop_interior_faces(soup)
    assert dropped is not None
    rest, signs = dropped
    # eight walls between neighbours, two triangles each, listed by both voxels
    assert len(rest) == 9 * 12 - 8 * 2 * 2
    assert np.array_equal(signs, closed_surface_orientation(rest))
    # every removed triangle's centroid lies inside the remaining surface
    kept = {tuple(sorted(map(tuple, t))) for t in rest.round(12)}
    removed = np.array([t for t in soup.round(12) if tuple(sorted(map(tuple, t))) not in kept])
    assert len(removed) == 32
    assert np.allclose(np.abs(winding_numbers(rest, signs, removed.mean(axis=1))), 1.0)


def test_what_is_not_a_wall_between_solids_is_kept() -> None:
    rng = np.random.default_rng(2302)
    square = OccluderPart.plate(0.1, 0.1).local_triangles
    cube = OccluderPart.box((0.05, 0.05, 0.05)).local_triangles
    # a plate listed twice: nothing would remain
    assert drop_interior_faces(np.concatenate([square, square])) is None
    # a square listed twice outside a closed cube: not enclosed
    outside = square + [0.2, 0.0, 0.0]
    assert drop_interior_faces(np.concatenate([cube, outside, outside[:, ::-1]])) is None
    # the same square inside the cube: enclosed, dropped
    inside = 0.2 * square + [0.01, 0.02, 0.01]
    dropped = drop_interior_faces(np.concatenate([cube, inside, inside]))
    assert dropped is not None and len(dropped[0]) == 12
    # a triangle listed three times
    assert drop_interior_faces(np.concatenate([cube, inside[:1], inside[:1], inside[:1]])) is None
    # no coincident pairs at all
    assert drop_interior_faces(cube) is None
    # voxels touching along an edge only: the rest is not a closed surface
    diagonal = voxel_soup(rng, [(0, 0, 0), (1, 0, 1), (1, 0, 0)], SIZE)
    assert drop_interior_faces(diagonal) is not None  # (0,0,0)-(1,0,0) and (1,0,0)-(1,0,1)
    edge_only = voxel_soup(rng, [(0, 0, 0), (1, 0, 1)], SIZE)
    assert drop_interior_faces(edge_only) is None


@pytest.mark.parametrize("seed", range(2))
def test_a_voxel_model_casts_the_oracles_shadow_from_its_closed_surface(seed: int) -> None:
    rng = np.random.default_rng(2310 + seed)
    # a random connected blob of voxels in a 4 x 2 x 4 block
    occupied = {(0, 0, 0)}
    while len(occupied) < 10:
        x, y, z = list(occupied)[int(rng.integers(len(occupied)))]
        step = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
        dx, dy, dz = step[int(rng.integers(6))]
        v = (x + dx, y + dy, z + dz)
        if 0 <= v[0] < 4 and 0 <= v[1] < 2 and 0 <= v[2] < 4:
            occupied.add(v)
    soup = voxel_soup(rng, sorted(occupied), SIZE)
    part = OccluderPart.mesh(soup)
    merged, signs = part.shadow_mesh
    closed = drop_interior_faces(soup)
    # these seeds' blobs touch face to face only: closed once the walls go
    assert closed is not None
    assert np.all(signs == 1) and len(merged) < len(closed[0])
    setup = small_setup(wall=(16, 14), scene=(6, 7), subsamples=3, parts=[part])
    check_coverage(setup, (0.44, 0.55, 0.18))
