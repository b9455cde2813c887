"""Blocked cross-validation: its fold sums, the λ it picks and the model error it measures."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRUE_POSITION, small_setup
from periscope.engine.errors import InputError
from periscope.engine.inverse.cross_validation import (
    FOLDS,
    build_folds,
    cross_validation_errors,
    fold_of_column,
    refill_folds,
)
from periscope.engine.inverse.normal import NormalSystem, background_model
from periscope.engine.inverse.reconstruct import reconstruct_scene
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim.mismatch import albedo_gain
from scipy.ndimage import gaussian_filter

WALL, SCENE = (48, 48), (8, 10)
NOISE = 0.002


@pytest.fixture(scope="module")
def transport() -> np.ndarray:
    setup = small_setup(wall=WALL, scene=SCENE, subsamples=3)
    return TransportModel(setup).matrix(TRUE_POSITION)


def _scene() -> np.ndarray:
    f = np.ones((*SCENE, 3))
    f[2:5, 3:7, :] = 3.0
    f[:, :, 2] *= 0.5
    return f


def _clean(a: np.ndarray) -> tuple[np.ndarray, float]:
    signal = (a @ _scene().reshape(-1, 3)).reshape(*WALL, 3)
    return signal / signal.max(), float(signal.max())


def test_folds_are_interleaved_bands_of_equal_count() -> None:
    fold = fold_of_column(128)
    assert [int((fold == k).sum()) for k in range(FOLDS)] == [32] * FOLDS
    # bands of 8 columns, fold k = band index mod 4
    assert fold[:8].tolist() == [0] * 8 and fold[8:16].tolist() == [1] * 8
    assert fold[32:40].tolist() == [0] * 8
    # an uneven width still puts every column in some fold, each fold non-empty
    odd = fold_of_column(63)
    assert set(odd.tolist()) == set(range(FOLDS))


@pytest.mark.parametrize("difference", [True, False])
def test_fold_sums_match_the_held_out_rows_of_the_formed_system(difference: bool) -> None:
    """G_k, h_k, (dᵀd)_k equal BᵀB, Bᵀd, dᵀd over fold k's rows of an explicitly formed B."""
    rng = np.random.default_rng(3)
    wall, n = (10, 12), 7
    a = rng.uniform(size=(wall[0] * wall[1], n))
    y = rng.uniform(size=(*wall, 3))
    system = NormalSystem.build(a, wall, difference=difference)
    data = [system.channel(y[:, :, c]) for c in range(3)]
    folds = build_folds(system, y, data)
    b = background_model(a, wall, difference=difference) / system.sigma1
    d = background_model(y.reshape(-1, 3), wall, difference=difference)
    d = d / (system.sigma1 * np.array([dc.scale for dc in data]))
    rows = wall[0] - 1 if difference else wall[0]
    column = np.tile(fold_of_column(wall[1]), rows)
    for k, fold in enumerate(folds):
        held = column == k
        np.testing.assert_allclose(fold.gram, b[held].T @ b[held], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fold.rhs, b[held].T @ d[held], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fold.dd, (d[held] ** 2).sum(axis=0), rtol=1e-12)
        g = rng.uniform(size=n)
        explicit = float(((b[held] @ g - d[held, 1]) ** 2).sum())
        assert fold.error(g, 1) == pytest.approx(explicit, rel=1e-9)
    np.testing.assert_allclose(sum(f.gram for f in folds), system.gram, atol=1e-9)
    np.testing.assert_allclose(
        sum(f.rhs for f in folds), np.stack([dc.rhs for dc in data], 1), atol=1e-9
    )


def test_cross_validation_error_is_lowest_between_the_extremes_of_lambda(
    transport: np.ndarray,
) -> None:
    """CV(λ) is U-shaped: too little and too much regularization both predict worse."""
    clean, _ = _clean(transport)
    y = clean + np.random.default_rng(0).normal(0, NOISE, clean.shape)
    system = NormalSystem.build(transport, WALL)
    data = [system.channel(y[:, :, c]) for c in range(3)]
    lams = [1e-6, 1e-2, 10.0]
    cv = cross_validation_errors(system, build_folds(system, y, data), data, SCENE, lams)
    total = cv.sum(axis=(0, 2))
    assert total[1] < total[0] and total[1] < total[2]


def test_held_out_misfit_is_the_noise_when_the_model_is_exact(transport: np.ndarray) -> None:
    clean, _ = _clean(transport)
    y = clean + np.random.default_rng(0).normal(0, NOISE, clean.shape)
    rec = reconstruct_scene(NormalSystem.build(transport, WALL), y, scene_shape=SCENE)
    me = rec.diagnostics["model_error"]
    for c in range(3):
        assert 0.9 < me["heldout_chi2"][c] < 1.15
        assert me["variance"][c] <= 3.0 * me["variance_error"][c] + 1e-12
        assert me["noise_variance"][c] == pytest.approx(2 * NOISE**2, rel=0.15)


@pytest.mark.parametrize("seed", [0, 3])
def test_injected_correlated_error_is_measured_up_to_what_the_scene_absorbs(seed: int) -> None:
    """A smooth random field added to the wall, which the noise estimate cannot see.

    Its variance per differenced measurement (after the background
    projector) is known from the field itself. The held-out estimate τ̂²
    detects it (above three of its standard errors), never exceeds it by
    more than three, and recovers at least 60 % of it: the scene absorbs
    the rest (65–96 % recovered over six seeds, per channel).
    """
    setup = small_setup(wall=WALL, scene=SCENE, subsamples=3)
    a = TransportModel(setup).matrix(TRUE_POSITION)
    clean, _ = _clean(a)
    rng = np.random.default_rng(seed)
    field = np.stack([gaussian_filter(rng.standard_normal(WALL), 2.0) for _ in range(3)], -1)
    field *= 4.0 * NOISE / field.std()
    y = clean + field + rng.normal(0, NOISE, clean.shape)
    injected = (background_model(field.reshape(-1, 3), WALL, difference=True) ** 2).mean(axis=0)
    rec = reconstruct_scene(NormalSystem.build(a, WALL), y, scene_shape=SCENE)
    me = rec.diagnostics["model_error"]
    for c in range(3):
        tau2, err = me["variance"][c], me["variance_error"][c]
        assert tau2 > 3.0 * err
        assert tau2 <= injected[c] + 3.0 * err
        assert tau2 >= 0.6 * injected[c]
        assert me["heldout_chi2"][c] > 1.1
        # the model error shows, so λ was cross-validated
        assert rec.diagnostics["channels"][c]["sweep"]["cross_validation"]["pick"] is not None


def test_albedo_pattern_shows_as_model_error_no_larger_than_injected(
    transport: np.ndarray,
) -> None:
    """A ±10 % wall albedo: partly absorbed by the scene, the rest measured, never more."""
    clean, _ = _clean(transport)
    true = clean * albedo_gain(WALL)[:, :, None]
    y = true + np.random.default_rng(0).normal(0, NOISE, clean.shape)
    injected = (background_model((true - clean).reshape(-1, 3), WALL, difference=True) ** 2).mean(
        axis=0
    )
    rec = reconstruct_scene(NormalSystem.build(transport, WALL), y, scene_shape=SCENE)
    me = rec.diagnostics["model_error"]
    for c in range(2):  # red and green carry the brighter signal
        assert 3.0 * me["variance_error"][c] < me["variance"][c] <= injected[c]


def test_lambda_rules(transport: np.ndarray) -> None:
    clean, _ = _clean(transport)
    y = clean + np.random.default_rng(1).normal(0, NOISE, clean.shape)
    system = NormalSystem.build(transport, WALL)
    risk = reconstruct_scene(system, y, scene_shape=SCENE, lambda_rule="risk")
    cv = reconstruct_scene(system, y, scene_shape=SCENE)
    assert "model_error" not in risk.diagnostics
    for c in range(3):
        sweep = cv.diagnostics["channels"][c]["sweep"]
        assert sweep["risk_lambda"] == risk.lam[c]
        pick = sweep["cross_validation"]["pick"]
        if pick is None:  # no channel showed model error: the risk's λ stands
            assert cv.lam[c] == risk.lam[c]
        else:  # cross-validated, and never below the risk's λ
            assert pick in sweep["cross_validation"]["lambda"]
            assert cv.lam[c] == max(pick, risk.lam[c])
    with pytest.raises(InputError, match="lambda_rule"):
        reconstruct_scene(system, y, scene_shape=SCENE, lambda_rule="gcv")


@pytest.mark.parametrize(("difference", "smoothing"), [(True, 0.0), (True, 1.3), (False, 0.0)])
def test_refilled_folds_equal_folds_built_for_the_other_measurement(
    difference: bool, smoothing: float
) -> None:
    """G_k kept, h_k and (dᵀd)_k of the new measurement as build_folds forms them."""
    setup = small_setup()
    a = TransportModel(setup).matrix(TRUE_POSITION)
    system = NormalSystem.build(a, setup.wall.shape, difference=difference, smoothing=smoothing)
    rng = np.random.default_rng(3)
    first, second = (rng.uniform(1, 2, (*setup.wall.shape, 3)) for _ in range(2))
    data = [system.channel(second[:, :, c]) for c in range(3)]
    folds = build_folds(system, first, [system.channel(first[:, :, c]) for c in range(3)])
    refilled = refill_folds(system, folds, second, data)
    for new, direct in zip(refilled, build_folds(system, second, data), strict=True):
        assert new.count == direct.count
        np.testing.assert_array_equal(new.gram, direct.gram)
        scale = np.abs(direct.rhs).max()
        np.testing.assert_allclose(new.rhs, direct.rhs, rtol=0, atol=1e-5 * scale)
        np.testing.assert_allclose(new.dd, direct.dd, rtol=1e-9)
