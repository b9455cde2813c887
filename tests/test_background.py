"""The background projector P that follows the vertical difference."""

import numpy as np
from periscope.engine.inverse.normal import background_model
from periscope.engine.inverse.operators import BackgroundProjector, VerticalDifference, dottest


def test_projector_passes_dot_test_and_is_idempotent():
    p = BackgroundProjector((9, 7))
    assert dottest(p, rng=np.random.default_rng(3))
    x = np.random.default_rng(4).standard_normal(63)
    once = p.matvec(x)
    np.testing.assert_allclose(p.matvec(once), once, atol=1e-12)


def test_room_light_sloping_in_z_and_x_is_cancelled_exactly():
    rows, cols = 12, 10
    v, u = np.meshgrid(np.linspace(1, -1, rows), np.linspace(-1, 1, cols), indexing="ij")
    # anything constant along columns, plus z-slope, x*z and z^2 terms
    light = np.cos(3 * u) + 0.4 * v + 0.2 * u * v + 0.1 * v**2
    out = background_model(light.reshape(-1, 1), (rows, cols), difference=True)
    assert np.abs(out).max() < 1e-12
    # while a shadow-like feature survives
    feature = np.exp(-((u - 0.2) ** 2 + (v + 0.1) ** 2) / 0.05)
    kept = background_model(feature.reshape(-1, 1), (rows, cols), difference=True)
    assert np.linalg.norm(kept) > 0.5 * np.linalg.norm(
        VerticalDifference((rows, cols)).matvec(feature.ravel())
    )
