"""The light-transport matrix A(p_o), computed by the OpenCL kernel.

For wall pixel m (centre p_w) and scene patch n,

.. math::

    A_{mn}(p_o) = \\int_{\\text{patch } n} \\frac{D^2}{\\lVert p_w - x \\rVert^4}
                  \\, \\mu(x, p_w) \\, V(x; p_w; p_o) \\, dx

(metres⁻², so that ``A @ f`` is the wall irradiance for scene radiance f),
evaluated with the midpoint rule on ``subsamples × subsamples`` cells per
patch (see :meth:`SceneGrid.subsample_offsets`). μ is the emitter fall-off of
:class:`Emitter`; V is 1 where the segment from x to p_w misses the occluder.

Three kernels evaluate V:

* ``area`` (``kernels/transport_area.cl``, the flat plate with its stand):
  the exact visible fraction of each cell, because a fronto-parallel
  rectangle's shadow on an axis-aligned cell is a product of two interval
  overlaps;
* ``coverage`` (``kernels/transport_mesh.cl``, any triangle mesh): the
  exact visible fraction of each cell, by a sweep over the z-events of the
  triangles' shadows (the union of the shadows merged exactly on one line
  per slab between events), of the mesh with each plane's triangles merged
  (:mod:`~periscope.engine.model.coplanar`: the same shadow, fewer
  triangles); they are culled through clusters and groups of nearby
  triangles (:func:`cluster_triangles`);
* ``rays`` (``kernels/transport.cl``, any occluder): V at each cell centre by
  ray casting against the occluder's triangles.

With ``area`` and ``coverage`` A(p_o) is continuous (piecewise smooth) in
p_o, what a search over p_o needs; with ``rays`` it is piecewise constant.
All three converge to the same integral as the number of cells grows;
``auto`` (the default) takes ``area`` for a flat plate and ``coverage``
otherwise.

:class:`TransportModel` uploads the static geometry (grids, fall-off tables)
once, computes the occluder-independent sums W (``transport_unoccluded.cl``:
A with V ≡ 1, unscaled) once on the device, and then evaluates A for batches
of candidate occluder positions in one kernel launch each; only the
occluder's primitives travel per batch. Both visibility kernels copy W for
every (m, n) whose patch no primitive's projection reaches — most pairs, the
shadow being a small part of the wall — and evaluate the cells only for the
rest.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from periscope.engine.model.adjacency import edge_neighbours
from periscope.engine.model.opencl import build_program, get_state
from periscope.engine.model.setup import Setup

#: Bytes of output one kernel launch may produce; larger batches are split.
MAX_LAUNCH_BYTES = 512 * 1024**2

#: How visibility is evaluated (see the module docstring).
VISIBILITY_MODES = ("auto", "rays", "area", "coverage")

#: Triangles per cluster and clusters per group of ``coverage``'s culling.
CLUSTER_SIZE = 8
GROUP_SIZE = 16

#: ``coverage``'s first capacities (clusters and triangles kept per patch
#: row; outline edges, sections of the left side and events per patch); a
#: launch that exceeds one of the last three is redone once with it grown
#: to the count the kernel reports it needed (past ``ROW_CAP`` or
#: ``BIN_CAP`` the kernel walks the clusters instead).
COVERAGE_CAPACITY = {
    "ROW_CAP": 32,
    "BIN_CAP": 48,
    "EDGE_CAP": 64,
    "LEFT_CAP": 16,
    "EVENT_CAP": 96,
}

#: The capacities the kernel reports in its ``overflow`` slots, in order.
NEEDED_CAPACITIES = ("EDGE_CAP", "LEFT_CAP", "EVENT_CAP")

#: The largest ``BIN_CAP`` and ``ROW_CAP`` sized to a mesh (from the first
#: values up to these): 256 binned triangles made the closed 336- and
#: 1,000-triangle spheres' full-size A 1.3× and 1.6× faster than 48, and the
#: private lists (12 bytes per binned triangle) stay a few kB per work-item.
LIST_CAP_MAX = {"BIN_CAP": 256, "ROW_CAP": 64}


def falloff_tables(setup: Setup) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Emitter fall-off per (wall column, sample column) and (wall row, sample row).

    Returns
    -------
    mu_h : ndarray, shape (wall_cols, scene_cols * S)
        (1 + (Δx/D)²)^(−n_h/2) = cos(atan(Δx/D))^n_h, Δx = sample x − wall x.
    mu_v : ndarray, shape (wall_rows, scene_rows * S)
        cos(atan(Δz/D))^n_v, Δz = sample z − wall z (wall z mirrored about the
        field of view's centre when ``emitter.matlab_vertical_axis``).
    """
    d = setup.wall.distance
    ox, oz = setup.scene.subsample_offsets()
    sx = (setup.scene.column_x()[:, None] + ox[None, :]).ravel()
    sz = (setup.scene.row_z()[:, None] + oz[None, :]).ravel()
    wx = setup.wall.column_x()
    wz = setup.wall.row_z()
    if setup.emitter.matlab_vertical_axis:
        wz = setup.wall.z_range[0] + setup.wall.z_range[1] - wz
    dx = sx[None, :] - wx[:, None]
    dz = sz[None, :] - wz[:, None]
    mu_h = (1.0 + (dx / d) ** 2) ** (-0.5 * setup.emitter.falloff_horizontal)
    mu_v = (1.0 + (dz / d) ** 2) ** (-0.5 * setup.emitter.falloff_vertical)
    return mu_h, mu_v


def projection_coefficients(triangles: NDArray[np.float64], distance: float) -> NDArray:
    """Per vertex (s·x, s·z, 1 − s) with s = D / (D − y), shape (T, 3, 3).

    The central projection from a wall point W onto the scene plane maps a
    vertex to (s·x + (1 − s)·W_x, s·z + (1 − s)·W_z).
    """
    s = distance / (distance - triangles[..., 1])
    return np.stack([s * triangles[..., 0], s * triangles[..., 2], 1.0 - s], axis=-1)


def rectangle_coefficients(rects: NDArray[np.float64], distance: float) -> NDArray:
    """Per rectangle (s·x0, s·x1, s·z0, s·z1, 1 − s) with s = D / (D − y), shape (R, 5).

    ``rects`` rows are (x0, x1, z0, z1, y) (:meth:`Occluder.rectangles`); the
    projection from a wall point W maps x to s·x + (1 − s)·W_x (likewise z).
    """
    s = distance / (distance - rects[:, 4])
    return np.stack(
        [s * rects[:, 0], s * rects[:, 1], s * rects[:, 2], s * rects[:, 3], 1.0 - s], 1
    )


def _morton_codes(points: NDArray[np.float64]) -> NDArray[np.int64]:
    """Z-order codes of ``points`` (P, 3) on a 1024³ grid over their bounding box."""
    lo, hi = points.min(0), points.max(0)
    q = ((points - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023).astype(np.int64)
    code = np.zeros(len(points), dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def distinct_triangles(triangles: NDArray[np.float64]) -> NDArray[np.intp]:
    """Indices of the triangles that can cast a shadow, each shape once.

    Drops triangles with no area and all but the first of triangles with the
    same three vertices (in any order): neither changes the union of the
    shadows. A translation keeps both properties.
    """
    area = np.linalg.norm(
        np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1
    )
    flat = triangles.reshape(-1, 3)
    _, vertex = np.unique(flat, axis=0, return_inverse=True)
    keys = np.sort(vertex.reshape(-1, 3), axis=1)
    _, first = np.unique(keys, axis=0, return_index=True)
    keep = np.zeros(len(triangles), dtype=bool)
    keep[first] = True
    return np.flatnonzero(keep & (area > 0))


def cluster_triangles(
    triangles: NDArray[np.float64],
    *,
    cluster_size: int = CLUSTER_SIZE,
    group_size: int = GROUP_SIZE,
) -> tuple[NDArray[np.intp], NDArray[np.int32], NDArray[np.int32]]:
    """Order triangles into clusters of neighbours and clusters into groups.

    Triangles are sorted along the Z-order curve of their centroids and cut
    into runs of ``cluster_size``; runs of ``group_size`` clusters form the
    groups. A translation of the mesh keeps the order, so it is computed
    once per occluder.

    Returns
    -------
    order : ndarray, shape (T,)
        ``triangles[order]`` is the clustered order.
    cluster_start : ndarray, shape (K + 1,), int32
        Cluster k holds clustered triangles ``cluster_start[k]`` to
        ``cluster_start[k + 1] − 1``.
    group_start : ndarray, shape (G + 1,), int32
        Group g holds clusters ``group_start[g]`` to ``group_start[g + 1] − 1``.
    """
    n = triangles.shape[0]
    order = np.argsort(_morton_codes(triangles.mean(axis=1)), kind="stable")
    cluster_start = np.append(np.arange(0, n, cluster_size), n).astype(np.int32)
    k = cluster_start.size - 1
    group_start = np.append(np.arange(0, k, group_size), k).astype(np.int32)
    return order, cluster_start, group_start


def box_coefficients(
    triangles: NDArray[np.float64],
    cluster_start: NDArray[np.int32],
    group_start: NDArray[np.int32],
    distance: float,
) -> NDArray[np.float64]:
    """Projection coefficients of the clusters' and groups' bounding boxes, shape (K + G, 10).

    For the box [x0, x1] × [y0, y1] × [z0, z1] of clustered ``triangles``
    (T, 3, 3), row (s0·x0, s0·x1, s0·z0, s0·z1, 1 − s0, s1·x0, s1·x1, s1·z0,
    s1·z1, 1 − s1) with s = D / (D − y) at y0 and y1: a point of the box
    projects from wall point W to W + s·(p − W), monotone in x (z) and linear
    in s, so its projection lies within the box spanned by the four corner
    projections. Clusters first, then groups.
    """
    v = triangles.reshape(-1, 9)
    lo = np.minimum.reduceat(
        np.minimum(np.minimum(v[:, 0:3], v[:, 3:6]), v[:, 6:9]), cluster_start[:-1]
    )
    hi = np.maximum.reduceat(
        np.maximum(np.maximum(v[:, 0:3], v[:, 3:6]), v[:, 6:9]), cluster_start[:-1]
    )
    lo = np.concatenate([lo, np.minimum.reduceat(lo, group_start[:-1])])
    hi = np.concatenate([hi, np.maximum.reduceat(hi, group_start[:-1])])
    s0 = distance / (distance - lo[:, 1])
    s1 = distance / (distance - hi[:, 1])
    return np.stack(
        [
            s0 * lo[:, 0],
            s0 * hi[:, 0],
            s0 * lo[:, 2],
            s0 * hi[:, 2],
            1.0 - s0,
            s1 * lo[:, 0],
            s1 * hi[:, 0],
            s1 * lo[:, 2],
            s1 * hi[:, 2],
            1.0 - s1,
        ],
        axis=1,
    )


class TransportModel:
    """Evaluates A(p_o) for one setup on the process's OpenCL device.

    Parameters
    ----------
    setup : Setup
        Grids, emitter and occluder shape (the occluder's position is given
        per call).
    visibility : {"auto", "rays", "area", "coverage"}
        The visibility kernel (module docstring); ``auto`` takes ``area`` for
        a flat plate and ``coverage`` otherwise.
    """

    def __init__(self, setup: Setup, *, visibility: str = "auto") -> None:
        if visibility not in VISIBILITY_MODES:
            raise ValueError(f"visibility must be one of {VISIBILITY_MODES}, got {visibility!r}")
        if visibility == "area" and not setup.occluder.is_flat_plate:
            raise ValueError("area visibility needs an occluder made of one flat plate")
        if visibility == "auto":
            visibility = "area" if setup.occluder.is_flat_plate else "coverage"
        self.setup = setup
        self.visibility = visibility
        state = get_state()
        self._state = state
        self._real = np.float64 if state.has_fp64 else np.float32
        s = setup.scene.subsamples
        self._capacity = dict(COVERAGE_CAPACITY)
        mu_h, mu_v = falloff_tables(setup)
        ox, oz = setup.scene.subsample_offsets()
        ctx = state.context
        mf = cl.mem_flags

        def upload(a: NDArray, dtype) -> cl.Buffer:
            host = np.ascontiguousarray(a, dtype=dtype)
            return cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)

        r = self._real
        self._static = [
            upload(setup.wall.column_x(), r),
            upload(setup.wall.row_z(), r),
            upload(setup.scene.column_x(), r),
            upload(setup.scene.row_z(), r),
            upload(ox, r),
            upload(oz, r),
            upload(mu_h, np.float32),
            upload(mu_v, np.float32),
        ]
        if visibility == "coverage":
            # each plane's triangles merged: the same shadow, fewer primitives
            tris = setup.occluder.shadow_triangles((0.0, 0.5, 0.1))
            kept = distinct_triangles(tris)
            order, cluster_start, group_start = cluster_triangles(tris[kept])
            self._order = kept[order]
            self._n_prims = len(self._order)  # the distinct triangles, clustered
            # a row's lists sized to the mesh, within the bounds (walking every
            # cluster per patch past them is the slow path)
            for name, count in (("BIN_CAP", self._n_prims), ("ROW_CAP", len(cluster_start) - 1)):
                low, high = self._capacity[name], LIST_CAP_MAX[name]
                self._capacity[name] = int(min(max(low, count), high))
            self._cluster_start, self._group_start = cluster_start, group_start
            facing = setup.occluder.shadow_facing_signs()[self._order]
            self._clusters = [
                upload(cluster_start, np.int32),
                upload(group_start, np.int32),
                upload(facing, np.int8),
                upload(edge_neighbours(tris[self._order], facing), np.int32),
            ]
        elif visibility == "area":
            self._n_prims = len(setup.occluder.rectangles((0.0, 0.5, 0.1)))
        else:
            self._n_prims = setup.occluder.triangle_count
        patch_area = setup.scene.patch_width * setup.scene.patch_height
        self._scale = np.float32(setup.wall.distance**2 * patch_area / s**2)
        self._kernel = self._build_kernel()
        self._unoccluded = self._unoccluded_sums(s)
        # output buffers of finished launches, by size, for the next ones: a
        # fresh allocation per launch costs page faults on every first touch
        self._spare: dict[int, list[cl.Buffer]] = {}

    def _build_kernel(self) -> cl.Kernel:
        """The visibility kernel, built for this setup's cells (and capacities)."""
        defines: dict[str, int] = {
            "S": self.setup.scene.subsamples,
            "GEOM_DOUBLE": int(self._state.has_fp64),
        }
        name = {"area": "transport_area", "coverage": "transport_mesh"}.get(
            self.visibility, "transport"
        )
        if self.visibility == "coverage":
            defines |= self._capacity
        return cl.Kernel(build_program(name, defines), name)

    def _unoccluded_sums(self, subsamples: int) -> cl.Buffer:
        """W[m][n] on the device: the sample sums with nothing in the way (unscaled).

        Computed once per setup (``transport_unoccluded.cl``); the visibility
        kernels copy it wherever no occluder primitive reaches the patch.
        """
        state = self._state
        m, n = self.shape
        program = build_program(
            "transport_unoccluded", {"S": subsamples, "GEOM_DOUBLE": int(state.has_fp64)}
        )
        kernel = cl.Kernel(program, "transport_unoccluded")
        buf = cl.Buffer(state.context, cl.mem_flags.READ_WRITE, size=4 * m * n)
        kernel.set_args(
            np.int32(self.setup.wall.shape[1]),
            np.int32(self.setup.scene.shape[1]),
            self._real(self.setup.wall.distance),
            *self._static,
            buf,
        )
        cl.enqueue_nd_range_kernel(state.queue, kernel, (n, m), None)
        state.queue.finish()
        return buf

    @property
    def shape(self) -> tuple[int, int]:
        """(M, N): wall pixels × scene pixels."""
        return (self.setup.wall.size, self.setup.scene.size)

    def _primitives(self, positions: NDArray[np.float64]) -> list[NDArray]:
        """Per candidate, what the kernel takes of the occluder, as device arrays.

        Area kernel: the projected rectangles. Ray kernel: the projected
        triangles. Coverage kernel: the projected triangles in cluster order
        and the clusters' and groups' boxes.
        """
        d = self.setup.wall.distance
        occ = self.setup.occluder

        def stack(arrays: list[NDArray]) -> NDArray:
            return np.ascontiguousarray(np.stack(arrays), dtype=self._real)

        if self.visibility == "area":
            return [stack([rectangle_coefficients(occ.rectangles(p), d) for p in positions])]
        if self.visibility == "coverage":
            tris = [occ.shadow_triangles(p)[self._order] for p in positions]
            return [
                stack([projection_coefficients(t, d) for t in tris]),
                stack(
                    [box_coefficients(t, self._cluster_start, self._group_start, d) for t in tris]
                ),
            ]
        return [stack([projection_coefficients(occ.triangles(p), d) for p in positions])]

    def matrices(
        self,
        positions: Sequence[Sequence[float]] | NDArray,
        *,
        progress: Callable[[int, int], None] | None = None,
    ) -> NDArray[np.float32]:
        """A for each candidate anchor position.

        Parameters
        ----------
        positions : array_like, shape (C, 3)
            Occluder anchor positions (x, y, z), metres.
        progress : callable, optional
            Called as ``progress(done, total)`` after each launch.

        Returns
        -------
        ndarray, shape (C, M, N), float32
        """
        pos = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        m, n = self.shape
        out = np.empty((pos.shape[0], m, n), dtype=np.float32)
        per_launch = max(1, MAX_LAUNCH_BYTES // (4 * m * n))
        for start in range(0, pos.shape[0], per_launch):
            stop = min(start + per_launch, pos.shape[0])
            self.enqueue(pos[start:stop], out=out[start:stop]).result()
            if progress is not None:
                progress(stop, pos.shape[0])
        return out

    def iter_matrices(
        self, positions: Sequence[Sequence[float]] | NDArray, *, chunk: int = 2
    ) -> Iterator[NDArray[np.float32]]:
        """A for each position in turn, the next ``chunk`` computed while the caller works.

        The device (on PoCL: its worker threads) computes chunk k + 1 while
        the caller's code, typically single-threaded linear algebra on the
        matrices of chunk k, runs on the host thread; the matrices are
        the same as :meth:`matrices` gives, in the same order. Each yielded
        array is a view of that chunk's buffer, valid until the generator
        is advanced ``chunk`` more times.
        """
        pos = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        chunk = max(1, int(chunk))
        jobs = [pos[s : s + chunk] for s in range(0, pos.shape[0], chunk)]
        pending = self.enqueue(jobs[0]) if jobs else None
        for k in range(len(jobs)):
            assert pending is not None
            mats = pending.result()
            pending = self.enqueue(jobs[k + 1]) if k + 1 < len(jobs) else None
            yield from mats

    def matrix(self, position: Sequence[float] | NDArray) -> NDArray[np.float32]:
        """A(p_o) for one anchor position, shape (M, N), float32."""
        return self.matrices(np.asarray(position, dtype=np.float64)[None, :])[0]

    def enqueue(
        self, positions: NDArray[np.float64], *, out: NDArray[np.float32] | None = None
    ) -> PendingMatrices:
        """Start computing A for ``positions`` (C, 3) without waiting for it.

        Returns a :class:`PendingMatrices`; its ``result()`` waits and gives
        ``out`` (a new (C, M, N) float32 array by default).
        """
        state = self._state
        m, n = self.shape
        positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        c = positions.shape[0]
        if out is None:
            out = np.empty((c, m, n), dtype=np.float32)
        primitives = [
            cl.Buffer(state.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)
            for a in self._primitives(positions)
        ]
        spare = self._spare.setdefault(out.nbytes, [])
        result = (
            spare.pop()
            if spare
            else cl.Buffer(state.context, cl.mem_flags.READ_WRITE, size=out.nbytes)
        )
        scene, wall = self.setup.scene, self.setup.wall
        r = self._real
        # the ray kernel takes the patch's half extents, the others a cell's
        cells = 1 if self.visibility == "rays" else scene.subsamples
        counts = [np.int32(self._n_prims)]
        tail = [self._unoccluded, result]
        overflow = None
        if self.visibility == "coverage":
            counts += [np.int32(len(self._cluster_start) - 1), np.int32(len(self._group_start) - 1)]
            primitives += self._clusters
            overflow = np.zeros(len(NEEDED_CAPACITIES), dtype=np.int32)
            tail.append(
                cl.Buffer(
                    state.context,
                    cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
                    hostbuf=overflow,
                )
            )
        self._kernel.set_args(
            np.int32(wall.shape[1]),
            np.int32(scene.shape[1]),
            *counts,
            r(wall.distance),
            r(0.5 * scene.patch_width / cells),
            r(0.5 * scene.patch_height / cells),
            self._scale,
            *self._static,
            *primitives,
            *tail,
        )
        # every kernel: a work-item per patch row of A[c][m]. The ray and
        # coverage kernels cull the triangles for their row, a work-group per
        # (m, c) (PoCL's own, larger groups crashed a worker thread's stack
        # with an earlier, larger private bin); the area kernel tests its row
        # once per rectangle
        size = (scene.shape[0], m, c)
        local = None if self.visibility == "area" else (scene.shape[0], 1, 1)
        cl.enqueue_nd_range_kernel(state.queue, self._kernel, size, local)
        event = cl.enqueue_copy(state.queue, out, result, is_blocking=False)
        check = None
        if overflow is not None:
            flag = overflow
            # the queue is in order: this copy ends after the matrices' copy
            event = cl.enqueue_copy(state.queue, flag, tail[-1], is_blocking=False)

            def check() -> bool:
                """True when the launch stayed within its capacities; else redo it."""
                if not flag.any():
                    return True
                for name, needed in zip(NEEDED_CAPACITIES, flag.tolist(), strict=True):
                    if needed > self._capacity[name]:
                        # a power of two at least twice the old, so that the
                        # capacities (and kernel builds) of a session stay few
                        grown = max(2 * self._capacity[name], int(needed))
                        self._capacity[name] = 1 << (grown - 1).bit_length()
                self._kernel = self._build_kernel()
                self.enqueue(positions, out=out).result()
                return False

        state.queue.flush()
        return PendingMatrices(
            out, event, tuple(primitives) + tuple(tail), lambda: spare.append(result), check
        )


class PendingMatrices:
    """Transport matrices being computed on the device (:meth:`TransportModel.enqueue`)."""

    def __init__(
        self,
        out: NDArray[np.float32],
        event: cl.Event,
        buffers: tuple,
        release: Callable[[], None],
        check: Callable[[], bool] | None = None,
    ) -> None:
        self._out = out
        self._check = check  # redoes the launch past a kernel's capacity
        self._event: cl.Event | None = event
        self._buffers: tuple | None = buffers  # kept alive until the copy is done
        self._release = release  # hands the output buffer back for reuse

    def result(self) -> NDArray[np.float32]:
        """Wait for the device and return the matrices, (C, M, N) float32."""
        if self._event is not None:
            self._event.wait()
            self._event, self._buffers = None, None
            self._release()
            if self._check is not None:
                self._check()
                self._check = None
        return self._out


def compute_transport(
    setup: Setup, position: Sequence[float] | NDArray | None = None
) -> NDArray[np.float32]:
    """A(p_o) for ``setup`` with the occluder's anchor at ``position``.

    Parameters
    ----------
    setup : Setup
    position : (x, y, z), optional
        Anchor position in metres; defaults to the setup's ``[occluder] position``.

    Returns
    -------
    ndarray, shape (M, N), float32
        Rows: wall pixels (row-major measurement image); columns: scene
        pixels (row-major scene image).
    """
    if position is None:
        if setup.occluder.position is None:
            from periscope.engine.errors import InputError

            raise InputError("no occluder position: give one or set [occluder] position")
        position = setup.occluder.position
    return TransportModel(setup).matrix(position)
