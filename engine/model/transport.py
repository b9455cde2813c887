"""The light-transport matrix A(p_o), computed by the OpenCL kernel.

For wall pixel m (centre p_w) and scene patch n,

.. math::

    A_{mn}(p_o) = \\int_{\\text{patch } n} \\frac{D^2}{\\lVert p_w - x \\rVert^4}
                  \\, \\mu(x, p_w) \\, V(x; p_w; p_o) \\, dx

(metres⁻², so that ``A @ f`` is the wall irradiance for scene radiance f),
evaluated with the midpoint rule on ``subsamples × subsamples`` cells per
patch (see :meth:`SceneGrid.subsample_offsets`). μ is the emitter fall-off of
:class:`Emitter`; V is 1 where the segment from x to p_w misses the occluder.

Two kernels evaluate V:

* ``rays`` (``kernels/transport.cl``, any occluder): V at each cell centre by
  ray casting against the occluder's triangles, so A(p_o) is piecewise
  constant in p_o;
* ``area`` (``kernels/transport_area.cl``, the flat plate with its stand):
  the exact visible fraction of each cell, because a fronto-parallel
  rectangle's shadow on an axis-aligned cell is a product of two interval
  overlaps. A(p_o) is then continuous in p_o (what a search over p_o needs)
  and the cost per cell is a few operations per rectangle instead of a
  point-in-triangle test per triangle.

Both converge to the same integral as the number of cells grows; ``auto``
(the default) takes ``area`` whenever the occluder allows it.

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
from periscope.engine.model.opencl import build_program, get_state
from periscope.engine.model.setup import Setup

#: Bytes of output one kernel launch may produce; larger batches are split.
MAX_LAUNCH_BYTES = 512 * 1024**2

#: How visibility is evaluated (see the module docstring).
VISIBILITY_MODES = ("auto", "rays", "area")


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


class TransportModel:
    """Evaluates A(p_o) for one setup on the process's OpenCL device.

    Parameters
    ----------
    setup : Setup
        Grids, emitter and occluder shape (the occluder's position is given
        per call).
    visibility : {"auto", "rays", "area"}
        The visibility kernel (module docstring); ``auto`` takes ``area`` for
        a flat plate and ``rays`` otherwise.
    """

    def __init__(self, setup: Setup, *, visibility: str = "auto") -> None:
        if visibility not in VISIBILITY_MODES:
            raise ValueError(f"visibility must be one of {VISIBILITY_MODES}, got {visibility!r}")
        if visibility == "area" and not setup.occluder.is_flat_plate:
            raise ValueError("area visibility needs an occluder made of one flat plate")
        if visibility == "auto":
            visibility = "area" if setup.occluder.is_flat_plate else "rays"
        self.setup = setup
        self.visibility = visibility
        state = get_state()
        self._state = state
        self._real = np.float64 if state.has_fp64 else np.float32
        s = setup.scene.subsamples
        name = "transport_area" if visibility == "area" else "transport"
        self._program = build_program(name, {"S": s, "GEOM_DOUBLE": int(state.has_fp64)})
        self._kernel = cl.Kernel(self._program, name)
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
        self._n_prims = (
            len(setup.occluder.rectangles((0.0, 0.5, 0.1)))
            if visibility == "area"
            else setup.occluder.triangle_count
        )
        patch_area = setup.scene.patch_width * setup.scene.patch_height
        self._scale = np.float32(setup.wall.distance**2 * patch_area / s**2)
        self._unoccluded = self._unoccluded_sums(s)
        # output buffers of finished launches, by size, for the next ones: a
        # fresh allocation per launch costs page faults on every first touch
        self._spare: dict[int, list[cl.Buffer]] = {}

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
        triangles.
        """
        d = self.setup.wall.distance
        occ = self.setup.occluder

        def stack(arrays: list[NDArray]) -> NDArray:
            return np.ascontiguousarray(np.stack(arrays), dtype=self._real)

        if self.visibility == "area":
            return [stack([rectangle_coefficients(occ.rectangles(p), d) for p in positions])]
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
        # the ray kernel takes the patch's half extents, the area kernel a cell's
        cells = scene.subsamples if self.visibility == "area" else 1
        self._kernel.set_args(
            np.int32(wall.shape[1]),
            np.int32(scene.shape[1]),
            np.int32(self._n_prims),
            r(wall.distance),
            r(0.5 * scene.patch_width / cells),
            r(0.5 * scene.patch_height / cells),
            self._scale,
            *self._static,
            *primitives,
            self._unoccluded,
            result,
        )
        # both kernels: a work-item per patch row of A[c][m]. The ray kernel
        # bins the triangles for its row, a work-group per (m, c) (PoCL's
        # own, larger groups crashed a worker thread's stack with an earlier,
        # larger private bin); the area kernel tests its row once per rectangle
        size = (scene.shape[0], m, c)
        local = (scene.shape[0], 1, 1) if self.visibility == "rays" else None
        cl.enqueue_nd_range_kernel(state.queue, self._kernel, size, local)
        event = cl.enqueue_copy(state.queue, out, result, is_blocking=False)
        state.queue.flush()
        return PendingMatrices(out, event, tuple(primitives), lambda: spare.append(result))


class PendingMatrices:
    """Transport matrices being computed on the device (:meth:`TransportModel.enqueue`)."""

    def __init__(
        self,
        out: NDArray[np.float32],
        event: cl.Event,
        buffers: tuple,
        release: Callable[[], None],
    ) -> None:
        self._out = out
        self._event: cl.Event | None = event
        self._buffers: tuple | None = buffers  # kept alive until the copy is done
        self._release = release  # hands the output buffer back for reuse

    def result(self) -> NDArray[np.float32]:
        """Wait for the device and return the matrices, (C, M, N) float32."""
        if self._event is not None:
            self._event.wait()
            self._event, self._buffers = None, None
            self._release()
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
