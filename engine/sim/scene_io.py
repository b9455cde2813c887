"""Reading a hidden-scene image for the simulator (PNG, JPEG, NPY).

8-bit images are taken as sRGB-encoded and decoded to linear radiance;
``.npy`` arrays are taken as linear already. The result is resized to the
setup's scene shape by area averaging.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from periscope.engine.arrays import resize_area, srgb_to_linear
from periscope.engine.capture.npy import read_npy_checked
from periscope.engine.errors import InputError
from periscope.engine.sim.scenes import BUILTIN_SCENES, builtin_scene

#: Largest image (pixels) decoded; larger files are refused before decoding.
MAX_SCENE_PIXELS = 50_000_000


def load_scene(source: str, shape: tuple[int, int]) -> NDArray[np.float64]:
    """A scene image at ``shape``: a built-in name or a PNG/JPEG/NPY file.

    Returns
    -------
    ndarray, shape (rows, cols, 3), float64, linear radiance, non-negative
    """
    if source in BUILTIN_SCENES and not Path(source).exists():
        return builtin_scene(source, shape)
    path = Path(source)
    if not path.is_file():
        raise InputError(
            f"scene {source}: no such file or built-in scene ({', '.join(BUILTIN_SCENES)})"
        )
    if path.suffix.lower() == ".npy":
        img = _load_npy(path)
    else:
        img = _load_picture(path)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4) or min(img.shape[:2]) < 1:
        raise InputError(f"scene {path.name}: expected an (h, w, 3) image, got shape {img.shape}")
    img = img[:, :, :3]
    if not np.all(np.isfinite(img)) or img.min() < 0:
        raise InputError(f"scene {path.name}: values must be finite and non-negative")
    return resize_area(img, shape)


def _load_npy(path: Path) -> NDArray[np.float64]:
    if path.stat().st_size > 16 * MAX_SCENE_PIXELS * 4:
        raise InputError(f"scene {path.name}: file is too large")
    try:
        return read_npy_checked(path).astype(np.float64)
    except InputError as exc:
        raise InputError(f"scene {exc}") from None


def _load_picture(path: Path) -> NDArray[np.float64]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            if im.width * im.height > MAX_SCENE_PIXELS:
                raise InputError(f"scene {path.name}: {im.width}x{im.height} pixels is too large")
            bits16 = im.mode in ("I;16", "I;16B", "I", "I;16L")
            arr = np.asarray(im.convert("I") if bits16 else im.convert("RGB"))
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as exc:
        raise InputError(f"scene {path.name}: cannot decode image ({exc})") from None
    if bits16:
        return arr.astype(np.float64) / 65535.0
    return srgb_to_linear(arr.astype(np.float64) / 255.0)
