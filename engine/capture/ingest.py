"""Captures in: files to a :class:`Measurement` on the setup's wall grid.

:func:`load_capture` is the one entry point (the command line and the
service call it). A capture is one file or a burst of several files of one
format from one camera:

* camera raw files (DNG, CR2/CR3, NEF, ARW, RAF, ORF, RW2, …; any Bayer
  sensor LibRaw reads), 16-bit TIFF, 8- or 16-bit RGB(A) PNG, the
  published dataset's MATLAB files and ``.npz`` archives (one array or one
  named ``capture``, optionally with ``ground_truth``; compressed, so
  possibly a decompression bomb) are decoded in an isolated,
  resource-limited process (:mod:`periscope.engine.capture.isolate`,
  :mod:`periscope.engine.capture.decoders`), every ``.npz`` member's
  header checked against the pixel limit first;
* ``.npy`` arrays, (rows, cols, 3), any real dtype, are read here: the
  header is checked before anything is allocated and pickles are refused
  (NumPy's own header parser, no native decoder).

The wall region is the setup's ``[camera] corners`` or ``crop``, else the
whole image (:mod:`periscope.engine.capture.rectify`); bursts are combined by
:mod:`periscope.engine.capture.burst`. What happened — camera, levels, exposure,
saturation, region, frames used — goes into ``Measurement.metadata`` and
from there into ``result.json``'s ``capture`` section.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.capture.burst import check_same_camera, combine_frames, saturation_summary
from periscope.engine.capture.decoders import (
    MAT_SUFFIXES,
    PNG_SUFFIXES,
    RAW_SUFFIXES,
    TIFF_SUFFIXES,
    DecodeRequest,
    Frame,
    array_frame,
    decode_file,
)
from periscope.engine.capture.isolate import DecodeLimits, run_isolated
from periscope.engine.capture.measurement import Measurement
from periscope.engine.capture.npy import read_npy_checked
from periscope.engine.capture.rectify import Region
from periscope.engine.errors import InputError
from periscope.engine.model.setup import Setup

#: Formats by name ending.
FORMATS = {
    **{s: "raw" for s in RAW_SUFFIXES},
    **{s: "tiff" for s in TIFF_SUFFIXES},
    **{s: "png" for s in PNG_SUFFIXES},
    **{s: "mat" for s in MAT_SUFFIXES},
    ".npy": "npy",
    ".npz": "npz",
}


def measurement_from_array(array: NDArray, setup: Setup, *, name: str = "capture") -> Measurement:
    """Validate a (rows, cols, 3) array and bring it to the setup's wall grid."""
    frame = _array_frame(np.asarray(array), setup, name=name)
    _check_values(name, frame.data)
    return Measurement(frame.data, sources=[name], metadata={"input_shape": list(np.shape(array))})


def _array_frame(a: NDArray, setup: Setup, *, name: str) -> Frame:
    region = Region(crop=setup.camera.crop, corners=setup.camera.corners)
    return array_frame(a, region, setup.wall.shape, name=name)


def _check_values(name: str, data: NDArray) -> None:
    if not np.all(np.isfinite(data)):
        raise InputError(f"{name}: contains NaN or infinite values")
    if not np.any(data != 0):
        raise InputError(f"{name}: the image is all zero")


def load_capture(
    paths: str | Path | Sequence[str | Path],
    setup: Setup,
    *,
    limits: DecodeLimits | None = None,
    stop: Callable[[], str | None] | None = None,
) -> Measurement:
    """Read a capture (one file or a burst) into a :class:`Measurement` at the wall grid.

    Parameters
    ----------
    paths : path or sequence of paths
        One file, or several frames of one capture (same format and camera).
    setup : Setup
        Its wall grid, ``[camera]`` region, CFA (MATLAB files) and burst tolerance.
    limits : DecodeLimits, optional
        Time, memory and size limits of the decoder process.
    stop : callable, optional
        Asked while the decoder process works; a reason to stop ends it
        (:class:`~periscope.engine.errors.StoppedError`).

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    items = [Path(p) for p in ([paths] if isinstance(paths, str | Path) else list(paths))]
    if not items:
        raise InputError("no capture file given")
    seen: set[Path] = set()
    for p in items:
        if not p.is_file():
            raise InputError(f"{p}: no such file")
        key = p.resolve()
        if key in seen:
            raise InputError(f"{p.name}: given twice in one burst")
        seen.add(key)
    fmts = []
    for p in items:
        fmt = FORMATS.get(p.suffix.lower())
        if fmt is None:
            known = "camera raw (.dng, .cr2, .nef, ...), .tif, .png, .mat, .npy, .npz"
            raise InputError(f"{p.name}: unsupported capture format (expected {known})")
        fmts.append(fmt)
    if len(set(fmts)) > 1:
        raise InputError(
            f"{items[1].name}: a burst must be files of one format, got {sorted(set(fmts))}"
        )
    fmt = fmts[0]
    if fmt == "npy":
        frames = [_array_frame(read_npy_checked(p), setup, name=p.name) for p in items]
    else:
        region = Region(crop=setup.camera.crop, corners=setup.camera.corners)
        requests = [
            DecodeRequest(
                path=str(p),
                region=region,
                grid=setup.wall.shape,
                cfa=setup.camera.cfa,
                scene_shape=setup.scene.shape,
            )
            for p in items
        ]
        names = [p.name for p in items]
        frames = run_isolated(decode_file, requests, names, limits=limits, stop=stop)
    if len(frames) > 1:
        check_same_camera(frames)
    data, burst = combine_frames(frames, tolerance=setup.camera.burst_tolerance)
    _check_values(frames[0].name, data)
    saturated, warnings = saturation_summary(frames)
    metadata = _report(fmt, frames, burst, saturated, warnings)
    truth = frames[0].ground_truth
    if truth is not None and truth.shape != (*setup.scene.shape, 3):
        metadata["notes"] = [f"ground truth of shape {truth.shape} does not match the scene grid"]
        truth = None
    return Measurement(
        data,
        sources=[f.name for f in frames],
        metadata=metadata,
        channel_gains=frames[0].channel_gains,
        ground_truth=truth,
    )


def _report(
    fmt: str,
    frames: Sequence[Frame],
    burst: dict[str, Any],
    saturated: dict[str, float] | None,
    warnings: list[str],
) -> dict[str, Any]:
    first = frames[0]
    info = dict(first.info)
    for entry, f in zip(burst["frames"], frames, strict=True):
        if "iso" in f.info:
            entry["iso"] = f.info["iso"]
    out: dict[str, Any] = {
        "format": fmt,
        "camera": {k: v for k, v in first.camera.items() if k != "format"},
        **info,
        **burst,
        "saturated_fraction": saturated,
        "warnings": warnings,
    }
    if "exposure_s" in out:
        out["exposure_s"] = [f.exposure_s for f in frames]
    if "iso" in out:
        out["iso"] = [f.info.get("iso") for f in frames]
    return out
