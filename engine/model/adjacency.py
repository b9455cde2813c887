"""Each edge of a mesh once, with the triangles on both sides, for the coverage kernel's outline.

The shadow of a mesh is the union U of its kept triangles' projections
(every triangle of an open mesh, one projected orientation of a closed
surface; ``kernels/transport_mesh.cl``). Each kept triangle oriented
counter-clockwise in projection, their boundaries add up to U's outline,
about which the number of kept triangles over a point is a winding number.
An edge shared by two kept triangles on opposite sides of it is run once
each way and cancels; so for a closed surface the outline is its
silhouette, and for a connected open sheet its silhouette folds and its
border: a few edges per wall point, not every triangle's three. The kernel
finds them per wall point from this list, classifying each edge once.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def vertex_indices(triangles: NDArray[np.float64]) -> NDArray[np.int64]:
    """(T, 3) indices of the vertices of ``triangles`` (T, 3, 3), identified by equal
    coordinates."""
    _, index = np.unique(triangles.reshape(-1, 3), axis=0, return_inverse=True)
    return index.reshape(-1, 3)


def edge_list(triangles: NDArray[np.float64]) -> NDArray[np.int32]:
    """Every edge once, with the triangles on both sides: rows (t, e, u, g, same).

    Edge e of triangle t joins its vertices e and e + 1 (mod 3); vertices are
    identified by equal coordinates. Where exactly two triangles use an edge,
    t's edge e is u's edge g, listed once, and ``same`` is 1 where the two
    run it in the same direction (their vertex orders), −1 where opposite.
    An edge used once, or by three triangles or more, is listed for each use
    with u = g = same = −1. Every edge use appears once, so the kernel's sum
    of the kept triangles' oriented boundaries is exact whatever the mesh.

    Returns
    -------
    ndarray of int32, shape (E, 5)
    """
    t = len(triangles)
    rows = np.full((t, 3, 5), -1, dtype=np.int32)
    rows[:, :, 0] = np.arange(t)[:, None]
    rows[:, :, 1] = np.arange(3)[None, :]
    if t == 0:
        return rows.reshape(0, 5)
    tri = vertex_indices(triangles)
    a, b = tri.ravel(), np.roll(tri, -1, axis=1).ravel()
    owner = np.repeat(np.arange(t), 3)
    slot = np.tile(np.arange(3), t)
    key = np.minimum(a, b) * (int(tri.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    # runs of exactly two uses of an edge
    first = np.flatnonzero(
        (k[:-1] == k[1:]) & np.r_[True, k[1:-1] != k[:-2]] & np.r_[k[2:] != k[1:-1], True]
    )
    i, j = order[first], order[first + 1]
    rows[owner[i], slot[i], 2] = owner[j]
    rows[owner[i], slot[i], 3] = slot[j]
    rows[owner[i], slot[i], 4] = np.where(a[i] == a[j], 1, -1)
    keep = np.ones((t, 3), dtype=bool)
    keep[owner[j], slot[j]] = False  # the pair listed from its first use only
    return np.ascontiguousarray(rows[keep])
