"""What the noise alone allows: the Cramér–Rao bound of the occluder's position.

For each of the benchmark's scenes (drawn as ``periscope bench pipeline``
draws them, 2 × 2 pixels per patch, 20 % ambient light) at 1e6 and 1e5
photo-electrons, prints the standard deviations of x, y and z that no
unbiased estimate can beat, with the scene (on its 2 × 2 grid) and a
background plane unknown (``periscope.engine.inverse.information``), and the share
of each axis's Fisher information that the unknown scene leaves (the flat
plate's translation symmetry takes most of x's). Compare them
with the benchmark's errors and with ``noise_free_bias.py``: the README's
Accuracy section does. Without read noise the bound scales as 1/√photons,
so each scene is evaluated once, at 1e6. Takes about ten minutes on two
cores.

    python examples/analysis/noise_limit.py
"""

from __future__ import annotations

import numpy as np
from periscope.engine.inverse.information import estimate_position_information
from periscope.engine.model.setup import load_setup
from periscope.engine.sim.scenes import SYNTHETIC_SCENES
from periscope.engine.sim.simulate import draw_builtin_scene


def main() -> None:
    setup = load_setup("nature2019")
    position = setup.occluder.position
    print("scene     photons   sd x, y, z (mm)   correlation x-y   information kept x, y, z")
    for name in SYNTHETIC_SCENES:
        drawn, _ = draw_builtin_scene(name, setup)
        info = estimate_position_information(setup, position, drawn, photons=1e6, ambient=0.2)
        corr = info.covariance[0, 1] / np.sqrt(info.covariance[0, 0] * info.covariance[1, 1])
        # the share of each axis's information that an unknown scene leaves
        kept = np.diag(info.fisher) / np.diag(info.known_scene_fisher)
        for photons in (1e6, 1e5):
            sd = info.standard_deviation * np.sqrt(1e6 / photons)
            print(
                f"{name:9s} {photons:7.0e}   {sd[0] * 1e3:.3f} {sd[1] * 1e3:.3f} "
                f"{sd[2] * 1e3:.3f}        {corr:+.2f}             "
                f"{kept[0]:.4f} {kept[1]:.4f} {kept[2]:.4f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
