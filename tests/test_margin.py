"""Light from outside the window: the margin is modelled where the data call for it.

The captures come from the honest simulator (its own renderer: a scene three
times finer than the patch grid at a sub-patch offset, Bayer sites, noise),
on the quick nature2019 grids, with the scene lit 20 % beyond the window on
every side or dark there.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import SMALL_TOML, honest_capture
from periscope.engine.bench import honest as bh
from periscope.engine.bench.real import compare_with_truth
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.localize.margin import (
    MARGIN_CANDIDATES,
    MARGIN_GAIN,
    SceneMargin,
    crop_to_window,
    margin_patches,
    modelled_setup,
)
from periscope.engine.model.setup import load_setup_text
from periscope.engine.pipeline import JobOptions, run_job

POSITION = (0.45, 0.51, 0.22)


@pytest.fixture(scope="module")
def setup():
    return bh.geometry_setup("nature2019", quick=True)


def _capture(setup, lit_outside: bool, seed: int = 5):
    return honest_capture(setup, POSITION, seed=seed, lit_outside=lit_outside)


def test_widened_setup_keeps_the_patches_and_the_window(setup):
    wide = setup.with_scene_margin(2, 3)
    sc, wc = setup.scene, wide.scene
    assert wc.shape == (sc.shape[0] + 4, sc.shape[1] + 6)
    assert wc.patch_width == pytest.approx(sc.patch_width)
    assert wc.patch_height == pytest.approx(sc.patch_height)
    # the window's patch centres are the widened grid's inner ones
    np.testing.assert_allclose(wc.column_x()[3:-3], sc.column_x())
    np.testing.assert_allclose(wc.row_z()[2:-2], sc.row_z())
    assert margin_patches((29, 36), 0.2) == SceneMargin(6, 8)
    assert not margin_patches((29, 36), 0.0).modelled
    with pytest.raises(ValueError, match="not negative"):
        margin_patches((29, 36), -0.1)
    image = np.arange(13 * 15 * 3, dtype=float).reshape(13, 15, 3)
    np.testing.assert_array_equal(crop_to_window(image, SceneMargin(2, 3)), image[2:-2, 3:-3])
    np.testing.assert_array_equal(crop_to_window(image, SceneMargin()), image)
    # the setup's margin is what the job models; the modelled grid has none of its own
    same, none = modelled_setup(setup)
    assert same is setup and not none.modelled
    lit = dataclasses.replace(setup, scene=dataclasses.replace(sc, margin=0.2))
    work, margin = modelled_setup(lit)
    assert margin == margin_patches(sc.shape, 0.2)
    assert work.scene.shape == (sc.shape[0] + 2 * margin.rows, sc.shape[1] + 2 * margin.cols)
    assert work.scene.margin == 0.0


def test_setup_file_reads_the_margin_and_rejects_a_bad_one():
    text = SMALL_TOML.replace("subsamples = 3\n", "subsamples = 3\nmargin = 0.25\n", 1)
    assert load_setup_text(text).scene.margin == 0.25
    assert load_setup_text(SMALL_TOML).scene.margin == 0.0
    for bad, problem in (("1.5", "must be between 0 and 1"), ('"wide"', "expected a number")):
        with pytest.raises(InputError, match=f"margin: {problem}"):
            load_setup_text(text.replace("0.25", bad))


@pytest.mark.parametrize("lit_outside", [True, False])
def test_reconstruction_with_the_margin_sees_the_window_better_where_light_comes_from_beyond(
    setup, lit_outside: bool
):
    """With light from beyond the window the margin raises the window's correlation
    with the truth by more than 0.05; with the scene dark there it costs less than
    0.1 (its patches take some of the window's light: about 0.06 here)."""
    y, truth = _capture(setup, lit_outside=lit_outside)
    lit = dataclasses.replace(setup, scene=dataclasses.replace(setup.scene, margin=0.2))
    corr = {}
    for name, s in (("margin", lit), ("window", setup)):
        result = run_job(s, Measurement(y), JobOptions(localize=False, occluder=POSITION))
        assert result.reconstruction.image.shape == truth.shape
        assert result.setup is s
        corr[name] = compare_with_truth(result.reconstruction.image, truth)[0]
        margin = result.reconstruction.diagnostics["scene_margin"]
        assert (margin["rows"] > 0) == (name == "margin")
    if lit_outside:
        assert corr["margin"] > corr["window"] + 0.05
    else:
        assert corr["window"] - 0.1 < corr["margin"] < corr["window"]


def test_setup_file_reads_fit_margin_and_rejects_a_bad_one():
    text = SMALL_TOML.replace("subsamples = 3\n", "subsamples = 3\nfit_margin = true\n", 1)
    assert load_setup_text(text).scene.fit_margin is True
    assert load_setup_text(SMALL_TOML).scene.fit_margin is False
    with pytest.raises(InputError, match="fit_margin: must be true or false"):
        load_setup_text(text.replace("fit_margin = true", 'fit_margin = "yes"'))


@pytest.mark.parametrize("lit_outside", [True, False])
def test_fit_margin_lets_the_held_out_error_choose_the_margin(setup, lit_outside: bool):
    """Lit 20 % beyond the window, the job models the widest candidate and its image
    is nearer the truth than the window's alone; dark there, it keeps the window."""
    y, truth = _capture(setup, lit_outside=lit_outside)
    fit = dataclasses.replace(setup, scene=dataclasses.replace(setup.scene, fit_margin=True))
    result = run_job(fit, Measurement(y), JobOptions(localize=False, occluder=POSITION))
    choice = result.reconstruction.diagnostics["margin_choice"]
    assert choice["fractions"] == list(MARGIN_CANDIDATES)
    scores = [sum(c) for c in choice["heldout_chi2"]]
    taken = MARGIN_CANDIDATES.index(choice["chosen"])
    # taken: more than MARGIN_GAIN below every narrower candidate taken before it
    assert all(scores[taken] < (1 - MARGIN_GAIN) * scores[i] for i in range(taken))
    assert result.reconstruction.image.shape == truth.shape
    margin = result.reconstruction.diagnostics["scene_margin"]
    assert margin == margin_patches(setup.scene.shape, choice["chosen"]).to_dict()
    assert "margin" in result.timings
    if lit_outside:
        assert choice["chosen"] == max(MARGIN_CANDIDATES)
        assert scores[-1] < 0.2 * scores[0]
        window = run_job(setup, Measurement(y), JobOptions(localize=False, occluder=POSITION))
        fitted_corr = compare_with_truth(result.reconstruction.image, truth)[0]
        window_corr = compare_with_truth(window.reconstruction.image, truth)[0]
        assert fitted_corr > window_corr + 0.05
    else:
        assert choice["chosen"] == 0.0
