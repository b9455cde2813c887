"""Bursts: several exposures of one capture combined into one wall image.

Each frame is divided by its exposure time (so every frame is in data
numbers per second), frames whose mean differs from the median frame's by
more than a tolerance are rejected (a passer-by, a light switched, a bumped
camera), and the rest are averaged: y = (1/K) Σ_k d_k / t_k over the K
frames kept. The paper averaged 20 exposures of 175–425 ms per capture.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.capture.decoders import Frame
from periscope.engine.errors import InputError

#: Saturated area fraction above which a capture's report carries a warning.
SATURATION_WARNING = 1e-3

_IDENTITY = ("format", "make", "model", "sensor", "visible", "cfa")


def check_same_camera(frames: Sequence[Frame]) -> None:
    """Refuse a burst whose frames come from different cameras or sensor sizes."""
    first = frames[0]
    for f in frames[1:]:
        for key in _IDENTITY:
            a, b = first.camera.get(key), f.camera.get(key)
            if a != b:
                raise InputError(
                    f"{f.name}: a burst must come from one camera: {key} {b!r} differs from "
                    f"{first.name}'s {a!r}"
                )


def combine_frames(
    frames: Sequence[Frame], *, tolerance: float
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Exposure-normalize, reject outlying frames and average.

    Parameters
    ----------
    frames : sequence of Frame
        One capture's frames, from one camera (:func:`check_same_camera`).
    tolerance : float
        A frame is rejected when |m_k − m̃| > tolerance · |m̃|, m_k the mean of
        its normalized data over the wall grid and all channels and m̃ the
        median of the m_k.

    Returns
    -------
    data : ndarray, (rows, cols, 3), float64
        Per second of exposure when exposures are known, else in the files' units.
    report : dict
        ``frames`` (per file: exposure, mean, used), ``frames_used``,
        ``frames_rejected``, ``exposure_normalized``.
    """
    known = [f.exposure_s is not None for f in frames]
    if any(known) and not all(known):
        missing = next(f.name for f in frames if f.exposure_s is None)
        raise InputError(f"{missing}: no exposure time, unlike the other frames of the burst")
    normalized = all(known)
    data = [f.data / f.exposure_s if f.exposure_s else f.data for f in frames]
    means = np.array([float(np.mean(d)) for d in data])
    median = float(np.median(means))
    deviation = np.abs(means - median) / max(abs(median), 1e-300)
    keep = deviation <= tolerance
    if not keep.any():
        raise InputError(
            f"{frames[0].name}: every frame of the burst differs from the median by more than "
            f"{100 * tolerance:g} %"
        )
    combined = np.mean([d for d, k in zip(data, keep, strict=True) if k], axis=0)
    report = {
        "frames": [
            {
                "file": f.name,
                "exposure_s": f.exposure_s,
                "mean": float(m),
                "deviation_from_median": float(dev),
                "used": bool(k),
            }
            for f, m, dev, k in zip(frames, means, deviation, keep, strict=True)
        ],
        "frames_used": int(keep.sum()),
        "frames_rejected": [f.name for f, k in zip(frames, keep, strict=True) if not k],
        "burst_tolerance": tolerance,
        "exposure_normalized": normalized,
        "units": "data numbers per second of exposure" if normalized else "file units",
    }
    return combined, report


def saturation_summary(frames: Sequence[Frame]) -> tuple[dict[str, float] | None, list[str]]:
    """Saturated fraction per channel (the worst frame) and the warnings it calls for."""
    fracs = [f.saturated_fraction for f in frames if f.saturated_fraction is not None]
    if not fracs:
        return None, []
    worst = np.max(np.asarray(fracs), axis=0)
    summary = {ch: float(v) for ch, v in zip("RGB", worst, strict=True)}
    warnings = [
        f"{100 * v:.2f} % of the wall region is saturated in {ch} (above "
        f"{100 * SATURATION_WARNING:g} %): shorten the exposure"
        for ch, v in summary.items()
        if v > SATURATION_WARNING
    ]
    return summary, warnings
