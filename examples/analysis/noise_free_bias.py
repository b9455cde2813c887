"""Where the localization lands without noise, with each part of the simulator's finer model.

The benchmark's captures differ from the inverting model in three ways:
the scene is drawn with 2 × 2 pixels per patch (``k``), each wall pixel is
the mean of 2 × 2 points (``wall_oversample``), and the patches are
integrated on twice as many cells (``fine``). This script renders each
scene without noise (``photons=inf``; 20 % ambient light) with each of
those switched on or off and prints the error of ``localize_occluder``,
so that what is bias and what is noise can be told apart. Takes about half
a minute per capture on two cores (30 captures by default).

    python examples/analysis/noise_free_bias.py
"""

from __future__ import annotations

import numpy as np
from periscope.engine.localize import localize_occluder
from periscope.engine.model.setup import load_setup
from periscope.engine.sim.scenes import SYNTHETIC_SCENES
from periscope.engine.sim.simulate import (
    CaptureModel,
    draw_builtin_scene,
    fine_transport,
    oversampled_shape,
    simulate_capture,
)

#: what differs from the inverting model: (fine, wall_oversample, scene pixels per patch axis)
VARIANTS = {
    "all three (the benchmark)": (2, 2, 2),
    "scene detail only": (1, 1, 2),
    "wall area and finer cells": (2, 2, 1),
    "scene detail and wall area": (1, 2, 2),
    "scene detail and finer cells": (2, 1, 2),
    "none (the inverse crime)": (1, 1, 1),
}


def main() -> None:
    setup = load_setup("nature2019")
    truth = np.asarray(setup.occluder.position)
    for label, (fine, oversample, k) in VARIANTS.items():
        model = CaptureModel(photons=np.inf, ambient=0.2, fine=fine, wall_oversample=oversample)
        a = fine_transport(setup, truth, model, scene_shape=oversampled_shape(setup, k))
        for name in SYNTHETIC_SCENES:
            drawn, _ = draw_builtin_scene(name, setup, oversample=k)
            y = simulate_capture(setup, drawn, truth, model=model, transport=a)
            error = (np.asarray(localize_occluder(setup, y).position) - truth) * 1e3
            print(
                f"{label:30s} {name:9s} error x, y, z {np.round(error, 2)} mm "
                f"(|e| {np.linalg.norm(error):.2f})",
                flush=True,
            )


if __name__ == "__main__":
    main()
