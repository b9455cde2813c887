"""Flat-field correction: divide out the wall's albedo and the camera's vignetting.

The model assumes a wall of uniform albedo seen by a camera of uniform
response. A real wall's albedo varies (paint, stains), and a lens darkens
the corners of the frame; both multiply the wall irradiance pixel by pixel,

.. math::

    y(u, v) = a(u, v)\\,\\big(A f + b\\big)(u, v) + n,

a gain that the vertical difference does not remove and that the
localization mistakes for the occluder's shadow (``periscope bench
mismatch``, full size: a ±10 % smooth albedo moves the estimate by 1.29 cm,
20 % vignetting by 0.42 cm). Modelling the gain as smooth nuisance terms
fails: a smooth gain on the wall is confounded with the smooth light of the
scene itself (tried: 11.5 cm off). It has to be measured.

A flat field is a capture of the same wall from the same camera position,
with the occluder removed and the wall lit evenly (a diffuse lamp, an
overcast window, the room lights), so that what varies across it is a·(the
vignetting) alone, up to a smooth, known-to-be-even illumination. Per colour
channel c the gain is that capture normalized to mean one,

.. math::

    \\hat a_c = F_c / \\overline{F_c}, \\qquad y_c \\leftarrow y_c / \\hat a_c,

(the mean's scale and the lamp's colour drop out: λ and the reconstruction
are normalized per channel). The flat's own noise enters y through the
division, relative noise σ_F/F per pixel; a bright flat, or a burst of them
(:func:`periscope.engine.capture.ingest.load_capture` averages a burst), keeps it
below the measurement's. Measured (``periscope bench mismatch``, full size,
mushroom 1e6, a simulated flat with as many photo-electrons as the
capture): the albedo capture moves 0.05 cm from the nominal estimate
instead of 1.29 cm, PSNR 17.4 instead of 7.7 dB; the vignetting capture
0.22 instead of 0.42 cm, 20.1 instead of 15.8 dB.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError, LimitError

if TYPE_CHECKING:
    from periscope.engine.capture.isolate import DecodeLimits
    from periscope.engine.model.setup import Setup

#: The smallest normalized gain accepted: a pixel darker than this fraction
#: of the flat's mean is a black frame, a dark corner or a shadow, not a flat.
MIN_GAIN = 0.2


def flat_field_gain(flat: NDArray, *, min_gain: float = MIN_GAIN) -> NDArray[np.float64]:
    """The per-channel gain â_c = F_c / mean(F_c) of a flat-field image.

    Parameters
    ----------
    flat : ndarray, (rows, cols, 3)
        The flat-field capture on the wall grid (linear, any units).
    min_gain : float
        Reject a flat with any pixel below this fraction of its channel's
        mean (or with a non-positive mean).

    Returns
    -------
    ndarray, (rows, cols, 3), float64, mean 1 per channel

    Raises
    ------
    InputError
        Non-finite values, or a pixel below ``min_gain`` of the mean.
    """
    f = np.asarray(flat, dtype=np.float64)
    if f.ndim != 3 or f.shape[2] != 3:
        raise InputError(f"flat field must be (rows, cols, 3), got shape {f.shape}")
    if not np.all(np.isfinite(f)):
        raise InputError("flat field: contains NaN or infinite values")
    mean = f.mean(axis=(0, 1))
    if np.any(mean <= 0):
        raise InputError("flat field: a colour channel is black (mean <= 0)")
    gain = f / mean
    low = gain < min_gain
    if np.any(low):
        raise InputError(
            f"flat field: {int(low.any(axis=2).sum())} wall pixels below {min_gain:g} of the "
            "mean (not an evenly lit bare wall: a shadow, a dark corner or a black frame?)"
        )
    return gain


def apply_flat_field(measurement: Measurement, flat: Measurement) -> Measurement:
    """The measurement divided by the flat field's gain (see module docstring).

    Both are on the same wall grid (as :func:`~periscope.engine.capture.ingest.load_capture`
    gives them for one setup); ``metadata["flat_field"]`` records the flat's
    files and its gain's range.
    """
    if flat.shape != measurement.shape:
        raise InputError(
            f"flat field is {flat.shape[0]}x{flat.shape[1]} on the wall grid, "
            f"the capture {measurement.shape[0]}x{measurement.shape[1]}"
        )
    gain = flat_field_gain(flat.data)
    metadata = dict(measurement.metadata)
    metadata["flat_field"] = {
        "sources": list(flat.sources),
        "gain_min": float(gain.min()),
        "gain_max": float(gain.max()),
    }
    return dataclasses.replace(measurement, data=measurement.data / gain, metadata=metadata)


def load_flat_corrected(
    paths: str | Path | Sequence[str | Path],
    flat_paths: Sequence[str | Path],
    setup: Setup,
    *,
    limits: DecodeLimits | None = None,
    stop: Callable[[], str | None] | None = None,
) -> Measurement:
    """:func:`~periscope.engine.capture.ingest.load_capture`, divided by the flat field when given.

    ``flat_paths`` (empty for none) are read like the capture (a burst is
    averaged); their problems are reported as ``flat field: ...``. ``stop``
    is passed on to :func:`~periscope.engine.capture.ingest.load_capture`.
    """
    from periscope.engine.capture.ingest import load_capture

    measurement = load_capture(paths, setup, limits=limits, stop=stop)
    if not flat_paths:
        return measurement
    try:
        flat = load_capture(flat_paths, setup, limits=limits, stop=stop)
    except LimitError as exc:
        raise LimitError(f"flat field: {exc}", limit=exc.limit) from None
    except InputError as exc:
        raise InputError(f"flat field: {exc}") from None
    return apply_flat_field(measurement, flat)
