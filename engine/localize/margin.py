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
search (``docs/decisions.md``, Model error). At the position found they
do tell: with ``[scene] fit_margin = true`` the reconstruction's margin is
the candidate whose held-out error is least (:func:`choose_margin`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from numpy.typing import NDArray
from periscope.engine.inverse.difference_scale import reconstruction_system
from periscope.engine.inverse.reconstruct import Reconstruction, reconstruct_scene
from periscope.engine.model.grids import Emitter
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel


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


#: The margins, as fractions of the window, that ``[scene] fit_margin`` chooses among.
MARGIN_CANDIDATES = (0.0, 0.1, 0.2)

#: The fraction by which a wider margin must lower Σ_c χ²/ν to be chosen: dark
#: beyond the window, the quick grids' honest captures (seeds 5–7) gave a wider
#: margin 5–9 % lower sums by chance.
MARGIN_GAIN = 0.10


@dataclass(frozen=True)
class MarginChoice:
    """The margin the data chose, and what chose it.

    Attributes
    ----------
    fractions : tuple of float
        The candidates (:data:`MARGIN_CANDIDATES`).
    heldout_chi2 : tuple of tuple of float
        Per candidate, the held-out χ²/ν per channel of its reconstruction
        (:class:`~periscope.engine.inverse.cross_validation.ModelError`).
    chosen : float
        The candidate taken (:func:`choose_margin`).
    """

    fractions: tuple[float, ...]
    heldout_chi2: tuple[tuple[float, ...], ...]
    chosen: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly record (for result files)."""
        return {
            "fractions": list(self.fractions),
            "heldout_chi2": [list(c) for c in self.heldout_chi2],
            "chosen": self.chosen,
        }


@dataclass(frozen=True)
class MarginTrial:
    """One candidate's modelled setup, margin, transport matrix and reconstruction."""

    setup: Setup
    margin: SceneMargin
    transport: NDArray
    reconstruction: Reconstruction


def choose_margin(
    setup: Setup,
    y: NDArray,
    position: Sequence[float],
    *,
    emitter: Emitter | None = None,
    scale: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> tuple[MarginChoice, MarginTrial]:
    """The margin whose reconstruction predicts held-out wall columns best.

    Each candidate f of :data:`MARGIN_CANDIDATES` is modelled (the window
    widened by f on each side), reconstructed at ``position`` with the
    automatic λ, and scored by the held-out χ²/ν of its blocked
    cross-validation summed over the channels; from the window alone, a
    wider candidate is taken where its sum is more than
    :data:`MARGIN_GAIN` below the one taken so far. Light from
    beyond the window that a candidate leaves out is predicted from nowhere
    in the held-out columns, and a margin over a dark surround only adds
    unknowns: on the honest renderer's bars capture lit 20 % beyond the
    window χ²/ν fell from 35/61/20 (f = 0) to 1.05/1.04/1.20 (f = 0.2),
    on the pipeline simulator's dark-surround mushroom it rose from
    1.06/1.09/1.06 to 1.07/1.10/1.08 at f = 0.1 (``docs/decisions.md``).

    Parameters
    ----------
    setup : Setup
    y : ndarray (rows, cols, 3)
    position : (x, y, z)
        The occluder's anchor, metres.
    emitter : Emitter, optional
        The fall-off to model (a calibration's), else the setup's.
    scale : float, optional
        σ of the difference in wall rows (the setup's rule when None).
    progress : callable, optional
        ``progress(fraction)``.

    Returns
    -------
    MarginChoice, and the chosen candidate's :class:`MarginTrial`
    """
    trials, scores = [], []
    for i, fraction in enumerate(MARGIN_CANDIDATES):
        trial = dataclasses.replace(
            setup, scene=dataclasses.replace(setup.scene, margin=fraction, fit_margin=False)
        )
        work, margin = modelled_setup(trial)
        if emitter is not None:
            work = dataclasses.replace(work, emitter=emitter)
        a = TransportModel(work).matrix(position)
        system = reconstruction_system(a, work, position, scale=scale)
        rec = reconstruct_scene(system, y, scene_shape=work.scene.shape)
        chi2 = tuple(float(v) for v in rec.diagnostics["model_error"]["heldout_chi2"])
        trials.append(MarginTrial(work, margin, a, rec))
        scores.append(chi2)
        if progress is not None:
            progress((i + 1) / len(MARGIN_CANDIDATES))
    best = 0
    totals = [sum(s) for s in scores]
    for i in range(1, len(totals)):
        if totals[i] < (1.0 - MARGIN_GAIN) * totals[best]:
            best = i
    choice = MarginChoice(MARGIN_CANDIDATES, tuple(scores), MARGIN_CANDIDATES[best])
    return choice, trials[best]
