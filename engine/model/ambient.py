"""The room light's shape on the wall grid: a plane tilted in x and z, mean one."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from periscope.engine.model.setup import Setup


def ambient_pattern(setup: Setup, tilt: tuple[float, float]) -> NDArray[np.float64]:
    """Smooth background shape on the wall grid, (rows, cols), mean 1."""
    rows, cols = setup.wall.shape
    v, u = np.meshgrid(np.linspace(1, -1, rows), np.linspace(-1, 1, cols), indexing="ij")
    pattern = 1.0 + tilt[0] * u + tilt[1] * v
    return pattern / pattern.mean()
