"""``periscope bench video``: frames per second with the occluder known, against
reconstructing each frame from scratch, in the same process.

A short sequence of a built-in scene drifting sideways by half a patch per
frame is simulated with the simulator's finer model (twice the cells, 2 × 2
points per wall pixel, Poisson noise, tilted ambient light), then
reconstructed twice:

* cached (:func:`periscope.engine.inverse.video.reconstruct_frames`): Â and the
  normal system once, λ chosen on the first frame, each frame warm-started
  from the previous one;
* baseline, on the first ``baseline_frames`` frames: what running
  ``periscope reconstruct`` on each frame does — A(p̂_o) by the kernel, the
  normal system, the automatic λ and a cold FISTA solve.

The ratio is the baseline's seconds per frame over the cached seconds per
frame; PSNR against the drifting truth is reported for both, so that speed
is not bought with accuracy.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.ndimage
from numpy.typing import NDArray
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.errors import InputError
from periscope.engine.inverse.difference_scale import reconstruction_system
from periscope.engine.inverse.reconstruct import reconstruct_scene
from periscope.engine.inverse.video import reconstruct_frames
from periscope.engine.model.opencl import get_state
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.report import psnr
from periscope.engine.sim.scenes import BUILTIN_SCENES, builtin_scene
from periscope.engine.sim.simulate import CaptureModel, fine_transport, simulate_capture


@dataclass
class VideoBench:
    """Result of :func:`bench_video`; times in seconds.

    Attributes
    ----------
    setup, scene, device : str
    wall_shape, scene_shape : (int, int)
    frames : int
    photons, ambient : float
    setup_s : float
        Â and the normal system, once.
    first_frame_s : float
        The first frame, with the automatic λ.
    seconds_per_frame, frames_per_second : float
        Median over the frames after the first.
    iterations : list of int
        FISTA iterations of each frame after the first.
    baseline_s_per_frame : float
        Mean seconds per frame from scratch (transport, normal system, λ, solve).
    ratio : float
        ``baseline_s_per_frame / seconds_per_frame``.
    psnr_db, psnr_baseline_db : list of float
        PSNR of each frame (cached) and of the baseline's frames, dB.
    lam : list of float
    peak_rss_bytes : int
    """

    setup: str
    scene: str
    device: str
    wall_shape: tuple[int, int]
    scene_shape: tuple[int, int]
    frames: int
    photons: float
    ambient: float
    setup_s: float = 0.0
    first_frame_s: float = 0.0
    seconds_per_frame: float = 0.0
    frames_per_second: float = 0.0
    iterations: list[int] = field(default_factory=list)
    baseline_s_per_frame: float = 0.0
    ratio: float = 0.0
    psnr_db: list[float] = field(default_factory=list)
    psnr_baseline_db: list[float] = field(default_factory=list)
    lam: list[float] = field(default_factory=list)
    peak_rss_bytes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly figures (``--json``)."""
        out = asdict(self)
        out["benchmark"] = "video"
        return out


def drifting_scene(scene: NDArray, frame: int, *, step: float = 0.5) -> NDArray[np.float64]:
    """``scene`` (rows, cols, 3) shifted sideways by ``step``·``frame`` patches.

    Cubic interpolation, edges held, clipped at zero.
    """
    return np.maximum(
        scipy.ndimage.shift(scene, (0.0, step * frame, 0.0), order=3, mode="nearest"), 0.0
    )


def bench_video(
    setup: Setup,
    *,
    scene: str = "mushroom",
    frames: int = 16,
    photons: float = 1e6,
    ambient: float = 0.2,
    seed: int = 0,
    baseline_frames: int = 2,
    max_iter: int = 100,
    progress: Callable[[str, float], None] | None = None,
) -> VideoBench:
    """Simulate a drifting scene and time its reconstruction, cached and from scratch.

    Parameters
    ----------
    setup : Setup
        With ``[occluder] position`` (the known occluder).
    scene : str
        A built-in scene (:data:`BUILTIN_SCENES`).
    frames : int
        Frames of the sequence (at least 2).
    photons, ambient : float
        Simulator photon count at the brightest pixel and ambient fraction.
    seed : int
        Noise seed of the first frame (frame k uses ``seed + k``).
    baseline_frames : int
        Frames reconstructed from scratch for the baseline (at least 1).
    max_iter : int
        FISTA iterations per cached frame at most.
    progress : callable, optional
        ``progress(label, fraction)``.
    """
    if scene not in BUILTIN_SCENES:
        raise InputError(
            f"unknown built-in scene '{scene}' (built-in: {', '.join(BUILTIN_SCENES)})"
        )
    if frames < 2 or baseline_frames < 1:
        raise InputError("frames must be at least 2 and baseline frames at least 1")
    if setup.occluder.position is None:
        raise InputError("the setup has no [occluder] position")
    report = progress or (lambda label, fraction: None)
    position = setup.occluder.position
    model = dataclasses.replace(CaptureModel(), photons=float(photons), ambient=float(ambient))
    report("simulate", 0.0)
    a_fine = fine_transport(setup, position, model)
    base = builtin_scene(scene, setup.scene.shape)
    truths = [drifting_scene(base, k) for k in range(frames)]
    ys = [
        simulate_capture(setup, t, position, model=model, seed=seed + k, transport=a_fine).astype(
            np.float64
        )
        for k, t in enumerate(truths)
    ]
    bench = VideoBench(
        setup=setup.name,
        scene=scene,
        device=get_state().describe(),
        wall_shape=setup.wall.shape,
        scene_shape=setup.scene.shape,
        frames=frames,
        photons=float(photons),
        ambient=float(ambient),
    )

    report("cached", 0.0)
    t0 = time.perf_counter()
    system = reconstruction_system(TransportModel(setup).matrix(position), setup, position)
    setup_s = time.perf_counter() - t0
    video = reconstruct_frames(
        system,
        ys,
        scene_shape=setup.scene.shape,
        setup_s=setup_s,
        max_iter=max_iter,
        progress=lambda done: report("cached", done / frames),
    )
    bench.setup_s = setup_s
    bench.first_frame_s = video.first_frame_s
    bench.seconds_per_frame = video.seconds_per_frame
    bench.frames_per_second = video.frames_per_second
    bench.iterations = [t.iterations for t in video.timings]
    bench.lam = video.lam
    bench.psnr_db = [psnr(video.frames[k], truths[k]) for k in range(frames)]

    seconds = []
    for k in range(min(baseline_frames, frames)):
        report("baseline", k / baseline_frames)
        t0 = time.perf_counter()
        a = TransportModel(setup).matrix(position)
        rec = reconstruct_scene(
            reconstruction_system(a, setup, position), ys[k], scene_shape=setup.scene.shape
        )
        seconds.append(time.perf_counter() - t0)
        bench.psnr_baseline_db.append(psnr(rec.image, truths[k]))
    bench.baseline_s_per_frame = float(np.mean(seconds))
    bench.ratio = bench.baseline_s_per_frame / max(bench.seconds_per_frame, 1e-12)
    bench.peak_rss_bytes = peak_rss_bytes()
    report("done", 1.0)
    return bench
