"""Reading ``.npy`` files from untrusted sources: header first, no pickles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError

#: Largest array accepted, in elements.
MAX_ELEMENTS = 200_000_000


def read_npy_checked(path: Path) -> NDArray:
    """Load a ``.npy`` after checking its header (dtype, size); no pickles."""
    try:
        with path.open("rb") as fh:
            major, minor = np.lib.format.read_magic(fh)
            if (major, minor) == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            elif major in (2, 3):
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy version {major}.{minor}")
    except (ValueError, OSError, SyntaxError) as exc:
        raise InputError(f"{path.name}: not a valid .npy file ({exc})") from None
    if dtype.hasobject or dtype.kind not in "uif":
        raise InputError(f"{path.name}: expected a real numeric array, got dtype {dtype}")
    if int(np.prod(shape, dtype=np.int64)) > MAX_ELEMENTS:
        raise InputError(f"{path.name}: array of shape {shape} is too large")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path.name}: cannot read array ({exc})") from None
