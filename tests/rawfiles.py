"""Real camera raw files for the tests: DNGs written with pidng from synthetic mosaics.

LibRaw reads these back bit-exactly (``test_ingest_raw`` checks it), so a
test can state exactly which data numbers each site holds and what the
ingested measurement must be.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np
from pidng.core import RAW2DNG, DNGTags, Tag
from pidng.defs import DNGVersion, PhotometricInterpretation

#: Colour code of each letter in the DNG CFAPattern tag.
_CODES = {"R": 0, "G": 1, "B": 2}


def write_dng(
    path: Path,
    mosaic: np.ndarray,
    *,
    cfa: str = "RGGB",
    black: Sequence[int] = (0, 0, 0, 0),
    white: int = 16383,
    exposure: float = 0.25,
    iso: int = 100,
    make: str = "Periscope",
    model: str = "Test Camera",
    active_area: tuple[int, int, int, int] | None = None,
) -> Path:
    """Write ``mosaic`` (uint16, (h, w)) as an uncompressed Bayer DNG.

    ``cfa`` is the repeating tile, row by row (4 letters for 2 × 2, 36 for
    6 × 6 such as X-Trans); ``black`` is per position of the 2 × 2 tile
    (top-left, top-right, bottom-left, bottom-right); ``active_area`` (top, left, bottom, right)
    marks the rest of the sensor as masked margins.
    """
    m = np.ascontiguousarray(mosaic, dtype=np.uint16)
    h, w = m.shape
    t = DNGTags()
    t.set(Tag.ImageWidth, w)
    t.set(Tag.ImageLength, h)
    t.set(Tag.TileWidth, w)
    t.set(Tag.TileLength, h)
    t.set(Tag.Orientation, 1)
    t.set(Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array)
    t.set(Tag.SamplesPerPixel, 1)
    t.set(Tag.BitsPerSample, 16)
    side = int(round(len(cfa) ** 0.5))
    t.set(Tag.CFARepeatPatternDim, [side, side])
    t.set(Tag.CFAPattern, [_CODES[c] for c in cfa])
    t.set(Tag.BlackLevelRepeatDim, [2, 2])
    t.set(Tag.BlackLevel, list(black))
    t.set(Tag.WhiteLevel, white)
    frac = Fraction(exposure).limit_denominator(100000)
    t.set(Tag.ExposureTime, [[frac.numerator, frac.denominator]])
    t.set(Tag.PhotographicSensitivity, iso)
    t.set(Tag.Make, make)
    t.set(Tag.Model, model)
    t.set(Tag.UniqueCameraModel, f"{make} {model}")
    t.set(Tag.DNGVersion, DNGVersion.V1_4)
    t.set(Tag.DNGBackwardVersion, DNGVersion.V1_0)
    identity = [[1, 1], [0, 1], [0, 1], [0, 1], [1, 1], [0, 1], [0, 1], [0, 1], [1, 1]]
    t.set(Tag.ColorMatrix1, identity)
    t.set(Tag.AsShotNeutral, [[1, 1], [1, 1], [1, 1]])
    if active_area is not None:
        t.set(Tag.ActiveArea, list(active_area))
    writer = RAW2DNG()
    writer.options(t, path="", compress=False)
    path.write_bytes(bytes(writer.convert(m)))
    return path


def mosaic_from_planes(planes: np.ndarray, cfa: str) -> np.ndarray:
    """A Bayer mosaic (2h, 2w) whose R, both G and B sites hold ``planes`` (h, w, 3)."""
    h, w, _ = planes.shape
    out = np.empty((2 * h, 2 * w), dtype=planes.dtype)
    for k, (r, c) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[r::2, c::2] = planes[:, :, "RGB".index(cfa[k])]
    return out
