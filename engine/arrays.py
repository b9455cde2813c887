"""Array utilities every layer may use: exact area resampling and the sRGB curve.

Units are those of the input; nothing here knows about setups or files.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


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
