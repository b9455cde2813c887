"""Light from beyond the reconstruction window: a margin of patches around it.

The wall sees the whole scene plane, not only the window a user asks to
see. A patch beyond the window lights the wall through the occluder's
shadow as a patch inside does; left out of the model, its penumbrae are
explained by wrong patches inside the window and by a wrong position. With
``[scene] margin = f`` in the setup the job models the window widened by
⌈f · rows⌉ patches above and below and ⌈f · cols⌉ left and right (the same
patches), localizes and reconstructs on that grid, and crops the image to
the window. N grows by the factor (1 + 2f)²: the Grams of stages 3 and 4
and of the reconstruction by its square.

Whether a capture needs it is the user's knowledge of the room, like the
window itself: a monitor in a dark room does not, a lit room does. The
data alone do not tell at a wrong position: there the window's own patches
absorb the light from beyond; and where nothing lies beyond, the margin's
patches absorb a wrong position's misfit instead and can mislead the
search (``docs/decisions.md``, Model error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numpy.typing import NDArray
from periscope.engine.model.setup import Setup


@dataclass(frozen=True)
class SceneMargin:
    """Patches modelled beyond the window on each side.

    Attributes
    ----------
    rows, cols : int
        Patches added above and below, and left and right, of the window.
    """

    rows: int = 0
    cols: int = 0

    @property
    def modelled(self) -> bool:
        """Whether any margin is modelled."""
        return self.rows > 0 or self.cols > 0

    def to_dict(self) -> dict[str, int]:
        """A JSON-friendly record (for result files)."""
        return {"rows": self.rows, "cols": self.cols}


def margin_patches(scene_shape: tuple[int, int], fraction: float) -> SceneMargin:
    """The margin of ``fraction`` of the window on each side, in whole patches
    (⌈fraction · rows⌉, ⌈fraction · cols⌉)."""
    if not (math.isfinite(fraction) and fraction >= 0):
        raise ValueError(f"margin fraction must be finite and not negative, got {fraction}")
    return SceneMargin(math.ceil(fraction * scene_shape[0]), math.ceil(fraction * scene_shape[1]))


def modelled_setup(setup: Setup) -> tuple[Setup, SceneMargin]:
    """The setup the job models, and its margin: ``setup`` with its window widened
    by ``setup.scene.margin`` (itself where the margin is 0)."""
    margin = margin_patches(setup.scene.shape, setup.scene.margin)
    if not margin.modelled:
        return setup, margin
    return setup.with_scene_margin(margin.rows, margin.cols), margin


def crop_to_window(image: NDArray, margin: SceneMargin) -> NDArray:
    """The window's part of an image (rows, cols, …) reconstructed on the widened grid."""
    r, c = margin.rows, margin.cols
    return image[r : image.shape[0] - r, c : image.shape[1] - c]
