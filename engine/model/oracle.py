"""A plain-NumPy reference for A(p_o): the test and benchmark oracle.

Independent of the OpenCL kernel on purpose: it casts every ray in 3-D and
intersects it with each occluder triangle by the Möller–Trumbore test in
float64, where the kernel projects triangles onto the scene plane and uses
edge functions. It evaluates the same integral (see
:mod:`periscope.engine.model.transport`) with the same sample points, vectorized
over wall pixels and samples, one scene patch at a time. Clear, not fast.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from periscope.engine.model.setup import Setup


def segments_hit_triangle(
    origins: NDArray[np.float64],
    directions: NDArray[np.float64],
    triangle: NDArray[np.float64],
) -> NDArray[np.bool_]:
    """Möller–Trumbore test of segments ``origin + t·direction``, 0 < t < 1.

    Parameters
    ----------
    origins, directions : ndarray, shape (..., 3)
    triangle : ndarray, shape (3, 3)
        Vertices (x, y, z).

    Returns
    -------
    ndarray of bool, shape (...)
        True where the segment meets the closed triangle.
    """
    v0, v1, v2 = triangle
    e1 = v1 - v0
    e2 = v2 - v0
    pvec = np.cross(directions, e2)
    det = pvec @ e1
    ok = det != 0.0
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origins - v0
    u = np.einsum("...k,...k->...", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = np.einsum("...k,...k->...", directions, qvec) * inv
    t = (qvec @ e2) * inv
    return ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0) & (t < 1.0)


def oracle_transport(
    setup: Setup,
    position: Sequence[float] | NDArray,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> NDArray[np.float64]:
    """A(p_o) in float64 by explicit ray casting, shape (M, N).

    Parameters
    ----------
    setup : Setup
    position : (x, y, z)
        Occluder anchor position, metres.
    progress : callable, optional
        Called as ``progress(done, total)`` after each scene patch (column of
        A); it only observes, the result does not depend on it.
    """
    d = setup.wall.distance
    scene, wall = setup.scene, setup.wall
    wx, wz = np.meshgrid(wall.column_x(), wall.row_z())  # (rows, cols)
    wall_pts = np.stack([wx.ravel(), np.full(wx.size, d), wz.ravel()], axis=-1)  # (M, 3)
    ox, oz = scene.subsample_offsets()
    sx, sz = np.meshgrid(ox, oz)  # sample (iz, ix)
    offsets = np.stack([sx.ravel(), np.zeros(sx.size), sz.ravel()], axis=-1)  # (L, 3)
    triangles = setup.occluder.triangles(np.asarray(position, dtype=np.float64))
    mu_exp_h = setup.emitter.falloff_horizontal
    mu_exp_v = setup.emitter.falloff_vertical
    wz_mu = wall_pts[:, 2]
    if setup.emitter.matlab_vertical_axis:
        wz_mu = wall.z_range[0] + wall.z_range[1] - wz_mu
    weight = d**2 * scene.patch_width * scene.patch_height / offsets.shape[0]
    out = np.empty((wall.size, scene.size))
    cols_x, rows_z = scene.column_x(), scene.row_z()
    for n in range(scene.size):
        centre = np.array([cols_x[n % scene.shape[1]], 0.0, rows_z[n // scene.shape[1]]])
        samples = centre + offsets  # (L, 3)
        direction = wall_pts[:, None, :] - samples[None, :, :]  # (M, L, 3)
        origin = np.broadcast_to(samples[None], direction.shape)
        visible = np.ones(direction.shape[:2], dtype=bool)
        for tri in triangles:
            visible &= ~segments_hit_triangle(origin, direction, tri)
        r2 = np.einsum("mlk,mlk->ml", direction, direction)
        dx = samples[None, :, 0] - wall_pts[:, None, 0]
        dz = samples[None, :, 2] - wz_mu[:, None]
        mu = (1 + (dx / d) ** 2) ** (-0.5 * mu_exp_h) * (1 + (dz / d) ** 2) ** (-0.5 * mu_exp_v)
        out[:, n] = weight * np.sum(visible * mu / r2**2, axis=1)
        if progress is not None:
            progress(n + 1, scene.size)
    return out


def _cell_integral(
    setup: Setup,
    visible_fraction: Callable[[NDArray[np.float64], NDArray, NDArray], NDArray[np.float64]],
    progress: Callable[[int, int], None] | None,
) -> NDArray[np.float64]:
    """A(p_o) from each cell's visible fraction, weight D²/r⁴·μ at the cell centre.

    ``visible_fraction(w, cell_x, cell_z)`` gives, for wall point ``w`` (3,),
    the visible fraction of every cell, shape (rows·S, cols·S), for cell
    centres ``cell_x`` (cols·S,) and ``cell_z`` (rows·S,). ``progress`` is
    called as ``progress(done, total)`` every 64 wall pixels (rows of A).
    """
    d = setup.wall.distance
    scene, wall = setup.scene, setup.wall
    ox, oz = scene.subsample_offsets()
    cell_x = (scene.column_x()[:, None] + ox[None, :]).ravel()  # (cols*S,)
    cell_z = (scene.row_z()[:, None] + oz[None, :]).ravel()  # (rows*S,)
    s = scene.subsamples
    weight = d**2 * scene.patch_width * scene.patch_height / s**2
    out = np.empty((wall.size, scene.size))
    for m in range(wall.size):
        w = np.array([wall.column_x()[m % wall.shape[1]], d, wall.row_z()[m // wall.shape[1]]])
        wz_mu = (
            wall.z_range[0] + wall.z_range[1] - w[2] if setup.emitter.matlab_vertical_axis else w[2]
        )
        visible = visible_fraction(w, cell_x, cell_z)
        dx = cell_x[None, :] - w[0]
        dz = cell_z[:, None] - w[2]
        r2 = d**2 + dx**2 + dz**2
        mu = (1 + (dx / d) ** 2) ** (-0.5 * setup.emitter.falloff_horizontal) * (
            1 + ((cell_z[:, None] - wz_mu) / d) ** 2
        ) ** (-0.5 * setup.emitter.falloff_vertical)
        val = np.clip(visible, 0, None) * mu / r2**2  # (rows*S, cols*S)
        rows, cols = scene.shape
        out[m] = weight * val.reshape(rows, s, cols, s).sum(axis=(1, 3)).ravel()
        if progress is not None and ((m + 1) % 64 == 0 or m + 1 == wall.size):
            progress(m + 1, wall.size)
    return out


def _project_onto_scene(w: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray:
    """Where the rays from wall point ``w`` through ``points`` (..., 3) meet y = 0, (..., 3)."""
    t = w[1] / (w[1] - points[..., 1])
    return w + t[..., None] * (points - w)


def oracle_area_transport(
    setup: Setup,
    position: Sequence[float] | NDArray,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> NDArray[np.float64]:
    """A(p_o) in float64 with the visibility integrated over each cell, shape (M, N).

    The reference for ``kernels/transport_area.cl`` (flat plate and stand
    only). For each wall point it casts the rays through the corners of each
    rectangle of :meth:`Occluder.rectangles` onto the scene plane (3-D
    line–plane intersection), takes the shadow's bounding rectangle and
    measures its overlap with every cell explicitly; the weight D²/r⁴·μ is
    taken at the cell centre, as in :func:`oracle_transport`. ``progress``
    is called as ``progress(done, total)`` every 64 wall pixels (rows of A).
    """
    scene = setup.scene
    rects = setup.occluder.rectangles(np.asarray(position, dtype=np.float64))
    cw, ch = scene.patch_width / scene.subsamples, scene.patch_height / scene.subsamples

    def visible_fraction(w: NDArray[np.float64], cell_x: NDArray, cell_z: NDArray) -> NDArray:
        visible = np.ones((cell_z.size, cell_x.size))
        for x0, x1, z0, z1, y in rects:
            hit = _project_onto_scene(w, np.array([[x0, y, z0], [x1, y, z1]]))
            sx0, sx1 = np.sort(hit[:, 0])
            sz0, sz1 = np.sort(hit[:, 2])
            fx = np.clip(
                np.minimum(sx1, cell_x + cw / 2) - np.maximum(sx0, cell_x - cw / 2), 0, None
            )
            fz = np.clip(
                np.minimum(sz1, cell_z + ch / 2) - np.maximum(sz0, cell_z - ch / 2), 0, None
            )
            visible -= np.outer(fz / ch, fx / cw)
        return visible

    return _cell_integral(setup, visible_fraction, progress)


def oracle_coverage_transport(
    setup: Setup,
    position: Sequence[float] | NDArray,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> NDArray[np.float64]:
    """A(p_o) in float64 with the exact visible area of each cell, any mesh, shape (M, N).

    The reference for ``kernels/transport_mesh.cl``. For each wall point it
    projects every triangle onto the scene plane (3-D line–plane
    intersection of the rays through its vertices), forms the union of the
    projections and intersects it with every cell as polygons (Shapely,
    GEOS: exact up to float64 rounding, and a computation unrelated to the
    kernel's lines); the weight D²/r⁴·μ is taken at the cell centre, as in
    :func:`oracle_area_transport`. ``progress`` is called as
    ``progress(done, total)`` every 64 wall pixels (rows of A).
    """
    import shapely

    scene = setup.scene
    tris = setup.occluder.triangles(np.asarray(position, dtype=np.float64))
    cw, ch = scene.patch_width / scene.subsamples, scene.patch_height / scene.subsamples

    def visible_fraction(w: NDArray[np.float64], cell_x: NDArray, cell_z: NDArray) -> NDArray:
        hit = _project_onto_scene(w, tris)[..., ::2]  # (T, 3, 2): x, z
        polygons = shapely.polygons(hit)
        shadow = shapely.union_all(polygons[shapely.area(polygons) > 0])
        gx, gz = np.meshgrid(cell_x, cell_z)  # (rows*S, cols*S)
        cells = shapely.box(gx - cw / 2, gz - ch / 2, gx + cw / 2, gz + ch / 2)
        return 1.0 - shapely.area(shapely.intersection(cells, shadow)) / (cw * ch)

    return _cell_integral(setup, visible_fraction, progress)
