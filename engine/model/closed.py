"""Closed surfaces in a set of triangles: their orientation, and the walls between solids.

The coverage kernel's shortcuts for a closed orientable surface (one
projected orientation is the whole shadow; a patch that no silhouette edge
meets is dark: ``kernels/transport_mesh.cl``) need the triangles to form
closed surfaces. A mesh built of solids that touch face to face is not one:
a voxel model (the ``../shared/real/snlls`` occluder: 28 voxels, 336
triangles) lists the wall between two neighbouring voxels twice, once per
voxel, and the four triangles at such a wall's edges make it non-manifold.

Such a wall lies inside the solid the other faces bound, so its shadow lies
inside theirs. :func:`drop_interior_faces` removes coincident pairs of
triangles where the rest forms closed orientable surfaces and encloses every
removed triangle: a point p that a closed surface S encloses (winding number
w_S(p) ≠ 0) is hidden from every wall point outside S, since the segment
from there to p crosses S; so a removed triangle's shadow lies in S's and
the union of the shadows is unchanged. Enclosure is tested at seven points
of each removed triangle (its centroid, and points 2 % of the way from each
vertex and each edge's midpoint towards it), each with the generalized
winding number of every connected surface.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from numpy.typing import NDArray
from periscope.engine.model.adjacency import vertex_indices

FloatArray = NDArray[np.float64]

#: Largest (test points × triangles) of the enclosure test: past it the
#: triangles are left as they are (the kernel then sweeps them as a soup).
MAX_WINDING_PAIRS = 50_000_000

#: (point, triangle) pairs per chunk of :func:`winding_numbers` (about 70 MB).
WINDING_CHUNK = 1_000_000


def closed_surface_orientation(triangles: FloatArray) -> NDArray[np.int8] | None:
    """Signs that orient ``triangles`` (T, 3, 3) consistently, when they form closed surfaces.

    Vertices are identified by equal coordinates. The triangles form closed,
    orientable surfaces when every edge is shared by exactly two triangles
    and the triangles can be given orientations (+1 keeps a triangle's
    vertex order, −1 reverses it) such that each shared edge is traversed
    once in each direction; then a line that crosses the surfaces crosses
    one triangle of each projected orientation, so the shadow is the union
    of the projections of the triangles of one orientation alone.

    Returns
    -------
    ndarray of int8, shape (T,), or None
        The signs (one surface's choice of the two is arbitrary), or None
        when the triangles are not closed orientable surfaces.
    """
    tri = vertex_indices(triangles)
    n = len(tri)
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    owner = np.tile(np.arange(n), 3)
    if np.any(directed[:, 0] == directed[:, 1]):
        return None
    undirected = np.sort(directed, axis=1)
    _, edge, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    if np.any(counts != 2):
        return None
    order = np.argsort(edge, kind="stable")  # the two uses of each edge, side by side
    first, second = order[0::2], order[1::2]
    # +1 where the two triangles traverse the shared edge in opposite directions
    opposite = np.where(directed[first, 0] == directed[second, 1], 1, -1)
    neighbours: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for a, b, o in zip(owner[first], owner[second], opposite, strict=True):
        neighbours[a].append((b, int(o)))
        neighbours[b].append((a, int(o)))
    sign = np.zeros(n, dtype=np.int8)
    for seed in range(n):
        if sign[seed]:
            continue
        sign[seed] = 1
        stack = [seed]
        while stack:
            t = stack.pop()
            for u, o in neighbours[t]:
                want = sign[t] * o
                if sign[u] == 0:
                    sign[u] = want
                    stack.append(u)
                elif sign[u] != want:
                    return None  # not orientable
    return sign


def surface_components(triangles: FloatArray) -> NDArray[np.int64]:
    """Per triangle, the index of its connected surface (triangles joined by shared edges)."""
    tri = vertex_indices(triangles)
    n = len(tri)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, edge = np.unique(edges, axis=0, return_inverse=True)
    owner = np.tile(np.arange(n), 3)
    # triangle–edge incidence; triangles sharing an edge are connected
    incidence = scipy.sparse.coo_matrix(
        (np.ones(len(owner)), (owner, edge.ravel())), shape=(n, int(edge.max()) + 1)
    ).tocsr()
    _, labels = scipy.sparse.csgraph.connected_components(incidence @ incidence.T, directed=False)
    return np.asarray(labels, dtype=np.int64)


def winding_numbers(
    triangles: FloatArray, signs: NDArray[np.int8], points: FloatArray
) -> NDArray[np.float64]:
    """The generalized winding number of the oriented triangles at each point, shape (P,).

    .. math::

        w(p) = \\frac{1}{4\\pi} \\sum_t s_t\\, \\Omega_t(p), \\qquad
        \\tan \\frac{\\Omega_t}{2} = \\frac{a \\cdot (b \\times c)}
        {|a||b||c| + (a \\cdot b)|c| + (b \\cdot c)|a| + (c \\cdot a)|b|}

    with a, b, c the triangle's vertices relative to p and Ω_t its signed
    solid angle (Van Oosterom and Strackee). For a closed oriented surface
    w is an integer off the surface: ±1 inside, 0 outside.
    """
    tris = np.asarray(triangles, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    weights = np.asarray(signs, dtype=np.float64) / (4.0 * np.pi)
    out = np.empty(len(pts))
    # points in chunks of about WINDING_CHUNK (point, triangle) pairs: the
    # relative vertices take 72 bytes a pair
    step = max(1, WINDING_CHUNK // max(len(tris), 1))
    for start in range(0, len(pts), step):
        rel = tris[None, :, :, :] - pts[start : start + step, None, None, :]  # (P, T, 3, 3)
        a, b, c = rel[..., 0, :], rel[..., 1, :], rel[..., 2, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        num = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ptk,ptk->pt", a, b) * lc
            + np.einsum("ptk,ptk->pt", b, c) * la
            + np.einsum("ptk,ptk->pt", c, a) * lb
        )
        out[start : start + step] = 2.0 * np.arctan2(num, den) @ weights
    return out


def _test_points(triangles: FloatArray) -> FloatArray:
    """Seven points of each triangle, shape (T, 7, 3): inside it, off its edges."""
    centroid = triangles.mean(axis=1, keepdims=True)
    midpoints = 0.5 * (triangles + np.roll(triangles, -1, axis=1))
    near = np.concatenate([triangles, midpoints], axis=1)
    return np.concatenate([centroid, near + 0.02 * (centroid - near)], axis=1)


def drop_interior_faces(
    triangles: FloatArray,
) -> tuple[FloatArray, NDArray[np.int8]] | None:
    """The walls between touching solids removed: closed surfaces with the same shadow.

    Triangles with the same three vertices as another (in any order) come in
    pairs; all pairs are removed when what remains forms closed orientable
    surfaces (:func:`closed_surface_orientation`) that enclose every removed
    triangle (module docstring): then the remainder casts the same shadow
    from any point outside it.

    Returns
    -------
    (ndarray (R, 3, 3), ndarray of int8 (R,)) or None
        The remaining triangles and their orientation signs; None where the
        test does not hold (no coincident pairs, a triangle listed three or
        more times, an open or non-orientable remainder, a removed triangle
        not enclosed, or a test larger than ``MAX_WINDING_PAIRS``).
    """
    tris = np.asarray(triangles, dtype=np.float64)
    if len(tris) == 0:
        return None
    keys = np.sort(vertex_indices(tris), axis=1)
    _, first, which, counts = np.unique(
        keys, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    copies = counts[which.ravel()]
    if np.any(copies > 2) or not np.any(copies == 2):
        return None
    removed = tris[first[counts == 2]]  # one of each pair: the two are the same triangle
    rest = tris[copies == 1]
    signs = closed_surface_orientation(rest) if len(rest) else None
    if signs is None:
        return None
    points = _test_points(removed).reshape(-1, 3)
    if len(points) * len(rest) > MAX_WINDING_PAIRS:
        return None
    labels = surface_components(rest)
    enclosed = np.zeros(len(points), dtype=bool)
    for k in np.unique(labels):
        part = labels == k
        enclosed |= np.abs(winding_numbers(rest[part], signs[part], points)) > 0.5
    if not enclosed.all():
        return None
    return rest, signs
