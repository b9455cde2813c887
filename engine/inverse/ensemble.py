"""The 49-position ensemble of the paper's equation 8.

A small error in the occluder position mostly translates the reconstruction.
The ensemble reconstructs with postulated positions that shift the image by
(h, v) scene pixels, registers each reconstruction back by the reverse shift
and combines them per pixel by the mean of the samples within θ of the
median (images scaled to [0, 1]).

Shift geometry, in the project's frame (y measured from the scene plane): a
ray from wall point w through occluder point o meets the scene plane at
x_s = w_x + (o_x − w_x)·D/(D − y), so moving the occluder by Δx moves the
shadowed scene points by Δx·D/(D − y); one scene pixel (W × H) of shift is

    p_{h,v} = (x + h·W·(D − y)/D,  y,  z + v·H·(D − y)/D).

(The paper writes y for the distance from the wall, which is D − y here.) A
shift of +h pixels in x moves the image towards smaller column index (column
0 is the largest x), +v in z towards smaller row index.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import scipy.ndimage
from numpy.typing import NDArray
from periscope.engine.inverse.difference_scale import reconstruction_system
from periscope.engine.inverse.reconstruct import Reconstruction, reconstruct_scene
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel


def shifted_position(setup: Setup, position: Sequence[float], h: float, v: float) -> NDArray:
    """The anchor that shifts the reconstruction by (h, v) scene pixels."""
    x, y, z = (float(p) for p in position)
    d = setup.wall.distance
    return np.array(
        [
            x + h * setup.scene.patch_width * (d - y) / d,
            y,
            z + v * setup.scene.patch_height * (d - y) / d,
        ]
    )


def image_shift(
    setup: Setup, position: Sequence[float], reference: Sequence[float]
) -> tuple[float, float]:
    """(v, h): scene pixels by which an image reconstructed at ``position`` is displaced
    from one reconstructed at ``reference`` (fractional; the inverse of
    :func:`shifted_position`).

    .. math::

        h = \\frac{(x - x_r)\\,D}{(D - y)\\,W}, \\qquad
        v = \\frac{(z - z_r)\\,D}{(D - y)\\,H}

    with y the depth of ``position`` (m from the scene plane), D the wall's
    distance and W × H a scene pixel (m). ``shift_image(image, v, h)``
    registers the image back (for whole pixels). A difference in depth is
    not a translation (it rescales the image about each wall point's view)
    and is left out.
    """
    d = setup.wall.distance
    scale = d / (d - float(position[1]))
    h = (float(position[0]) - float(reference[0])) * scale / setup.scene.patch_width
    v = (float(position[2]) - float(reference[2])) * scale / setup.scene.patch_height
    return v, h


def translate_image(image: NDArray, rows: float, cols: float) -> NDArray[np.float64]:
    """image[i − rows, j − cols] at (i, j) for fractional shifts: cubic-spline
    interpolation, the edge pixels continued outward (:func:`shift_image` for
    whole pixels, with NaN outside)."""
    a = np.asarray(image, dtype=np.float64)
    shift = (float(rows), float(cols)) + (0.0,) * (a.ndim - 2)
    return np.asarray(scipy.ndimage.shift(a, shift, order=3, mode="nearest"))


def shift_image(image: NDArray, rows: int, cols: int) -> NDArray:
    """image[i − rows, j − cols] at (i, j), NaN where that falls outside."""
    out = np.full_like(image, np.nan, dtype=np.float64)
    r, c = image.shape[:2]
    src_r = slice(max(0, -rows), min(r, r - rows))
    dst_r = slice(max(0, rows), min(r, r + rows))
    src_c = slice(max(0, -cols), min(c, c - cols))
    dst_c = slice(max(0, cols), min(c, c + cols))
    out[dst_r, dst_c] = image[src_r, src_c]
    return out


def trimmed_mean(stack: NDArray, theta: float) -> NDArray:
    """Per-pixel mean of the samples within θ of the median (NaNs ignored)."""
    med = np.nanmedian(stack, axis=0)
    keep = np.abs(stack - med[None]) <= theta
    total = np.where(keep, stack, 0.0).sum(axis=0)
    count = keep.sum(axis=0)
    return np.where(count > 0, total / np.maximum(count, 1), med)


#: ``mapper(shifts, lam)``: the :func:`ensemble_member` image of each shift (h, v)
#: with the centre's λ, computed anywhere (the setup, measurement and position
#: are the mapper's own).
Mapper = Callable[[list[tuple[int, int]], list[float]], list[NDArray]]


def ensemble_member(
    setup: Setup,
    measurement: NDArray,
    position: Sequence[float],
    shift: tuple[int, int],
    lam: Sequence[float],
    *,
    difference: bool = True,
    model: TransportModel | None = None,
    scale: float | None = None,
) -> NDArray:
    """One member: the reconstruction at the position shifting the image by ``shift``
    (h, v), registered back; λ the centre's (``model``: the setup's, if made already),
    the difference at the centre's ``scale`` (σ in wall rows; the setup's rule when None)."""
    h, v = shift
    y = np.asarray(measurement, dtype=np.float64)
    model = model or TransportModel(setup)
    moved = shifted_position(setup, position, h, v)
    system = reconstruction_system(
        model.matrix(moved), setup, position, difference=difference, scale=scale
    )
    rec = reconstruct_scene(system, y, scene_shape=setup.scene.shape, lam=lam)
    return shift_image(rec.image, v, h)


def reconstruct_ensemble(
    setup: Setup,
    measurement: NDArray,
    position: Sequence[float],
    *,
    lam: Sequence[float] | float | None = None,
    shifts: Sequence[int] = (-6, -4, -2, 0, 2, 4, 6),
    theta: float = 0.25,
    difference: bool = True,
    progress: Callable[[float], None] | None = None,
    mapper: Mapper | None = None,
    scale: float | None = None,
) -> Reconstruction:
    """Equation 8: the trimmed mean of reconstructions at shifted positions.

    λ is chosen automatically at the central position (unless given) and
    reused for every member, so that members differ only by position. The
    members other than the centre are independent: ``mapper`` (for example
    one that runs them as tasks on a cluster, with ``difference`` True)
    computes them, else they run here one after another. Every member's
    difference is taken at ``scale`` (σ in wall rows; the setup's rule at
    the centre when None).
    """
    y = np.asarray(measurement, dtype=np.float64)
    model = TransportModel(setup)
    system = reconstruction_system(
        model.matrix(position), setup, position, difference=difference, scale=scale
    )
    centre = reconstruct_scene(system, y, scene_shape=setup.scene.shape, lam=lam)
    grid = [(h, v) for v in shifts for h in shifts]
    others = [s for s in grid if s != (0, 0)]
    total = len(grid)

    if mapper is not None:
        images = dict(zip(others, mapper(others, list(centre.lam)), strict=True))
    else:
        images = {}
        for i, shift in enumerate(others):
            images[shift] = ensemble_member(
                setup,
                y,
                position,
                shift,
                centre.lam,
                difference=difference,
                model=model,
                scale=scale,
            )
            if progress is not None:
                progress((i + 1) / total)
    images[(0, 0)] = shift_image(centre.image, 0, 0)
    members = [images[s] for s in grid if s in images]
    if progress is not None:
        progress(1.0)
    stack = np.stack(members)
    top = float(np.nanmax(stack)) or 1.0
    combined = trimmed_mean(stack / top, theta) * top
    diag = dict(centre.diagnostics)
    diag["ensemble"] = {"shifts": list(shifts), "theta": theta, "members": len(members)}
    return Reconstruction(np.nan_to_num(combined), centre.lam, diag)
