"""Whether four photo points can be the corners of the wall rectangle.

Pixel coordinates of the sensor: u to the right, v down (see
:mod:`periscope.engine.capture.rectify`). The setup validates
``[camera] corners`` with this; ingestion rectifies by them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def quadrilateral_problem(corners: Sequence[Sequence[float]]) -> str | None:
    """Why ``corners`` is not a usable wall quadrilateral, or None when it is.

    The four points must be distinct and form a strictly convex quadrilateral
    in the order top-left, top-right, bottom-right, bottom-left, which in
    image coordinates (v down) turns clockwise: every cross product
    (p[k+1] − p[k]) × (p[k+2] − p[k+1]) is positive.
    """
    p = np.asarray(corners, dtype=np.float64)
    if p.shape != (4, 2) or not np.all(np.isfinite(p)):
        return "expected four [u, v] pairs of finite numbers"
    e = np.roll(p, -1, axis=0) - p
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    scale = float(np.max(np.abs(e))) ** 2
    if scale == 0 or np.any(np.abs(cross) <= 1e-9 * scale):
        return "three corners lie on a line (or two coincide): not a quadrilateral"
    if np.all(cross < 0):
        return (
            "the corners run counter-clockwise in the photo; give them as top-left, "
            "top-right, bottom-right, bottom-left"
        )
    if not np.all(cross > 0):
        return "not a convex quadrilateral (corners crossed or out of order)"
    return None
