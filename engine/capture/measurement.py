"""The measurement: a wall image plus what is known about how it was taken."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Measurement:
    """A capture reduced to the setup's wall grid.

    Attributes
    ----------
    data : ndarray, (rows, cols, 3), float64
        Linear wall irradiance per colour channel (arbitrary units), row 0 at
        the top of the wall region, column 0 at its smallest x.
    sources : list of str
        File names the data came from.
    metadata : dict
        Exposure, saturation, camera and anything else ingestion learnt.
    channel_gains : (float, float, float) or None
        White-balance gains to apply to a reconstruction (from raw metadata).
    ground_truth : ndarray or None
        The hidden scene when known (simulations, the published dataset).
    """

    data: NDArray[np.float64]
    sources: list[str] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    channel_gains: tuple[float, float, float] | None = None
    ground_truth: NDArray[np.float64] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the wall grid."""
        return (int(self.data.shape[0]), int(self.data.shape[1]))
