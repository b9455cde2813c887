"""The position's uncertainty: the quadratic's maths, the patch's shadow, the decision, a capture.

The maths is checked on criteria whose covariance is known (a Gaussian's
−2 log L is a paraboloid); the shadow scale against an independent ray
formula; the uncertainty itself on small simulated captures (the
``nature2019`` geometry on a 32 × 32 wall and an 8 × 10 scene grid, as in
``tests/test_localize.py``), where its σ must cover the errors of stage 4's
estimate over a few noise draws.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import TRUE_POSITION, small_setup
from periscope.engine.inverse.evidence import SceneEvidence
from periscope.engine.localize import (
    EvidenceConfig,
    UncertaintyConfig,
    estimate_uncertainty,
    polish_by_evidence,
    shadow_scale,
)
from periscope.engine.localize.curvature import stencil
from periscope.engine.localize.uncertainty import (
    covariance_from_hessian,
    fit_quadratic,
    from_curvature,
    untrusted_axes,
)
from periscope.engine.model.setup import load_setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, simulate_capture
from threadpoolctl import threadpool_limits

#: A correlated covariance (m²): σ of 2, 3 and 1.5 mm, x and y correlated by 0.6.
COVARIANCE = np.array(
    [
        [4.0e-6, 0.6 * 2e-3 * 3e-3, 0.0],
        [0.6 * 2e-3 * 3e-3, 9.0e-6, -0.2 * 3e-3 * 1.5e-3],
        [0.0, -0.2 * 3e-3 * 1.5e-3, 2.25e-6],
    ]
)


def gaussian_criterion(points: np.ndarray, minimum, covariance=COVARIANCE) -> np.ndarray:
    """−2 log L (+ 12.3) of a Gaussian with this minimum and covariance, at each point."""
    u = np.atleast_2d(points) - np.asarray(minimum)
    return 12.3 + np.einsum("ki,ij,kj->k", u, np.linalg.inv(covariance), u)


# ------------------------------------------------------------- the maths


def test_quadratic_fit_of_a_paraboloid_recovers_its_covariance_and_minimum() -> None:
    """On the stencil around a point 1–2 mm off the minimum, and on scattered points:
    Σ = 2 H⁻¹ is the paraboloid's covariance and centre − H⁻¹g its minimum."""
    minimum = np.array(TRUE_POSITION)
    centre = minimum + [0.0015, -0.001, 0.002]
    steps = np.array([0.004, 0.006, 0.003])
    scattered = centre + np.random.default_rng(3).normal(0.0, 0.005, (40, 3))
    for points in (stencil(centre, steps), scattered):
        fit = fit_quadratic(points, gaussian_criterion(points, minimum), centre=centre, scale=steps)
        assert fit is not None
        np.testing.assert_allclose(
            covariance_from_hessian(fit.hessian), COVARIANCE, rtol=1e-7, atol=1e-15
        )
        np.testing.assert_allclose(centre - np.linalg.solve(fit.hessian, fit.gradient), minimum)
        assert fit.residual < 1e-6
    # inflated by χ²/ν = 4: σ twice as wide
    inflated = covariance_from_hessian(fit.hessian, inflation=4.0)
    assert inflated is not None
    np.testing.assert_allclose(inflated, 4.0 * COVARIANCE, rtol=1e-7, atol=1e-15)


def test_quadratic_fit_needs_ten_finite_points_that_determine_it() -> None:
    centre, steps = np.array(TRUE_POSITION), np.full(3, 0.005)
    points = stencil(centre, steps)
    values = gaussian_criterion(points, centre)
    assert fit_quadratic(points[:9], values[:9], centre=centre, scale=steps) is None
    holed = values.copy()
    holed[[1, 5, 8, 11]] = [np.nan, np.inf, np.nan, np.nan]  # 9 finite left
    assert fit_quadratic(points, holed, centre=centre, scale=steps) is None
    on_a_line = centre + np.outer(np.linspace(-1, 1, 15), steps)
    line_values = gaussian_criterion(on_a_line, centre)
    assert fit_quadratic(on_a_line, line_values, centre=centre, scale=steps) is None
    # a saddle (the criterion falls along z) has no covariance
    saddle = np.diag([1e6, 1e6, -1e6])
    assert covariance_from_hessian(saddle) is None


def test_shadow_scale_moves_the_shadow_by_one_patch_along_each_axis() -> None:
    """An independent ray formula: a ray from the wall point w through the occluder
    point o meets the scene plane at w + (o − w)·D/(D − o_y). Moved by Δx (Δz), every
    ray's end moves by one patch width (height); moved in depth by Δy, the root mean
    square over the wall's pixels of the ends' shift, in patches, is one."""
    setup = load_setup("nature2019")
    d = setup.wall.distance
    wp, hp = setup.scene.patch_width, setup.scene.patch_height
    p = np.array(TRUE_POSITION)
    # the plate's bounding box with its stand, which runs down to the floor
    plate_w, plate_h = 0.077, 0.075
    centre = np.array([p[0] + plate_w / 2, p[1], (p[2] + plate_h) / 2])
    wx, wz = np.meshgrid(setup.wall.column_x(), setup.wall.row_z())

    def ends(o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = d / (d - o[1])
        return wx + t * (o[0] - wx), wz + t * (o[2] - wz)

    dx, dy, dz = shadow_scale(setup, p)
    x0, z0 = ends(centre)
    x1, _ = ends(centre + [dx, 0.0, 0.0])
    _, z1 = ends(centre + [0.0, 0.0, dz])
    np.testing.assert_allclose(x1 - x0, wp, rtol=1e-9)
    np.testing.assert_allclose(z1 - z0, hp, rtol=1e-9)
    eps = 1e-4  # the depth's shift is linear in a small move
    xe, ze = ends(centre + [0.0, eps * dy, 0.0])
    shift = np.sqrt(np.mean(((xe - x0) / wp) ** 2 + ((ze - z0) / hp) ** 2)) / eps
    assert shift == pytest.approx(1.0, rel=1e-3)
    # nature2019: about half a centimetre across, 0.8 cm in depth
    assert 0.4 < 100 * dx < 0.6 and 0.4 < 100 * dz < 0.6 and 0.6 < 100 * dy < 1.0


# ----------------------------------------------------------- the decision


def decide(sigma_in_shadows, *, misfit=(1.0, 1.0, 1.0), edit=None):
    """from_curvature on a stencil of a Gaussian criterion with σ = these many shadows."""
    setup = load_setup("nature2019")
    p = np.array(TRUE_POSITION)
    shadow = shadow_scale(setup, p)
    covariance = np.diag((np.asarray(sigma_in_shadows) * shadow) ** 2)
    points = stencil(p, shadow)
    values = gaussian_criterion(points, p, covariance)
    if edit is not None:
        edit(values)
    return from_curvature(setup, p, points, values, misfit=misfit, step=shadow), shadow


def test_trusted_while_sigma_is_within_the_patch_shadow_and_not_beyond() -> None:
    fine, shadow = decide([0.3, 0.5, 0.2])
    assert fine.trusted is True and fine.warning() is None and fine.reason is None
    assert fine.sigma is not None
    np.testing.assert_allclose(fine.sigma, [0.3, 0.5, 0.2] * shadow, rtol=1e-7)
    assert fine.contrast == pytest.approx(1 / 0.5**2, rel=1e-6)  # min (shadow/σ)²
    record = fine.to_dict()
    assert record["trusted"] is True and record["method"] == "evidence-curvature"
    np.testing.assert_allclose(record["sigma_cm"], 100 * fine.sigma)
    np.testing.assert_allclose(record["shadow_scale_cm"], 100 * shadow)
    assert np.array(record["covariance_m2"]).shape == (3, 3) and record["warning"] is None

    wide, _ = decide([0.3, 2.0, 0.2])
    assert wide.trusted is False
    warning = wide.warning()
    assert warning is not None and "sigma" in warning and "along y" in warning
    assert untrusted_axes(wide.sigma, wide.shadow) == ["y"]

    # χ²/ν = 9 in one channel: σ three times wider, past the shadow along y
    inflated, _ = decide([0.3, 0.5, 0.2], misfit=(1.2, 9.0, 2.0))
    assert inflated.inflation == 9.0 and inflated.trusted is False
    assert inflated.sigma is not None
    np.testing.assert_allclose(inflated.sigma, 3 * np.array([0.3, 0.5, 0.2]) * shadow)


def test_not_trusted_where_a_point_a_shadow_away_is_as_likely_or_it_is_not_convex() -> None:
    """A narrow basin whose neighbour one shadow along x is as likely (the patch
    lattice's ripple), and a criterion falling along z: neither is trusted."""

    def neighbour(values: np.ndarray) -> None:
        values[1] = values[0] + 0.5  # the stencil's +x point

    ripple, _ = decide([0.2, 0.2, 0.2], edit=neighbour)
    assert ripple.trusted is False and ripple.contrast == pytest.approx(0.5)
    assert ripple.warning() is not None and "as likely" in ripple.warning()

    def falls_along_z(values: np.ndarray) -> None:
        values[5:7] = values[0] - 3.0  # ± z

    falling, _ = decide([0.2, 0.2, 0.2], edit=falls_along_z)
    assert falling.trusted is False and falling.covariance is None
    assert falling.to_dict()["sigma_cm"] is None and "not convex" in (falling.warning() or "")


# ----------------------------------------------------------- on captures


def small() -> object:
    return small_setup(wall=(32, 32), scene=(8, 10), subsamples=4)


def stage_4(setup, seed: int, photons: float):
    model = CaptureModel(photons=photons, ambient=0.2, ambient_tilt=(0.3, -0.2))
    y = simulate_capture(
        setup, builtin_scene("letters", setup.scene.shape), TRUE_POSITION, model=model, seed=seed
    )
    config = EvidenceConfig(steps=(0.002, 0.003, 0.002), max_evaluations=60)
    start = np.add(TRUE_POSITION, [0.002, -0.003, 0.001])
    best, trace, _ = polish_by_evidence(setup, y, start, config=config)
    return y, best, trace, config


def test_uncertainty_of_small_captures_covers_their_errors() -> None:
    """Three noise draws at 1e5 photo-electrons: on each axis every error is within
    4 σ, and the errors' root mean square over the draws is within a factor of 4 of
    σ (measured: 0.4, 1.9 and 1.1 σ in x, y and z; at 1e6 the simulator's finer
    model biases depth by 2–4 σ, which the curvature cannot see)."""
    setup = small()
    errors, sigmas = [], []
    with threadpool_limits(limits=1, user_api="blas"):
        for seed in range(3):
            y, best, trace, config = stage_4(setup, seed, 1e5)
            u, landscape, n = estimate_uncertainty(
                setup, y, best, trace, config=UncertaintyConfig(), evidence=config
            )
            assert u.method == "evidence-curvature" and u.trusted is True, u.reason
            assert u.covariance is not None and u.sigma is not None
            np.testing.assert_allclose(u.covariance, u.covariance.T)
            assert np.all(np.linalg.eigvalsh(u.covariance) > 0)
            assert np.all(np.isfinite(u.sigma)) and np.all(u.sigma > 0)
            # the centre is stage 4's end: its value is the search's, not evaluated again
            assert n == u.evaluations == 12 and u.seconds > 0
            assert landscape is not None and len(landscape["values"]) == 13
            np.testing.assert_allclose(landscape["points"][0], best)
            final = trace["refined"] or trace
            assert landscape["values"][0] == final["end_value"]
            if seed == 0:
                # which a fresh evaluation at the same grids and α reproduces
                grid = setup.with_scene_shape(tuple(final["scene_shape"]))
                again = SceneEvidence(y, grid.scene.shape, smoothness=config.smoothness)
                again.alpha = np.asarray(final["alpha"])
                fresh = again.value(TransportModel(grid).matrix(tuple(best)))
                assert fresh == pytest.approx(final["end_value"], abs=0.05)
            assert u.inflation is not None and u.inflation >= 1.0
            errors.append(np.abs(best - TRUE_POSITION))
            sigmas.append(u.sigma)
    err, sigma = np.array(errors), np.array(sigmas)
    print("errors mm", np.round(1000 * err, 2), "sigma mm", np.round(1000 * sigma, 2))
    assert np.all(err <= 4 * sigma)
    ratio = np.sqrt(np.mean(err**2, axis=0)) / np.mean(sigma, axis=0)
    assert np.all((ratio >= 0.25) & (ratio <= 4.0)), ratio


def test_without_stage_4_or_with_its_end_rejected_there_is_no_covariance() -> None:
    setup = small()
    y, best, trace, config = stage_4(setup, 0, 1e6)
    none, landscape, n = estimate_uncertainty(
        setup, y, best, None, config=UncertaintyConfig(), evidence=None
    )
    assert none.covariance is None and none.trusted is None and n == 0 and landscape is None
    assert none.method == "none" and "stage 4" in (none.reason or "")
    assert none.warning() is None
    kept = dict(trace, kept_start=True)
    rejected, _, n = estimate_uncertainty(
        setup, y, best, kept, config=UncertaintyConfig(), evidence=config
    )
    assert rejected.trusted is False and n == 0 and "stage 3" in (rejected.warning() or "")
    # a threshold of a thousandth of a shadow: this σ is then too wide
    strict = dataclasses.replace(UncertaintyConfig(), threshold=1e-3)
    tight, _, _ = estimate_uncertainty(setup, y, best, trace, config=strict, evidence=config)
    assert tight.trusted is False and "sigma" in (tight.warning() or "")
