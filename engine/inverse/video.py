"""Video-rate reconstruction: many frames, one occluder, one cached normal system.

With the occluder fixed, everything that depends on geometry is computed
once: Â = A(p̂_o) (the kernel), G = BᵀB with B = P D_v Â / σ₁ (ssyrk) and
σ₁. A frame then costs only its right-hand side h_c = Bᵀd_c (one product
with Âᵀ, O(M·N)) and a FISTA solve in the normal-equation space, O(N²) per
iteration, of

.. math::

    \\hat g_c = \\arg\\min_{g \\ge 0} \\lVert B g - d_c \\rVert^2 + \\lambda_c \\mathrm{TV}(g)

(:func:`periscope.engine.inverse.tv.solve_tv_normal`), warm-started from the
previous frame's solution rescaled to this frame's normalization (and the
proximal step's dual variables from the previous frame's last step): a hidden
scene changes little between frames, so the solver starts close to the
answer and stops early (relative change ≤ ``tol``).

λ is chosen once, on the first frame, by the automatic rule of
:func:`periscope.engine.inverse.reconstruct.choose_lambda` (a λ sweep costs tens of
single solves, too slow per frame), or given; it is dimensionless, so it
carries over to frames of another exposure.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.reconstruct import channel_lambdas, reconstruct_scene
from periscope.engine.inverse.tv import solve_tv_normal


@dataclass
class FrameTiming:
    """Seconds spent on one frame: right-hand side, solve, and both."""

    rhs_s: float
    solve_s: float
    iterations: int

    @property
    def total_s(self) -> float:
        """Right-hand side plus solve."""
        return self.rhs_s + self.solve_s


class FrameReconstructor:
    """Reconstructs frame after frame against one cached :class:`NormalSystem`.

    Parameters
    ----------
    system : NormalSystem
        Built once from Â = A(p̂_o) (:meth:`NormalSystem.build`).
    scene_shape : (rows, cols)
    lam : float or three floats, optional
        λ per channel; chosen on the first frame when omitted.
    max_iter : int
        FISTA iterations per frame at most (100: full size, a drifting scene,
        0.1 dB below 200 iterations at half the time).
    tol : float
        Stop when each channel's relative change per iteration is ≤ ``tol``.
    warm_start : bool
        Start each frame from the previous one (else from zero).
    """

    def __init__(
        self,
        system: NormalSystem,
        scene_shape: tuple[int, int],
        *,
        lam: float | Sequence[float] | None = None,
        max_iter: int = 100,
        tol: float = 1e-4,
        warm_start: bool = True,
    ) -> None:
        if scene_shape[0] * scene_shape[1] != system.n:
            raise InputError(f"scene shape {scene_shape} does not match the system's N={system.n}")
        self.system = system
        self.scene_shape = (int(scene_shape[0]), int(scene_shape[1]))
        self.lam: list[float] | None = None if lam is None else channel_lambdas(lam)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.warm_start = bool(warm_start)
        self._gram32 = system.gram32
        self._previous: tuple[NDArray, NDArray] | None = None  # (g, scales)
        self._dual: NDArray | None = None  # FGP dual of the last frame's prox

    def reconstruct(self, y: NDArray) -> tuple[NDArray[np.float64], FrameTiming]:
        """The scene (rows, cols, 3), linear and non-negative, for one frame.

        ``y`` is the measurement (wall rows, wall cols, 3) on the system's grid.
        """
        y = np.asarray(y, dtype=np.float64)
        if y.shape != (*self.system.wall_shape, 3):
            raise InputError(
                f"frame of shape {y.shape} does not match the wall grid {self.system.wall_shape}"
            )
        if not np.all(np.isfinite(y)):
            raise InputError("frame contains NaN or infinite values")
        if self.lam is None:
            t0 = time.perf_counter()
            rec = reconstruct_scene(self.system, y, scene_shape=self.scene_shape)
            self.lam = list(rec.lam)
            data = [self.system.channel(y[:, :, c]) for c in range(3)]
            scales = np.array([d.scale for d in data])
            g = rec.image.reshape(-1, 3) / scales
            self._previous = (g, scales)
            return rec.image, FrameTiming(0.0, time.perf_counter() - t0, 0)
        t0 = time.perf_counter()
        data = [self.system.channel(y[:, :, c]) for c in range(3)]
        rhs = np.stack([d.rhs for d in data], axis=1)
        scales = np.array([d.scale for d in data])
        t1 = time.perf_counter()
        x0 = dual0 = None
        if self.warm_start and self._previous is not None:
            g_prev, s_prev = self._previous
            x0 = g_prev * (s_prev / scales)[None, :]
            dual0 = self._dual
        result = solve_tv_normal(
            self._gram32,
            rhs,
            np.asarray(self.lam),
            self.scene_shape,
            lipschitz=2.0,
            x0=x0,
            dual0=dual0,
            nonneg=True,
            max_iter=self.max_iter,
            tol=self.tol,
            inner_iter=3,
        )
        g = result.images.reshape(-1, 3)
        self._previous = (g, scales)
        self._dual = result.dual
        image = np.maximum(g * scales[None, :], 0.0).reshape(*self.scene_shape, 3)
        return image, FrameTiming(t1 - t0, time.perf_counter() - t1, result.iterations)


@dataclass
class VideoResult:
    """Outcome of :func:`reconstruct_frames`.

    Attributes
    ----------
    frames : ndarray, (F, rows, cols, 3), float32
        The scenes, linear, non-negative.
    lam : list of float
        λ per channel (chosen on the first frame unless given).
    setup_s : float
        Transport matrix and normal system, once.
    first_frame_s : float
        The first frame, including the automatic λ when it was chosen there.
    timings : list of FrameTiming
        Every frame after the first.
    """

    frames: NDArray[np.float32]
    lam: list[float]
    setup_s: float
    first_frame_s: float
    timings: list[FrameTiming] = field(default_factory=list)

    @property
    def seconds_per_frame(self) -> float:
        """Median seconds per frame after the first (the steady rate)."""
        if not self.timings:
            return self.first_frame_s
        return float(np.median([t.total_s for t in self.timings]))

    @property
    def frames_per_second(self) -> float:
        """1 / :attr:`seconds_per_frame`."""
        s = self.seconds_per_frame
        return 1.0 / s if s > 0 else float("inf")


def reconstruct_frames(
    system: NormalSystem,
    frames: Iterable[NDArray],
    *,
    scene_shape: tuple[int, int],
    lam: float | Sequence[float] | None = None,
    setup_s: float = 0.0,
    max_iter: int = 100,
    tol: float = 1e-4,
    progress: Callable[[int], None] | None = None,
) -> VideoResult:
    """Reconstruct a sequence of measurements with one cached normal system.

    Parameters
    ----------
    system : NormalSystem
        From Â = A(p̂_o) of the (fixed) occluder position.
    frames : iterable of ndarray (wall rows, wall cols, 3)
    scene_shape : (rows, cols)
    lam : float or three floats, optional
        Fixed λ; chosen on the first frame when omitted.
    setup_s : float
        Seconds already spent building ``system`` (reported back).
    max_iter, tol :
        Per-frame FISTA limits (:class:`FrameReconstructor`).
    progress : callable, optional
        ``progress(frames_done)`` after each frame.

    Returns
    -------
    VideoResult
    """
    rec = FrameReconstructor(system, scene_shape, lam=lam, max_iter=max_iter, tol=tol)
    images: list[NDArray] = []
    timings: list[FrameTiming] = []
    first_s = 0.0
    for i, y in enumerate(frames):
        t0 = time.perf_counter()
        image, timing = rec.reconstruct(y)
        if i == 0:
            first_s = time.perf_counter() - t0
        else:
            timings.append(timing)
        images.append(image.astype(np.float32))
        if progress is not None:
            progress(i + 1)
    if not images:
        raise InputError("no frames to reconstruct")
    assert rec.lam is not None
    return VideoResult(np.stack(images), list(rec.lam), setup_s, first_s, timings)
