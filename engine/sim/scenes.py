"""Built-in hidden scenes: four drawn by code and four natural photographs.

Each function returns a linear-radiance RGB image, float64 in [0, 1], of
shape (rows, cols, 3) in scene-image orientation (row 0 at the top, column 0
at the largest x, i.e. as seen from the wall). Shapes are arbitrary: the
drawings are defined on normalized coordinates or as small bitmaps scaled by
nearest-neighbour sampling; the photographs (:data:`PHOTOGRAPHS`) are the
colour sample images that scikit-image ships with its wheel (no copy in
this repository, nothing downloaded), each released into the public domain
or under CC0 by its photographer (see their docstrings in ``skimage.data``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.float64]

_FONT = {  # 5 x 7 glyphs, '#' = lit
    "P": ["####.", "#...#", "#...#", "####.", "#....", "#....", "#...."],
    "S": [".####", "#....", "#....", ".###.", "....#", "....#", "####."],
    "B": ["####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."],
    "U": ["#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."],
}

_FIGURE = [  # a mushroom, 12 x 12, palette indices
    "....3333....",
    "..33311333..",
    ".3311113333.",
    ".3333333113.",
    "331133331133",
    "331133333333",
    "333333113333",
    "..22222222..",
    "....2222....",
    "....2442....",
    "....2222....",
    "..55555555..",
]
_PALETTE = {
    ".": (0.02, 0.02, 0.05),
    "1": (1.0, 1.0, 1.0),
    "2": (0.95, 0.85, 0.6),
    "3": (0.9, 0.08, 0.05),
    "4": (0.2, 0.12, 0.05),
    "5": (0.1, 0.6, 0.15),
}


def _scale_bitmap(bitmap: Image, shape: tuple[int, int]) -> Image:
    rows = (np.arange(shape[0]) * bitmap.shape[0]) // shape[0]
    cols = (np.arange(shape[1]) * bitmap.shape[1]) // shape[1]
    return bitmap[rows][:, cols]


def colour_bars(shape: tuple[int, int]) -> Image:
    """Vertical bars: white, yellow, cyan, green, magenta, red, blue, black."""
    colours = np.array(
        [[1, 1, 1], [1, 1, 0], [0, 1, 1], [0, 1, 0], [1, 0, 1], [1, 0, 0], [0, 0, 1], [0, 0, 0]],
        dtype=np.float64,
    )
    return _scale_bitmap(colours[None, :, :], shape)


def letters(shape: tuple[int, int], text: str = "PS") -> Image:
    """Coloured block letters on a dark ground (each letter its own colour)."""
    hues = np.array([[1.0, 0.2, 0.1], [0.1, 0.5, 1.0], [0.2, 0.9, 0.2], [1.0, 0.9, 0.1]])
    glyphs = []
    for i, ch in enumerate(text):
        g = np.array([[c == "#" for c in row] for row in _FONT[ch]], dtype=np.float64)
        g = np.pad(g, 1)
        glyphs.append(g[:, :, None] * hues[i % len(hues)])
    bitmap = np.concatenate(glyphs, axis=1) + 0.03
    return np.clip(_scale_bitmap(bitmap, shape), 0.0, 1.0)


def pixel_figure(shape: tuple[int, int]) -> Image:
    """A pixel-art mushroom (red cap with white spots, stem, grass)."""
    bitmap = np.array([[_PALETTE[c] for c in row] for row in _FIGURE], dtype=np.float64)
    return _scale_bitmap(bitmap, shape)


def smooth_blobs(shape: tuple[int, int], seed: int = 0) -> Image:
    """A smooth 'natural' image: a few coloured Gaussian blobs on a gradient."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid(np.linspace(0, 1, shape[0]), np.linspace(0, 1, shape[1]), indexing="ij")
    img = 0.15 + 0.2 * u[..., None] * rng.uniform(0.2, 1.0, 3)
    for _ in range(5):
        cu, cv = rng.uniform(0.1, 0.9, 2)
        width = rng.uniform(0.08, 0.25)
        blob = np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * width**2))
        img = img + blob[..., None] * rng.uniform(0.0, 0.8, 3)
    return np.clip(img, 0.0, 1.0)


def photograph(name: str, shape: tuple[int, int]) -> Image:
    """scikit-image's sample photograph ``name`` as linear radiance at ``shape``.

    The 8-bit sRGB values are decoded with the sRGB curve (IEC 61966-2-1),
    the picture is cropped about its centre to the aspect ratio of ``shape``
    (cols / rows) and then area-averaged to it, so that no part of it is
    stretched and every output pixel is the mean radiance over its area.
    """
    import skimage.data
    from periscope.engine.arrays import resize_area, srgb_to_linear

    picture = np.asarray(getattr(skimage.data, name)())[:, :, :3]
    h, w = picture.shape[:2]
    aspect = shape[1] / shape[0]
    if w / h > aspect:
        keep = max(1, round(h * aspect))
        picture = picture[:, (w - keep) // 2 : (w - keep) // 2 + keep]
    else:
        keep = max(1, round(w / aspect))
        picture = picture[(h - keep) // 2 : (h - keep) // 2 + keep]
    linear = srgb_to_linear(picture.astype(np.float64) / 255.0)
    return np.clip(resize_area(linear, (int(shape[0]), int(shape[1]))), 0.0, 1.0)


#: The drawn scenes: what ``periscope bench pipeline`` reports by default.
SYNTHETIC_SCENES = ("bars", "letters", "mushroom", "blobs")

#: Natural photographs (:func:`photograph`): an astronaut's portrait, a
#: coffee cup, a cat and a rocket launch.
PHOTOGRAPHS = ("astronaut", "coffee", "chelsea", "rocket")

BUILTIN_SCENES: dict[str, Callable[[tuple[int, int]], Image]] = {
    "bars": colour_bars,
    "letters": letters,
    "mushroom": pixel_figure,
    "blobs": smooth_blobs,
    **{name: functools.partial(photograph, name) for name in PHOTOGRAPHS},
}


def builtin_scene(name: str, shape: tuple[int, int]) -> Image:
    """Draw built-in scene ``name`` (see :data:`BUILTIN_SCENES`) at ``shape``."""
    from periscope.engine.errors import InputError

    try:
        draw = BUILTIN_SCENES[name]
    except KeyError:
        known = ", ".join(BUILTIN_SCENES)
        raise InputError(f"unknown built-in scene '{name}' (built-in: {known})") from None
    return draw(tuple(shape))  # type: ignore[arg-type]
