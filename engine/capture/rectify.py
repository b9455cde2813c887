"""The wall region of a photo, resampled to the setup's wall grid.

Coordinates. A photo's pixel (row i, column j) covers the unit square
u ∈ [j, j + 1), v ∈ [i, i + 1) (u to the right, v down); positions such as
``[camera] corners`` and ``crop`` are given in these continuous coordinates
of the *sensor* (the raw file's visible area, before any rotation a viewer
applies). The wall grid has continuous coordinates s ∈ [0, cols] (column 0 at
the wall's smallest x) and t ∈ [0, rows] (row 0 at the top).

Two kinds of region:

* a crop box [u0, v0, u1, v1]: the grid's cells are axis-aligned rectangles
  of the photo, and each output value is the exact area-weighted mean of the
  pixels it overlaps (block averages when the box is a multiple of the grid);
* four corners (top-left, top-right, bottom-right, bottom-left of the wall
  rectangle): the projective map H with H(0, 0) = TL, H(cols, 0) = TR,
  H(cols, rows) = BR, H(0, rows) = BL sends wall coordinates to the photo,
  and each output value is the mean of the photo over the cell's preimage,
  ∫_cell I(H(s, t)) ds dt / |cell|, measured uniformly in *wall* coordinates
  (a Lambertian wall's radiance is what a pixel records, so each wall cell is
  weighted by its area on the wall, not by its size in the photo). The
  integral is evaluated on S × S midpoint samples per cell with the photo
  taken as piecewise constant over its pixels, S chosen so that samples are
  at most a quarter pixel apart (the exact polygon-overlap weights are the
  limit S → ∞).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Samples per cell axis are capped at this many (spacing ≤ ¼ pixel below it).
MAX_SAMPLES = 48

#: Samples evaluated per chunk (bounds the temporary memory to a few tens of MB).
_CHUNK = 1 << 21


def homography(corners: Sequence[Sequence[float]], shape: tuple[int, int]) -> FloatArray:
    """The 3 × 3 projective map H from wall-grid coordinates (s, t) to the photo (u, v).

    (u, v, 1) ∝ H (s, t, 1) with the grid's corners (0, 0), (cols, 0),
    (cols, rows), (0, rows) sent to ``corners`` (TL, TR, BR, BL), solved
    exactly from the eight linear equations of the four correspondences.
    """
    rows, cols = shape
    src = np.array([[0, 0], [cols, 0], [cols, rows], [0, rows]], dtype=np.float64)
    dst = np.asarray(corners, dtype=np.float64)
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for k, ((s, t), (u, v)) in enumerate(zip(src, dst, strict=True)):
        a[2 * k] = [s, t, 1, 0, 0, 0, -u * s, -u * t]
        a[2 * k + 1] = [0, 0, 0, s, t, 1, -v * s, -v * t]
        b[2 * k], b[2 * k + 1] = u, v
    h = np.linalg.solve(a, b)
    return np.append(h, 1.0).reshape(3, 3)


def _interval_weights(lo: float, hi: float, n_out: int, n_in: int) -> FloatArray:
    """Row-normalized overlaps of n_out equal intervals of [lo, hi] with unit pixels."""
    edges = lo + (hi - lo) * np.arange(n_out + 1) / n_out
    px = np.arange(n_in + 1, dtype=np.float64)
    left = np.maximum(edges[:-1, None], px[None, :-1])
    right = np.minimum(edges[1:, None], px[None, 1:])
    w = np.clip(right - left, 0.0, None)
    return w / w.sum(axis=1, keepdims=True)


@dataclass(frozen=True)
class Region:
    """Where the wall lies in a photo, in that photo's pixel coordinates.

    Attributes
    ----------
    crop : (u0, v0, u1, v1) or None
        An axis-aligned box.
    corners : ((u, v), × 4) or None
        TL, TR, BR, BL of the wall rectangle; used when ``crop`` is None.
    """

    crop: tuple[float, float, float, float] | None = None
    corners: tuple[tuple[float, float], ...] | None = None

    def scaled(self, factor: float) -> Region:
        """The same region in coordinates divided by ``factor`` (e.g. 2 for a Bayer plane)."""
        if self.crop is not None:
            u0, v0, u1, v1 = self.crop
            return Region(crop=(u0 / factor, v0 / factor, u1 / factor, v1 / factor))
        if self.corners is not None:
            return Region(corners=tuple((u / factor, v / factor) for u, v in self.corners))
        return self

    def describe(self, image_shape: tuple[int, int]) -> dict[str, Any]:
        """A JSON-friendly description (for the capture report)."""
        h, w = image_shape
        if self.corners is not None:
            return {"kind": "corners", "corners": [list(c) for c in self.corners]}
        crop = self.crop if self.crop is not None else (0.0, 0.0, float(w), float(h))
        return {"kind": "crop" if self.crop is not None else "whole image", "crop": list(crop)}


def problem_in_image(region: Region, image_shape: tuple[int, int], grid: tuple[int, int]) -> str:
    """Why ``region`` cannot be resampled from an image of ``image_shape`` ('' when it can)."""
    h, w = image_shape
    rows, cols = grid
    if region.corners is not None:
        p = np.asarray(region.corners, dtype=np.float64)
        if p[:, 0].min() < 0 or p[:, 1].min() < 0 or p[:, 0].max() > w or p[:, 1].max() > h:
            return f"[camera] corners reach outside the {w}x{h} image"
        width = 0.5 * (np.hypot(*(p[1] - p[0])) + np.hypot(*(p[2] - p[3])))
        height = 0.5 * (np.hypot(*(p[3] - p[0])) + np.hypot(*(p[2] - p[1])))
    else:
        u0, v0, u1, v1 = region.crop if region.crop is not None else (0, 0, w, h)
        if u0 < 0 or v0 < 0 or u1 > w or v1 > h:
            return f"[camera] crop {[u0, v0, u1, v1]} reaches outside the {w}x{h} image"
        width, height = u1 - u0, v1 - v0
    if width < cols or height < rows:
        return (
            f"the wall region spans about {width:.0f}x{height:.0f} pixels, smaller than the "
            f"wall grid's {cols}x{rows}"
        )
    return ""


def resample(
    image: NDArray, region: Region, grid: tuple[int, int], *, samples: int | None = None
) -> FloatArray:
    """Mean of ``image`` over each wall-grid cell of ``region``.

    Parameters
    ----------
    image : ndarray, (h, w) or (h, w, c)
        Linear values, piecewise constant over pixels.
    region : Region
        In ``image``'s pixel coordinates; must lie inside it
        (:func:`problem_in_image`).
    grid : (rows, cols)
    samples : int, optional
        Samples per cell axis for a corner region (default: spacing ≤ ¼ pixel,
        at most :data:`MAX_SAMPLES`).

    Returns
    -------
    ndarray, (rows, cols) or (rows, cols, c), float64
    """
    img = np.asarray(image)
    flat = img.ndim == 2
    if flat:
        img = img[:, :, None]
    h, w, c = img.shape
    rows, cols = grid
    if region.corners is None:
        u0, v0, u1, v1 = region.crop if region.crop is not None else (0.0, 0.0, w, h)
        wr = _interval_weights(v0, v1, rows, h)
        wc = _interval_weights(u0, u1, cols, w)
        out = np.stack([wr @ img[:, :, k].astype(np.float64) @ wc.T for k in range(c)], axis=2)
    else:
        out = _resample_projective(img, homography(region.corners, grid), grid, samples)
    return out[:, :, 0] if flat else out


def samples_per_cell(corners: Sequence[Sequence[float]], grid: tuple[int, int]) -> int:
    """Samples per cell axis so that neighbouring samples are ≤ ¼ pixel apart."""
    hmat = homography(corners, grid)
    rows, cols = grid
    s, t = np.meshgrid(np.linspace(0, cols, 9), np.linspace(0, rows, 9))
    pts = np.stack([s.ravel(), t.ravel()], axis=1)

    def warp(p: FloatArray) -> FloatArray:
        q = np.c_[p, np.ones(len(p))] @ hmat.T
        return q[:, :2] / q[:, 2:]

    base = warp(pts)
    step = max(
        float(np.max(np.hypot(*(warp(pts + [1.0, 0.0]) - base).T))),
        float(np.max(np.hypot(*(warp(pts + [0.0, 1.0]) - base).T))),
    )
    return int(np.clip(np.ceil(4 * step), 2, MAX_SAMPLES))


def _resample_projective(
    img: NDArray, hmat: FloatArray, grid: tuple[int, int], samples: int | None
) -> FloatArray:
    h, w, c = img.shape
    rows, cols = grid
    corners = [_apply(hmat, s, t) for s, t in ((0, 0), (cols, 0), (cols, rows), (0, rows))]
    n = samples or samples_per_cell(corners, grid)
    sub = (np.arange(n) + 0.5) / n
    # one row of cells at a time (or a few), n × n samples each
    per_row = cols * n * n
    rows_per_chunk = max(1, _CHUNK // max(per_row, 1))
    out = np.empty((rows, cols, c), dtype=np.float64)
    s_all = (np.arange(cols)[:, None] + sub[None, :]).ravel()  # (cols·n,)
    for r0 in range(0, rows, rows_per_chunk):
        r1 = min(rows, r0 + rows_per_chunk)
        t_all = (np.arange(r0, r1)[:, None] + sub[None, :]).ravel()  # ((r1−r0)·n,)
        tt, ss = np.meshgrid(t_all, s_all, indexing="ij")
        u, v = _apply(hmat, ss, tt)
        j = np.clip(np.floor(u).astype(np.int64), 0, w - 1)
        i = np.clip(np.floor(v).astype(np.int64), 0, h - 1)
        vals = img[i, j].astype(np.float64)  # ((r1−r0)·n, cols·n, c)
        vals = vals.reshape(r1 - r0, n, cols, n, c)
        out[r0:r1] = vals.mean(axis=(1, 3))
    return out


def _apply(hmat: FloatArray, s: Any, t: Any) -> tuple[Any, Any]:
    """(u, v) = H(s, t) for scalars or arrays."""
    x = hmat[0, 0] * s + hmat[0, 1] * t + hmat[0, 2]
    y = hmat[1, 0] * s + hmat[1, 1] * t + hmat[1, 2]
    z = hmat[2, 0] * s + hmat[2, 1] * t + hmat[2, 2]
    return x / z, y / z
