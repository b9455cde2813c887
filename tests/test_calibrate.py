"""The emitter's fall-off fitted to the capture by held-out error.

The captures come from the honest simulator (its own renderer: a scene three
times finer than the patch grid at a sub-patch offset, Bayer sites, noise) on
the quick nature2019 grids, rendered with one vertical exponent and inverted
with another.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import SMALL_TOML, honest_capture
from periscope.engine.bench import honest as bh
from periscope.engine.calibrate import calibrate_falloff, heldout_misfit
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError, SetupError
from periscope.engine.model.setup import load_setup_text
from periscope.engine.pipeline import JobOptions, run_job
from periscope.engine.report import psnr, result_summary

POSITION = (0.45, 0.51, 0.22)
RENDERED_EXPONENT = 13.0


def _with_vertical(setup, exponent):
    return dataclasses.replace(
        setup, emitter=dataclasses.replace(setup.emitter, falloff_vertical=exponent)
    )


@pytest.fixture(scope="module")
def setup():
    return bh.geometry_setup("nature2019", quick=True)


@pytest.fixture(scope="module")
def capture(setup):
    """A capture rendered with k_v = 13 (the setup says 20) and its window's truth."""
    rendered = _with_vertical(setup, RENDERED_EXPONENT)
    return honest_capture(setup, POSITION, seed=11, rendered=rendered)


@pytest.fixture(scope="module")
def calibration(setup, capture):
    return calibrate_falloff(setup, capture[0], POSITION, axes=["vertical"])


def test_fitted_exponent_recovers_the_rendered_one_within_its_uncertainty(calibration):
    (fit,) = calibration.fits
    assert fit.nominal == 20.0
    assert 0 < fit.sigma < 2.0
    assert abs(fit.exponent - RENDERED_EXPONENT) <= 3.0 * fit.sigma + 0.5
    assert calibration.setup.emitter.falloff_vertical == pytest.approx(fit.exponent)
    # the held-out misfit is lowest near the rendered exponent, higher at the setup's
    grid = np.array(fit.exponents)
    values = np.array(fit.heldout_chi2)
    assert values[np.argmin(np.abs(grid - 20.0))] > values.min()
    assert abs(grid[np.argmin(values)] - RENDERED_EXPONENT) < 4.0


def test_reconstruction_on_the_fitted_exponent_is_better(setup, capture, calibration):
    y, truth = capture
    nominal = run_job(setup, Measurement(y), JobOptions(localize=False, occluder=POSITION))
    fitted_setup = dataclasses.replace(
        setup, emitter=dataclasses.replace(setup.emitter, fit_falloff=("vertical",))
    )
    fitted = run_job(fitted_setup, Measurement(y), JobOptions(localize=False, occluder=POSITION))
    assert (
        psnr(fitted.reconstruction.image, truth) > psnr(nominal.reconstruction.image, truth) + 0.5
    )
    summary = json.loads(json.dumps(result_summary(fitted), default=float))
    entry = summary["reconstruction"]["calibration"]
    assert entry["falloff_vertical"]["fitted"] is True
    assert entry["falloff_vertical"]["exponent"] == pytest.approx(
        calibration.fits[0].exponent, abs=1e-6
    )
    assert entry["falloff_horizontal"] == {"exponent": 1.0, "fitted": False}
    assert "calibrate" in fitted.timings
    assert summary["reconstruction"]["calibration"] is not None
    assert result_summary(nominal)["reconstruction"]["calibration"] is None


def test_exponent_the_setup_has_right_stays(setup):
    y, _ = honest_capture(setup, POSITION, scene="bars", seed=21)
    (fit,) = calibrate_falloff(setup, y, POSITION, axes=["vertical"]).fits
    assert abs(fit.exponent - 20.0) <= 3.0 * fit.sigma + 0.5


def test_heldout_misfit_is_per_fold_and_near_one_for_noise(setup, capture):
    per_fold = heldout_misfit(
        _with_vertical(setup, RENDERED_EXPONENT), capture[0], POSITION, [0.01] * 3
    )
    assert per_fold.shape == (4,)
    assert np.all(per_fold > 0.5) and np.all(per_fold < 3.0)


def test_no_axes_is_the_setup_itself(setup, capture):
    calibration = calibrate_falloff(setup, capture[0], POSITION, axes=[])
    assert calibration.fits == ()
    assert calibration.setup is setup
    assert calibration.to_dict()["falloff_vertical"] == {"exponent": 20.0, "fitted": False}


def test_unknown_axis_is_refused(setup, capture):
    with pytest.raises(InputError, match="fall-off axis"):
        calibrate_falloff(setup, capture[0], POSITION, axes=["diagonal"])


def test_setup_key_fit_falloff():
    toml = SMALL_TOML.replace("[emitter]", '[emitter]\nfit_falloff = ["horizontal", "vertical"]')
    setup = load_setup_text(toml)
    assert setup.emitter.fit_falloff == ("vertical", "horizontal")
    assert setup.to_dict()["emitter"]["fit_falloff"] == ("vertical", "horizontal")
    plain = load_setup_text(SMALL_TOML)
    assert plain.emitter.fit_falloff == ()
    for bad in ('"vertical"', '["vertical", "vertical"]', '["sideways"]', "[1]"):
        text = toml.replace('["horizontal", "vertical"]', bad)
        with pytest.raises(SetupError, match="fit_falloff"):
            load_setup_text(text)


def test_job_localizes_on_the_fitted_exponent_and_refits_around_it(setup, capture):
    y, truth = capture
    fitted_setup = dataclasses.replace(
        setup, emitter=dataclasses.replace(setup.emitter, fit_falloff=("vertical",))
    )
    result = run_job(fitted_setup, Measurement(y), JobOptions())
    estimate = result.estimate
    assert estimate is not None and estimate.calibration is not None
    (first,) = estimate.calibration.fits
    assert abs(first.exponent - RENDERED_EXPONENT) < 3.0
    assert estimate.landscape["calibration"]["falloff_vertical"]["fitted"] is True
    assert "calibrate" in estimate.landscape["stages"]
    # the reconstruction's re-fit spans a narrower grid around the first fit
    final = result.reconstruction.diagnostics["calibration"]["falloff_vertical"]
    assert len(final["exponents"]) <= 6
    assert min(final["exponents"]) >= first.exponent - max(5 * first.sigma, 1.0) - 1e-9
    assert abs(final["exponent"] - RENDERED_EXPONENT) < 3.0
    # against the job on the setup's exponent: nearer the truth, a better image
    nominal = run_job(setup, Measurement(y), JobOptions())
    error = np.linalg.norm(np.subtract(result.position, POSITION))
    nominal_error = np.linalg.norm(np.subtract(nominal.position, POSITION))
    assert error < min(nominal_error, 0.0025)
    gain = psnr(result.reconstruction.image, truth) - psnr(nominal.reconstruction.image, truth)
    assert gain > 3.0


def test_both_axes_are_fitted_in_rounds_until_they_settle(setup):
    """A wrong horizontal exponent pulls the vertical fit; the rounds undo it."""
    rendered = dataclasses.replace(
        setup, emitter=dataclasses.replace(setup.emitter, falloff_horizontal=3.0)
    )
    y, _ = honest_capture(setup, POSITION, seed=11, rendered=rendered)
    calibration = calibrate_falloff(setup, y, POSITION, axes=["horizontal", "vertical"])
    vertical, horizontal = calibration.fits
    assert (vertical.axis, horizontal.axis) == ("vertical", "horizontal")
    assert vertical.nominal == 20.0 and horizontal.nominal == 1.0
    assert abs(vertical.exponent - 20.0) <= 1.5
    assert abs(horizontal.exponent - 3.0) <= 1.0
    assert calibration.setup.emitter.falloff_horizontal == pytest.approx(horizontal.exponent)
