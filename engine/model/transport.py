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
  outline of the triangles' shadows (for a closed surface its silhouette,
  found per wall pixel from each edge's two triangles,
  :func:`~periscope.engine.model.adjacency.edge_list`), of the mesh with
  each plane's triangles merged (:mod:`~periscope.engine.model.coplanar`:
  the same shadow, fewer triangles);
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
from periscope.engine.errors import InputError
from periscope.engine.model.adjacency import edge_list
from periscope.engine.model.opencl import build_program, get_state
from periscope.engine.model.setup import Setup

#: Bytes of output one kernel launch may produce; larger batches are split.
MAX_LAUNCH_BYTES = 512 * 1024**2

#: How visibility is evaluated (see the module docstring).
VISIBILITY_MODES = ("auto", "rays", "area", "coverage")

#: ``coverage``'s first capacities (outline edges per wall pixel, per patch
#: row, per patch and left of a patch ending within its height; events per
#: patch); a launch that exceeds one is redone with it grown to the count
#: the kernel reports it needed (within :data:`PRIVATE_CAP_MAX` and the
#: device's local memory).
COVERAGE_CAPACITY = {
    "OUTLINE_CAP": 256,
    "ROW_EDGE_CAP": 128,
    "EDGE_CAP": 64,
    "LEFT_CAP": 32,
    "EVENT_CAP": 96,
}

#: The largest capacity of the private arrays (a work-item's stack on
#: PoCL: 16,384 events are 64 kB).
PRIVATE_CAP_MAX = 16384

#: The capacities the kernel reports in its ``overflow`` slots, in order.
NEEDED_CAPACITIES = ("OUTLINE_CAP", "ROW_EDGE_CAP", "EDGE_CAP", "LEFT_CAP", "EVENT_CAP")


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
            self._order = distinct_triangles(tris)
            self._n_prims = len(self._order)
            facing = setup.occluder.shadow_facing_signs()[self._order]
            edges = edge_list(tris[self._order])
            self._n_edges = len(edges)
            self._edges = [upload(edges, np.int32), upload(facing, np.int8)]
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

    def _grow_capacity(self, name: str, needed: int) -> None:
        """Grow a ``coverage`` capacity to at least ``needed`` (a power of two, at least
        twice the old, so that a session's capacities and kernel builds stay few),
        within the device's local memory (the outline) or :data:`PRIVATE_CAP_MAX`.

        Raises
        ------
        InputError
            Where ``needed`` itself exceeds that bound (one line: the occluder
            is the user's).
        """
        grown = max(2 * self._capacity[name], needed)
        grown = 1 << (grown - 1).bit_length()
        if name == "OUTLINE_CAP":
            edge_bytes = 4 * np.dtype(self._real).itemsize
            limit = (int(self._state.device.local_mem_size) - 1024) // edge_bytes
            where = "the OpenCL device's local memory"
        else:
            limit, where = PRIVATE_CAP_MAX, "the kernel's private arrays"
        if needed > limit:
            raise InputError(
                f"the occluder's shadow needs {needed} entries of {name} per patch or wall "
                f"pixel, more than {where} hold ({limit}): use fewer or less tangled "
                "triangles, or visibility='rays'"
            )
        self._capacity[name] = min(grown, limit)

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
        triangles. Coverage kernel: the projected distinct triangles (its
        edge list indexes them).
        """
        d = self.setup.wall.distance
        occ = self.setup.occluder

        def stack(arrays: list[NDArray]) -> NDArray:
            return np.ascontiguousarray(np.stack(arrays), dtype=self._real)

        if self.visibility == "area":
            return [stack([rectangle_coefficients(occ.rectangles(p), d) for p in positions])]
        if self.visibility == "coverage":
            tris = [occ.shadow_triangles(p)[self._order] for p in positions]
            return [stack([projection_coefficients(t, d) for t in tris])]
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
            counts.append(np.int32(self._n_edges))
            primitives += self._edges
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
        # every kernel: a work-item per patch row of A[c][m]. The ray kernel
        # culls the triangles for its row and the coverage kernel lists the
        # outline in local memory, a work-group per (m, c) (PoCL's own, larger
        # groups crashed a worker thread's stack with an earlier, larger
        # private bin); the area kernel tests its row once per rectangle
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
                        self._grow_capacity(name, int(needed))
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
