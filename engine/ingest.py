"""Captures in: files to a :class:`Measurement` on the setup's wall grid.

Supported here: NumPy arrays (``.npy``), shape (rows, cols, 3), any real
dtype, at the setup's wall shape or larger (area-averaged down to it). The
header is checked before anything is allocated and pickles are refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.measurement import Measurement
from periscope.engine.npy import read_npy_checked
from periscope.engine.scene_io import resize_area
from periscope.engine.setup import Setup


def measurement_from_array(array: NDArray, setup: Setup, *, name: str = "capture") -> Measurement:
    """Validate a (rows, cols, 3) array and bring it to the setup's wall grid."""
    a = np.asarray(array)
    rows, cols = setup.wall.shape
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{name}: expected shape (rows, cols, 3), got {a.shape}")
    if a.shape[0] < rows or a.shape[1] < cols:
        raise InputError(
            f"{name}: {a.shape[0]}x{a.shape[1]} is smaller than the setup's wall grid {rows}x{cols}"
        )
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or infinite values")
    if not np.any(a != 0):
        raise InputError(f"{name}: the image is all zero")
    if a.shape[:2] != (rows, cols):
        a = resize_area(a, (rows, cols))
    return Measurement(a, sources=[name], metadata={"input_shape": list(np.shape(array))})


def load_capture(paths: str | Path | list[str | Path], setup: Setup) -> Measurement:
    """Read a capture file into a :class:`Measurement` at ``setup``'s wall grid.

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    items = paths if isinstance(paths, list) else [paths]
    if len(items) != 1:
        raise InputError("give exactly one capture file (.npy)")
    path = Path(items[0])
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix.lower() != ".npy":
        raise InputError(f"{path.name}: unsupported capture format (expected .npy)")
    return measurement_from_array(read_npy_checked(path), setup, name=path.name)
