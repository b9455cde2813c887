"""Reading a hidden-scene image for the simulator (PNG, JPEG, NPY).

8-bit images are taken as sRGB-encoded and decoded to linear radiance;
``.npy`` arrays are taken as linear already. The result is resized to the
setup's scene shape by area averaging.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.npy import read_npy_checked
from periscope.engine.scenes import BUILTIN_SCENES, builtin_scene

#: Largest image (pixels) decoded; larger files are refused before decoding.
MAX_SCENE_PIXELS = 50_000_000


def srgb_to_linear(v: NDArray) -> NDArray:
    """The sRGB decoding curve (IEC 61966-2-1), values in [0, 1]."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def resize_area(image: NDArray, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Resize an (h, w, c) image to ``shape`` by exact area averaging."""
    h, w = image.shape[:2]

    def weights(n_in: int, n_out: int) -> NDArray[np.float64]:
        edges_in = np.arange(n_in + 1) / n_in
        edges_out = np.arange(n_out + 1) / n_out
        lo = np.maximum(edges_out[:-1, None], edges_in[None, :-1])
        hi = np.minimum(edges_out[1:, None], edges_in[None, 1:])
        wts = np.clip(hi - lo, 0.0, None)
        return wts / wts.sum(axis=1, keepdims=True)

    wr, wc = weights(h, shape[0]), weights(w, shape[1])
    # two matrix products, rows then columns: the three-operand einsum
    # summed over both axes at once in a nested loop (0.4 s for a
    # 126 x 126 image, against a millisecond)
    img = np.asarray(image, dtype=np.float64)
    rows = np.tensordot(wr, img, axes=(1, 0))  # (i, w, c)
    return np.ascontiguousarray(np.einsum("jw,iwc->ijc", wc, rows, optimize=True))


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
