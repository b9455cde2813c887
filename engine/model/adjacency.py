"""The triangle across each edge of a closed surface, for the coverage kernel's interior test.

The shadow of a closed surface is the union U of its triangles of one
projected orientation (``kernels/transport_mesh.cl``), and U is bounded by
the projections of the silhouette edges, those between a triangle of that
orientation and one of the other. Knowing each edge's neighbour, the kernel
finds a patch inside U without its sweep: one that no silhouette edge meets.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def edge_neighbours(triangles: NDArray[np.float64], facing: NDArray[np.int8]) -> NDArray[np.int32]:
    """Per triangle edge, the triangle across it on the same closed surface, else −1.

    Edge e of triangle t joins its vertices e and e + 1 (mod 3); vertices are
    identified by equal coordinates. An edge gets its neighbour only when
    exactly two triangles share it, both of a closed surface (``facing``
    ±1), traversing it in opposite directions once ``facing`` orients them
    (the surface's orientation agrees across it). What the coverage kernel
    needs to find a patch inside the shadow without its sweep: a patch
    that none of the edges to a dropped (or missing) neighbour meets.

    Returns
    -------
    ndarray of int32, shape (T, 3)
    """
    t = len(triangles)
    out = np.full((t, 3), -1, dtype=np.int32)
    if t == 0:
        return out
    _, index = np.unique(triangles.reshape(-1, 3), axis=0, return_inverse=True)
    tri = index.reshape(-1, 3)
    # each edge's endpoints in the orientation facing gives the triangle
    start = np.where(facing[:, None] < 0, np.roll(tri, -1, axis=1), tri)
    end = np.where(facing[:, None] < 0, tri, np.roll(tri, -1, axis=1))
    owner = np.repeat(np.arange(t), 3)
    slot = np.tile(np.arange(3), t)
    a, b = start.ravel(), end.ravel()
    key = np.minimum(a, b) * (int(index.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    # runs of exactly two uses of an edge
    first = np.flatnonzero(
        (k[:-1] == k[1:]) & np.r_[True, k[1:-1] != k[:-2]] & np.r_[k[2:] != k[1:-1], True]
    )
    i, j = order[first], order[first + 1]
    good = (facing[owner[i]] != 0) & (facing[owner[j]] != 0) & (a[i] == b[j]) & (b[i] == a[j])
    i, j = i[good], j[good]
    out[owner[i], slot[i]] = owner[j]
    out[owner[j], slot[j]] = owner[i]
    return out
