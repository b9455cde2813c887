"""The light-transport matrix A(p_o), computed by the OpenCL kernel.

For wall pixel m (centre p_w) and scene patch n,

.. math::

    A_{mn}(p_o) = \\int_{\\text{patch } n} \\frac{D^2}{\\lVert p_w - x \\rVert^4}
                  \\, \\mu(x, p_w) \\, V(x; p_w; p_o) \\, dx

(metres⁻², so that ``A @ f`` is the wall irradiance for scene radiance f),
evaluated with the midpoint rule on ``subsamples × subsamples`` points per
patch (see :meth:`SceneGrid.subsample_offsets`). μ is the emitter fall-off of
:class:`Emitter`; V is 1 where the segment from x to p_w misses the occluder.

:class:`TransportModel` uploads the static geometry (grids, fall-off tables)
once and then evaluates A for batches of candidate occluder positions in one
kernel launch each; only the occluder's triangles travel per batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from periscope.engine.opencl import build_program, get_state
from periscope.engine.setup import Setup

#: Bytes of output one kernel launch may produce; larger batches are split.
MAX_LAUNCH_BYTES = 512 * 1024**2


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


class TransportModel:
    """Evaluates A(p_o) for one setup on the process's OpenCL device.

    Parameters
    ----------
    setup : Setup
        Grids, emitter and occluder shape (the occluder's position is given
        per call).
    """

    def __init__(self, setup: Setup) -> None:
        self.setup = setup
        state = get_state()
        self._state = state
        self._real = np.float64 if state.has_fp64 else np.float32
        s = setup.scene.subsamples
        self._program = build_program("transport", {"S": s, "GEOM_DOUBLE": int(state.has_fp64)})
        self._kernel = cl.Kernel(self._program, "transport")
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
        self._n_tris = setup.occluder.triangle_count
        patch_area = setup.scene.patch_width * setup.scene.patch_height
        self._scale = np.float32(setup.wall.distance**2 * patch_area / s**2)

    @property
    def shape(self) -> tuple[int, int]:
        """(M, N): wall pixels × scene pixels."""
        return (self.setup.wall.size, self.setup.scene.size)

    def _triangles(self, positions: NDArray[np.float64]) -> NDArray:
        d = self.setup.wall.distance
        proj = [projection_coefficients(self.setup.occluder.triangles(p), d) for p in positions]
        return np.ascontiguousarray(np.stack(proj), dtype=self._real)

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
            self._launch(pos[start:stop], out[start:stop])
            if progress is not None:
                progress(stop, pos.shape[0])
        return out

    def matrix(self, position: Sequence[float] | NDArray) -> NDArray[np.float32]:
        """A(p_o) for one anchor position, shape (M, N), float32."""
        return self.matrices(np.asarray(position, dtype=np.float64)[None, :])[0]

    def _launch(self, positions: NDArray[np.float64], out: NDArray[np.float32]) -> None:
        state = self._state
        m, n = self.shape
        c = positions.shape[0]
        tris = cl.Buffer(
            state.context,
            cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
            hostbuf=self._triangles(positions),
        )
        result = cl.Buffer(state.context, cl.mem_flags.WRITE_ONLY, size=out.nbytes)
        scene, wall = self.setup.scene, self.setup.wall
        r = self._real
        self._kernel.set_args(
            np.int32(wall.shape[1]),
            np.int32(scene.shape[1]),
            np.int32(self._n_tris),
            r(wall.distance),
            r(0.5 * scene.patch_width),
            r(0.5 * scene.patch_height),
            self._scale,
            *self._static,
            tris,
            result,
        )
        cl.enqueue_nd_range_kernel(state.queue, self._kernel, (n, m, c), None)
        cl.enqueue_copy(state.queue, out, result)
        state.queue.finish()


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
