"""The scale of the reconstruction's vertical difference, from the setup's geometry.

The reconstruction fits the differenced wall image (equation 7). Taken
between neighbouring rows, the difference D_v weights vertical frequency f
(cycles per wall row) by 4 sin²(πf): most where a capture holds the least
of the scene. The scene is modelled patch by patch; seen from the wall
through the occluder, a patch of height h_p (m) at the scene plane spans

.. math::

    s = h_p \\frac{D - y_o}{y_o}

metres of wall (D the wall's distance, y_o the occluder's depth from the
scene plane, its bounding box's centre): the vertical shadow of one patch.
Wall detail finer than s carries what lies inside a patch, which the
reconstruction cannot represent, and the capture's noise, demosaicing
and model error. The difference is therefore taken at the scale

.. math::

    \\sigma = \\kappa \\, s / h_w

wall rows (h_w the wall pixel's height), a derivative of Gaussian
(:class:`~periscope.engine.inverse.operators.VerticalDifference`), with
κ = :data:`SCALE_PER_SHADOW`. κ was read off simulated captures of
``nature2019`` at the true position (the image's PSNR over σ in rows; the
figures and the real capture it is reported on are in ``docs/decisions.md``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.model.setup import Setup

#: κ: the difference's Gaussian σ per vertical patch shadow on the wall.
SCALE_PER_SHADOW = 0.8


def patch_shadow_rows(setup: Setup, position: Sequence[float] | NDArray) -> float:
    """s / h_w of the module docstring: one scene patch's vertical shadow, in wall rows."""
    tris = setup.occluder.triangles(np.asarray(position, dtype=np.float64))
    depths = tris[..., 1]
    depth = 0.5 * (float(depths.min()) + float(depths.max()))
    distance = setup.wall.distance
    depth = min(max(depth, 1e-3 * distance), (1 - 1e-3) * distance)
    wall_row = (setup.wall.z_range[1] - setup.wall.z_range[0]) / setup.wall.shape[0]
    return setup.scene.patch_height * (distance - depth) / depth / wall_row


def difference_scale(
    setup: Setup, position: Sequence[float] | NDArray, *, per_shadow: float = SCALE_PER_SHADOW
) -> float:
    """σ (wall rows) of the reconstruction's vertical difference: κ times a patch's shadow.

    Parameters
    ----------
    setup : Setup
    position : (x, y, z)
        The occluder's anchor, metres.
    per_shadow : float
        κ of the module docstring; 0 gives the plain difference of
        neighbouring rows.
    """
    if per_shadow == 0:
        return 0.0
    return float(per_shadow * patch_shadow_rows(setup, position))


def reconstruction_system(
    a: NDArray,
    setup: Setup,
    position: Sequence[float] | NDArray,
    *,
    difference: bool = True,
    scale: float | None = None,
) -> NormalSystem:
    """The reconstruction's normal system of Â = A(position), its difference at the setup's scale.

    ``scale`` (σ in wall rows) overrides :func:`difference_scale`.
    """
    sigma = difference_scale(setup, position) if scale is None else float(scale)
    return NormalSystem.build(a, setup.wall.shape, difference=difference, smoothing=sigma)
