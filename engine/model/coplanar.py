"""Coplanar triangles merged into fewer: the same shadow from fewer primitives.

A central projection from a wall point maps a plane to the scene plane by a
homography, which maps the union of regions to the union of their images.
So the triangles of a mesh that lie in one plane cast, together, the
shadow of their planar union, whatever their number: the union can be
re-triangulated with as few triangles as its outline needs. CAD and voxel
meshes are made of large flat faces cut into many triangles (the
``../shared/real/snlls`` occluder: 336 triangles on 24 planes, 58 after
merging), and the coverage kernel's cost grows with the triangles that reach
a patch and the crossings of their edges.

Triangles are grouped by plane: unit normal n (sign made canonical) and
offset n·v, both to ``tolerance`` relative to the mesh's extent; a group's
triangles are projected onto their mean plane (a vertex moves by at most
that tolerance), united as polygons and re-triangulated by a constrained
Delaunay triangulation (shapely, GEOS), holes kept; where that needs as
many triangles as the group has (overlapping triangles, whose union's
outline has a corner at every crossing of their edges), the group is kept.

For a closed orientable surface (signs of
:func:`~periscope.engine.model.closed.closed_surface_orientation`), whose
shadow needs one projected orientation only, a group is also split by
orientation: triangles of opposite orientation in one plane are never
united, and the merged triangles are ordered to keep their group's
orientation, with sign +1. Open meshes (sign 0) are united per plane
regardless of their vertex order.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Relative tolerance (of the mesh's largest extent) of "the same plane".
PLANE_TOLERANCE = 1e-9


def merge_coplanar_triangles(
    triangles: NDArray[np.float64],
    signs: NDArray[np.int8] | None = None,
    *,
    tolerance: float = PLANE_TOLERANCE,
) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """Re-triangulate each plane's union of ``triangles`` with as few as its outline needs.

    Parameters
    ----------
    triangles : ndarray, (T, 3, 3)
        Vertices (x, y, z), metres.
    signs : ndarray of int8, (T,), optional
        Per triangle +1 / −1 (a closed surface's orientation: keep / reverse
        the vertex order) or 0 (open: every triangle casts a shadow);
        default all 0.
    tolerance : float
        Two triangles share a plane when their unit normals and offsets
        agree to ``tolerance`` × the mesh's largest extent.

    Returns
    -------
    triangles : ndarray, (T', 3, 3)
        T' ≤ T triangles (those with no area dropped) whose union, per plane,
        is the input's.
    signs : ndarray of int8, (T',)
        +1 for triangles of closed surfaces (their vertex order carries the
        orientation), 0 for the others.
    """
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    sign = np.zeros(len(tris), np.int8) if signs is None else np.asarray(signs, np.int8)
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    keep = double_area > 0
    tris, sign, cross, double_area = tris[keep], sign[keep], cross[keep], double_area[keep]
    if len(tris) == 0:
        return tris, sign
    extent = float(np.ptp(tris.reshape(-1, 3), axis=0).max()) or 1.0
    normal = cross / double_area[:, None]
    # the canonical sign: the largest component positive
    lead = np.argmax(np.abs(normal), axis=1)
    flip = np.sign(normal[np.arange(len(normal)), lead])
    normal *= flip[:, None]
    offset = np.einsum("ij,ij->i", normal, tris[:, 0])
    # orientation within the plane: which side the closed surface's oriented normal faces
    side = np.where(sign == 0, 0, sign * flip).astype(np.int64)
    key = np.column_stack(
        [
            np.round(normal / tolerance).astype(np.int64),
            np.round(offset / (tolerance * extent)).astype(np.int64),
            side,
        ]
    )
    _, group = np.unique(key, axis=0, return_inverse=True)
    group = group.ravel()
    out_tris: list[NDArray[np.float64]] = []
    out_signs: list[NDArray[np.int8]] = []
    for g in range(int(group.max()) + 1):
        members = np.flatnonzero(group == g)
        pieces = _united_pieces(tris[members], normal[members], offset[members], tolerance * extent)
        if pieces is None:
            # one triangle, or overlapping ones (their union's outline has a
            # corner at every crossing of their edges): kept, oriented
            kept = tris[members].copy()
            kept[sign[members] < 0] = kept[sign[members] < 0][:, ::-1]
            out_tris.append(kept)
            out_signs.append(np.where(sign[members] == 0, 0, 1).astype(np.int8))
            continue
        corners, origin, e1, e2 = pieces
        # counter-clockwise in (e1, e2) is a normal along +n
        ccw = (corners[:, 1, 0] - corners[:, 0, 0]) * (corners[:, 2, 1] - corners[:, 0, 1]) - (
            corners[:, 1, 1] - corners[:, 0, 1]
        ) * (corners[:, 2, 0] - corners[:, 0, 0])
        want = 1 if side[members[0]] >= 0 else -1
        corners = np.where((np.sign(ccw) == want)[:, None, None], corners, corners[:, ::-1])
        merged = origin + corners[..., :1] * e1 + corners[..., 1:] * e2
        out_tris.append(merged)
        out_signs.append(np.full(len(merged), 1 if side[members[0]] else 0, np.int8))
    return np.concatenate(out_tris), np.concatenate(out_signs)


def _united_pieces(
    tris: NDArray[np.float64], normal: NDArray[np.float64], offset: NDArray[np.float64], tol: float
) -> tuple[NDArray[np.float64], ...] | None:
    """One plane's triangles united and re-triangulated, in the plane's (e1, e2) frame.

    Returns the corners (K, 3, 2), the plane's origin and its axes e1, e2
    (e1 × e2 along the mean normal), or None where that needs as many
    triangles as there are (one triangle, or overlapping ones).
    """
    import shapely

    if len(tris) == 1:
        return None
    n = normal.mean(axis=0)
    n /= np.linalg.norm(n)
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    origin = n * float(offset.mean())
    local = tris - origin
    uv = np.stack([local @ e1, local @ e2], axis=-1)
    # corners on a straight run of the outline (to the tolerance) are dropped
    union = shapely.simplify(shapely.union_all(shapely.polygons(uv)), tol)
    pieces = shapely.get_parts(shapely.constrained_delaunay_triangles(union))
    if len(pieces) >= len(tris):
        return None
    corners = np.stack([np.asarray(p.exterior.coords)[:3] for p in pieces])
    return corners, origin, e1, e2
