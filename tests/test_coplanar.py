"""Each plane's triangles merged (engine/model/coplanar.py): the same union, the same shadow.

Checked without the library that merges them: points drawn in each plane
lie in an input triangle exactly when they lie in a merged one (barycentric
tests in NumPy); a closed surface keeps its orientation; and the coverage
kernel on a voxel soup and on a finely cut closed box (which it now sees
merged) agrees with the polygon oracle on the original triangles.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import small_setup
from periscope.engine.model.closed import closed_surface_orientation
from periscope.engine.model.coplanar import merge_coplanar_triangles
from periscope.engine.model.geometry import OccluderPart
from test_transport_mesh import check_coverage, rotation


def inside_any(points: np.ndarray, tris: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Whether each point (P, 3) lies in one of ``tris`` (T, 3, 3), in the plane of ``basis``."""
    p = points @ basis.T  # (P, 2)
    t = tris @ basis.T  # (T, 3, 2)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]

    def edge(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (v[None, :, 0] - u[None, :, 0]) * (p[:, None, 1] - u[None, :, 1]) - (
            v[None, :, 1] - u[None, :, 1]
        ) * (p[:, None, 0] - u[None, :, 0])

    e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
    return np.any(((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0)), axis=1)


def cut_square(rng: np.random.Generator, cuts: int) -> np.ndarray:
    """The unit square in z = 0 as a fan of triangles around an inner point, 4 * cuts of them."""
    centre = np.array([*rng.uniform(0.3, 0.7, 2), 0.0])
    ring = []
    for k in range(4):
        corner = np.array([[0, 0], [1, 0], [1, 1], [0, 1]][k], float)
        nxt = np.array([[1, 0], [1, 1], [0, 1], [0, 0]][k], float)
        for s in np.sort(rng.uniform(0, 1, cuts - 1)).tolist() + [1.0]:
            ring.append(corner + (nxt - corner) * s)
    ring = [np.array([0.0, 0.0])] + ring[:-1]
    ring3 = [np.array([*q, 0.0]) for q in ring]
    return np.array([[centre, ring3[i], ring3[(i + 1) % len(ring3)]] for i in range(len(ring3))])


@pytest.mark.parametrize("seed", range(3))
def test_a_plane_of_overlapping_triangles_keeps_its_union(seed: int) -> None:
    rng = np.random.default_rng(2100 + seed)
    r = rotation(rng)
    # one plane: a square cut into 12 triangles and a triangle across its edge (a union of 4
    # corners and 3); a parallel plane: 12 random overlapping triangles (a union of many more)
    square = cut_square(rng, 3) * [2, 0.5, 0] + [0.5, 2, 0]
    across = np.array([[[1.0, 1.8, 0], [1.5, 1.8, 0], [1.2, 2.2, 0]]])
    overlapping = rng.uniform(0, 1, (12, 3, 3)) * [1, 1, 0] + [0, 0, 0.3]
    shift = rng.uniform(-1, 1, 3)
    tris = np.concatenate([square, across, overlapping]) @ r.T + shift
    merged, signs = merge_coplanar_triangles(tris)
    assert np.all(signs == 0)
    height = (merged - shift) @ r[:, 2]
    # every merged vertex lies in one of the two planes; the cut one merged, the other kept
    assert np.all((np.abs(height) < 1e-12) | (np.abs(height - 0.3) < 1e-12))
    first = np.all(np.abs(height) < 1e-12, axis=1)
    assert first.sum() < 13 and (~first).sum() == 12
    basis = r[:, :2].T
    for level, inputs in ((0.0, tris[:13]), (0.3, tris[13:])):
        pts = (rng.uniform(-0.2, 2.7, (20000, 3)) * [1, 1, 0] + [0, 0, level]) @ r.T + shift
        outputs = merged[first] if level == 0.0 else merged[~first]
        a, b = inside_any(pts, inputs, basis), inside_any(pts, outputs, basis)
        # up to points within rounding of an edge
        assert np.mean(a != b) < 1e-3 and a.mean() > 0.05


def gridded_cube(k: int) -> np.ndarray:
    """The unit cube's faces, each cut into k × k squares of 2 triangles, wound outward."""
    tris = []
    g = np.linspace(0.0, 1.0, k + 1)
    for axis in range(3):
        u_axis, v_axis = [a for a in range(3) if a != axis]
        for side in (0.0, 1.0):
            for i in range(k):
                for j in range(k):
                    quad = []
                    for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        p = np.zeros(3)
                        p[axis], p[u_axis], p[v_axis] = side, g[i + du], g[j + dv]
                        quad.append(p)
                    a, b, c, d = quad
                    pair = [[a, b, c], [a, c, d]]
                    normal = np.cross(b - a, c - a)
                    if (normal[axis] > 0) != (side == 1.0):
                        pair = [t[::-1] for t in pair]
                    tris += pair
    return np.asarray(tris)


def test_a_finely_cut_closed_box_stays_closed_and_oriented() -> None:
    cube = gridded_cube(3)  # 108 triangles
    signs = closed_surface_orientation(cube)
    assert signs is not None
    merged, merged_signs = merge_coplanar_triangles(cube, signs)
    assert len(merged) == 12 and np.all(merged_signs == 1)
    oriented = np.cross(cube[:, 1] - cube[:, 0], cube[:, 2] - cube[:, 0]) * signs[:, None]
    outward = np.sign(np.einsum("ij,ij->i", oriented, cube.mean(1) - 0.5))
    normals = np.cross(merged[:, 1] - merged[:, 0], merged[:, 2] - merged[:, 0])
    merged_outward = np.sign(np.einsum("ij,ij->i", normals, merged.mean(1) - 0.5))
    # the merged triangles face the way the surface's orientation did: all out, or all in
    assert len(set(outward.tolist())) == 1 and np.all(merged_outward == outward[0])
    # and the coverage kernel, which merges them itself, agrees with the oracle on the cut cube
    part = OccluderPart.mesh(cube * 0.05)
    assert len(part.shadow_mesh[0]) == 12 and np.all(part.shadow_mesh[1] == 1)
    check_coverage(small_setup(wall=(14, 12), parts=[part], subsamples=3), (0.44, 0.55, 0.2))


def voxel_soup(rng: np.random.Generator, voxels: list[tuple[int, int, int]], size) -> np.ndarray:
    """Every voxel's 12 triangles, internal faces included, vertex order at random."""
    tris = []
    for v in voxels:
        box = OccluderPart.box(tuple(size)).local_triangles + np.multiply(v, size)
        flip = rng.random(len(box)) < 0.5
        box[flip] = box[flip][:, ::-1]
        tris.append(box)
    return np.concatenate(tris)


def test_a_voxel_soup_casts_its_shadow_from_far_fewer_triangles() -> None:
    rng = np.random.default_rng(2300)
    # a pi of 3 x 1 x 4 voxels: two legs and a bar
    voxels = [(0, 0, z) for z in range(3)] + [(2, 0, z) for z in range(3)]
    voxels += [(x, 0, 3) for x in range(3)]
    size = (0.02, 0.015, 0.015)
    soup = voxel_soup(rng, voxels, size)
    part = OccluderPart.mesh(soup)
    merged, signs = part.shadow_mesh
    # not closed as given (the walls between voxels are listed twice), closed
    # once they are dropped (engine/model/closed.py), then merged per plane
    assert closed_surface_orientation(soup) is None and np.all(signs == 1)
    assert len(merged) <= len(soup) // 3
    setup = small_setup(wall=(16, 14), scene=(6, 7), subsamples=3, parts=[part])
    check_coverage(setup, (0.44, 0.55, 0.18))
