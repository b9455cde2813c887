"""Bayer mosaics to colour planes: black level, saturation, the two greens averaged.

A Bayer colour filter repeats a 2 × 2 tile holding one red, two green (on a
diagonal) and one blue site. The tile is written as four letters in the
order top-left, top-right, bottom-left, bottom-right ("RGGB", "BGGR",
"GRBG", "GBRG"). Each tile becomes one colour pixel (a "superpixel") of the
planes: R − b_R, ½((G₁ − b_G₁) + (G₂ − b_G₂)), B − b_B, in raw units (data
numbers above black) — the paper's 2016² mosaic gives 1008² per colour this
way. Plane pixel (i, j) covers sensor pixels [2j, 2j + 2) × [2i, 2i + 2), so
sensor coordinates divide by 2 to become plane coordinates (each colour's
sites sit within that tile; the sub-tile offsets between colours are not
interpolated away, as in the paper).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray


def bayer_tile(pattern: str) -> str | None:
    """The tile as four upper-case letters when ``pattern`` is a Bayer tile, else None."""
    p = pattern.upper()
    if len(p) != 4 or sorted(p) != ["B", "G", "G", "R"]:
        return None
    # the greens must sit on a diagonal: positions (0, 3) or (1, 2)
    greens = {i for i, ch in enumerate(p) if ch == "G"}
    return p if greens in ({0, 3}, {1, 2}) else None


def bayer_planes(
    mosaic: NDArray,
    tile: str,
    *,
    black: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
    white: Sequence[float] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_] | None]:
    """Split a Bayer mosaic into black-subtracted R, G, B planes at half resolution.

    Parameters
    ----------
    mosaic : ndarray, (h, w)
        Raw data numbers; an odd last row or column is dropped.
    tile : str
        The 2 × 2 layout (see :func:`bayer_tile`).
    black : four numbers
        Black level of each tile position (top-left, top-right, bottom-left,
        bottom-right), data numbers.
    white : four numbers, optional
        Saturation level of each tile position; a site at or above it is
        saturated. None: no saturation check (the data carry no white level).

    Returns
    -------
    planes : ndarray, (h // 2, w // 2, 3), float32
        R, G (mean of the two greens), B minus black.
    saturated : ndarray of bool, same shape, or None
        A plane pixel is saturated where its site (for G: either green site) is.
    """
    t = bayer_tile(tile)
    if t is None:
        raise ValueError(f"not a Bayer tile: {tile!r}")
    h, w = (mosaic.shape[0] // 2) * 2, (mosaic.shape[1] // 2) * 2
    m = mosaic[:h, :w]
    offsets = ((0, 0), (0, 1), (1, 0), (1, 1))
    sites = [m[r::2, c::2] for r, c in offsets]
    values = [site.astype(np.float32) - np.float32(b) for site, b in zip(sites, black, strict=True)]
    planes = np.empty((h // 2, w // 2, 3), dtype=np.float32)
    greens = [k for k, ch in enumerate(t) if ch == "G"]
    planes[:, :, 0] = values[t.index("R")]
    planes[:, :, 1] = 0.5 * (values[greens[0]] + values[greens[1]])
    planes[:, :, 2] = values[t.index("B")]
    if white is None:
        return planes, None
    sat = [site >= wl for site, wl in zip(sites, white, strict=True)]
    saturated = np.empty(planes.shape, dtype=bool)
    saturated[:, :, 0] = sat[t.index("R")]
    saturated[:, :, 1] = sat[greens[0]] | sat[greens[1]]
    saturated[:, :, 2] = sat[t.index("B")]
    return planes, saturated
