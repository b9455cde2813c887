"""A video in batches of frames: one after another here, or side by side on a cluster.

A sequence is cut into batches of ``batch`` consecutive frames. Each batch
is reconstructed by one :class:`~periscope.engine.inverse.video.FrameReconstructor`
(frame after frame, each warm-started from the one before); each batch's
first frame starts cold. λ is chosen on the sequence's first frame (unless
given) and used by every batch. :func:`reconstruct_in_batches` runs the
batches in turn; :func:`reconstruct_on_cluster` runs them as Dask tasks,
each worker building the normal system of the occluder position once
(:func:`periscope.engine.distributed.plugin.cached`), so only frames and
images cross the network. Both give the same frames for the same ``batch``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.inverse.difference_scale import reconstruction_system
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.video import FrameReconstructor, FrameTiming, VideoResult
from periscope.engine.model.setup import Setup


@dataclass(frozen=True)
class BatchResult:
    """One batch's frames.

    Attributes
    ----------
    images : ndarray (B, rows, cols, 3), float32
    timings : list of FrameTiming
        One per frame; the sequence's first frame has the automatic λ's time
        as its ``solve_s``.
    lam : list of float
        λ per channel used.
    setup_s : float
        Seconds this batch spent building the normal system (0 when cached).
    """

    images: NDArray[np.float32]
    timings: list[FrameTiming]
    lam: list[float]
    setup_s: float


def batch_bounds(n: int, batch: int) -> list[tuple[int, int]]:
    """``[(start, stop), …]`` of ``n`` frames cut into batches of ``batch``."""
    if batch < 1:
        raise InputError(f"--batch-frames must be at least 1, got {batch}")
    return [(i, min(i + batch, n)) for i in range(0, n, batch)]


def reconstruct_batch(
    system: NormalSystem,
    frames: Sequence[NDArray] | NDArray,
    scene_shape: tuple[int, int],
    lam: Sequence[float] | float | None,
    *,
    max_iter: int = 100,
    tol: float = 1e-4,
    setup_s: float = 0.0,
) -> BatchResult:
    """Reconstruct one batch, frame after frame, from a cold start."""
    rec = FrameReconstructor(system, scene_shape, lam=lam, max_iter=max_iter, tol=tol)
    images, timings = [], []
    for y in frames:
        image, timing = rec.reconstruct(y)
        images.append(image.astype(np.float32))
        timings.append(timing)
    assert rec.lam is not None
    return BatchResult(np.stack(images), timings, list(rec.lam), setup_s)


def merge(batches: Sequence[BatchResult], setup_s: float) -> VideoResult:
    """The batches' frames as one :class:`VideoResult` (the first frame apart)."""
    timings = [t for b in batches for t in b.timings]
    first = timings.pop(0)
    return VideoResult(
        np.concatenate([b.images for b in batches]),
        batches[0].lam,
        setup_s,
        first.total_s,
        timings,
    )


def reconstruct_in_batches(
    system: NormalSystem,
    frames: Sequence[NDArray],
    *,
    scene_shape: tuple[int, int],
    lam: Sequence[float] | float | None,
    batch: int,
    setup_s: float = 0.0,
    progress: Callable[[int], None] | None = None,
) -> VideoResult:
    """The batches one after another in this process."""
    results: list[BatchResult] = []
    for start, stop in batch_bounds(len(frames), batch):
        results.append(reconstruct_batch(system, frames[start:stop], scene_shape, lam))
        lam = results[0].lam
        if progress is not None:
            progress(stop)
    if not results:
        raise InputError("no frames to reconstruct")
    return merge(results, setup_s)


def video_batch_task(
    setup: Setup,
    position: tuple[float, float, float],
    frames: NDArray,
    lam: Sequence[float] | float | None,
) -> BatchResult:
    """Task: one batch, on the worker's normal system of ``position`` (built once)."""
    from dask.base import tokenize
    from periscope.engine.distributed.plugin import cached
    from periscope.engine.model.transport import TransportModel

    built: list[float] = []

    def build() -> NormalSystem:
        t0 = time.perf_counter()
        system = reconstruction_system(TransportModel(setup).matrix(position), setup, position)
        built.append(time.perf_counter() - t0)
        return system

    system = cached(f"video-system-{tokenize(setup, position)}", build)
    return reconstruct_batch(system, frames, setup.scene.shape, lam, setup_s=sum(built))


def lam_of(batch: BatchResult) -> list[float]:
    """Task: the λ a batch used (for the batches after the first)."""
    return batch.lam


def reconstruct_on_cluster(
    client: Any,
    setup: Setup,
    position: tuple[float, float, float],
    frames: Sequence[NDArray],
    *,
    lam: Sequence[float] | float | None,
    batch: int,
    progress: Callable[[int], None] | None = None,
) -> VideoResult:
    """The batches as tasks on the cluster of ``client``; waits for all.

    The first batch chooses λ (unless given); the others start when it is
    known, each on whichever worker is free.
    """
    bounds = batch_bounds(len(frames), batch)
    if not bounds:
        raise InputError("no frames to reconstruct")
    setup_f = client.scatter(setup, hash=False)
    stacks = client.scatter([np.stack(frames[a:b]) for a, b in bounds], hash=False)
    first = client.submit(video_batch_task, setup_f, position, stacks[0], lam, pure=False)
    shared = lam if lam is not None else client.submit(lam_of, first, pure=False)
    rest = [
        client.submit(video_batch_task, setup_f, position, s, shared, pure=False)
        for s in stacks[1:]
    ]
    results: list[BatchResult] = []
    for future in [first, *rest]:
        results.append(future.result())
        if progress is not None:
            progress(sum(len(r.timings) for r in results))
    return merge(results, results[0].setup_s)
