"""The parts of a setup: the scene and wall grids, the emitter, the search box, the camera.

Units are metres. Pixel and patch centres sit at the centres of the cells
of the given ranges; a measurement image's row 0 is the top of the wall
region (largest z) and its column 0 the smallest x; a scene image's row 0
is its top and its column 0 its *largest* x (as seen from the wall). The
validated whole is :class:`periscope.engine.model.setup.Setup`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Range = tuple[float, float]


def _cell_centres(lo: float, hi: float, n: int) -> FloatArray:
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


@dataclass(frozen=True)
class SceneGrid:
    """The hidden scene plane's pixels (patches), y = 0.

    Attributes
    ----------
    x_range, z_range : (float, float)
        Outer edges of the reconstructed region, metres.
    shape : (int, int)
        (rows, cols) of scene pixels.
    subsamples : int
        Point samples per patch per axis; L = subsamples² per patch.
    margin : float
        Light from beyond the window is modelled on a margin of this fraction
        of the window's patches on each side (rounded up to whole patches),
        reconstructed and cropped (:mod:`periscope.engine.localize.margin`);
        0 models the window alone.
    fit_margin : bool
        Let the data choose the reconstruction's margin
        (:mod:`periscope.engine.localize.margin`: the least held-out error
        of its candidates); ``margin`` is then the localization's.
    """

    x_range: Range
    z_range: Range
    shape: tuple[int, int]
    subsamples: int
    margin: float = 0.0
    fit_margin: bool = False

    @property
    def patch_width(self) -> float:
        """Patch extent along x, metres."""
        return (self.x_range[1] - self.x_range[0]) / self.shape[1]

    @property
    def patch_height(self) -> float:
        """Patch extent along z, metres."""
        return (self.z_range[1] - self.z_range[0]) / self.shape[0]

    @property
    def size(self) -> int:
        """N, the number of scene pixels."""
        return self.shape[0] * self.shape[1]

    def column_x(self) -> FloatArray:
        """x of each scene-image column's patch centre (column 0 = largest x)."""
        return _cell_centres(*self.x_range, self.shape[1])[::-1].copy()

    def row_z(self) -> FloatArray:
        """z of each scene-image row's patch centre (row 0 = largest z)."""
        return _cell_centres(*self.z_range, self.shape[0])[::-1].copy()

    def subsample_offsets(self) -> tuple[FloatArray, FloatArray]:
        """Offsets (dx, dz) of the sample points from the patch centre.

        A regular midpoint grid: sample i along an axis of extent w sits at
        −w/2 + (i + ½)·w/S, i = 0 … S−1; each sample stands for area
        W·H/S² of the patch.
        """
        s = self.subsamples
        u = (np.arange(s) + 0.5) / s - 0.5
        return u * self.patch_width, u * self.patch_height


@dataclass(frozen=True)
class WallGrid:
    """The camera's field of view on the visible wall, y = ``distance``."""

    distance: float
    x_range: Range
    z_range: Range
    shape: tuple[int, int]

    @property
    def size(self) -> int:
        """M, the number of measurement pixels."""
        return self.shape[0] * self.shape[1]

    def column_x(self) -> FloatArray:
        """x of each measurement column's pixel centre (column 0 = smallest x)."""
        return _cell_centres(*self.x_range, self.shape[1])

    def row_z(self) -> FloatArray:
        """z of each measurement row's pixel centre (row 0 = largest z)."""
        return _cell_centres(*self.z_range, self.shape[0])[::-1].copy()


#: The axes of the emitter's fall-off, in the order its exponents are fitted.
FALLOFF_AXES = ("vertical", "horizontal")


@dataclass(frozen=True)
class Emitter:
    """Angular fall-off μ of the scene plane's radiance.

    μ = cos(atan(Δz / D))^falloff_vertical · cos(atan(Δx / D))^falloff_horizontal,
    Δ = scene point − wall point. ``matlab_vertical_axis`` reproduces the
    published MATLAB code, which evaluates Δz with the wall's vertical axis
    mirrored about the centre of the field of view (a compatibility switch;
    the default is the geometrically consistent model). ``fit_falloff``
    names the axes ("vertical", "horizontal") whose exponent the job fits
    to the capture (:mod:`periscope.engine.calibrate.falloff`); the
    exponents above are then its nominal values.
    """

    falloff_vertical: float = 20.0
    falloff_horizontal: float = 1.0
    matlab_vertical_axis: bool = False
    fit_falloff: tuple[str, ...] = ()


@dataclass(frozen=True)
class SearchBox:
    """Bounds of the anchor position for localization, metres."""

    x: Range
    y: Range
    z: Range


#: Colour filter layouts accepted for files that carry none (MATLAB captures).
CFA_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")


@dataclass(frozen=True)
class Camera:
    """Where the wall is in the photo, and what the photo's files do not say.

    Attributes
    ----------
    corners : ((u, v), × 4) or None
        Photo pixel positions of the wall rectangle's top-left, top-right,
        bottom-right and bottom-left corners (sensor coordinates, see
        :mod:`periscope.engine.capture.rectify`); the wall region is rectified to the
        wall grid by the projective map they define.
    crop : (u0, v0, u1, v1) or None
        An axis-aligned wall region (the simple case); neither: the whole image.
    cfa : str
        The 2 × 2 colour filter layout, top-left first, of raw mosaics whose
        files do not record it (the published dataset's MATLAB files); raw
        camera files always use the layout they record.
    burst_tolerance : float
        A frame of a burst whose mean (per second of exposure) differs from
        the median frame's by more than this fraction is rejected.
    """

    corners: tuple[tuple[float, float], ...] | None = None
    crop: tuple[float, float, float, float] | None = None
    cfa: str = "RGGB"
    burst_tolerance: float = 0.1
