"""Flat-field correction: the gain it divides out, its refusals, and the command line."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION, small_setup
from periscope.engine.capture.flatfield import apply_flat_field, flat_field_gain
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.sim.mismatch import (
    FLAT_FIELD_KINDS,
    photometric_hooks,
    simulate_flat_field,
    simulate_mismatched,
)
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel

from periscope.cli import main


@pytest.mark.parametrize("kind", FLAT_FIELD_KINDS)
def test_flat_field_removes_the_wall_gain_from_a_noiseless_capture(kind: str) -> None:
    """Noise-free: capture with the gain / flat-field gain = the nominal capture (up to a scale)."""
    setup = small_setup()
    scene = builtin_scene("mushroom", setup.scene.shape)
    model = CaptureModel(photons=np.inf, ambient=0.2)
    nominal = simulate_mismatched(setup, scene, TRUE_POSITION, "none", model=model)
    with_gain = simulate_mismatched(setup, scene, TRUE_POSITION, kind, model=model)
    flat = simulate_flat_field(setup, kind, photons=1e12, seed=0)
    assert not np.allclose(with_gain, nominal, rtol=1e-3)
    corrected = with_gain / flat_field_gain(flat)
    ratio = corrected / nominal
    np.testing.assert_allclose(ratio, ratio.mean(), rtol=1e-4)


def test_flat_field_gain_has_mean_one_per_channel_and_the_pattern() -> None:
    setup = small_setup()
    gain_map, _ = photometric_hooks(setup, "albedo")
    flat = np.repeat(gain_map[:, :, None], 3, axis=2) * np.array([2.0, 5.0, 0.5])
    gain = flat_field_gain(flat)
    np.testing.assert_allclose(gain.mean(axis=(0, 1)), 1.0)
    np.testing.assert_allclose(gain[:, :, 0], gain_map / gain_map.mean())


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.full((6, 7, 3), np.nan), "NaN"),
        (np.zeros((6, 7, 3)), "black"),
        (np.ones((6, 7)), "must be"),
    ],
)
def test_bad_flat_fields_are_refused(bad: np.ndarray, message: str) -> None:
    with pytest.raises(InputError, match=message):
        flat_field_gain(bad)


def test_a_flat_with_a_shadow_is_refused_and_the_shape_must_match() -> None:
    flat = np.ones((6, 7, 3))
    flat[2:4, 3:5] = 0.05  # the occluder left in place
    with pytest.raises(InputError, match="wall pixels below"):
        flat_field_gain(flat)
    capture = Measurement(np.ones((6, 7, 3)))
    with pytest.raises(InputError, match="wall grid"):
        apply_flat_field(capture, Measurement(np.ones((5, 7, 3))))
    corrected = apply_flat_field(capture, Measurement(np.ones((6, 7, 3)), sources=["flat.npy"]))
    assert corrected.metadata["flat_field"]["sources"] == ["flat.npy"]


def test_cli_flat_field_is_applied_and_bad_ones_exit_2(tmp_path, capsys) -> None:
    setup_file = tmp_path / "small.toml"
    setup_file.write_text(SMALL_TOML)
    setup = small_setup()
    scene = builtin_scene("mushroom", setup.scene.shape)
    model = CaptureModel(photons=1e7, ambient=0.2)
    y = simulate_mismatched(setup, scene, TRUE_POSITION, "albedo", model=model, seed=0)
    np.save(tmp_path / "capture.npy", y)
    np.save(tmp_path / "flat.npy", simulate_flat_field(setup, "albedo", photons=1e7, seed=1))
    black = np.zeros_like(y)
    np.save(tmp_path / "black.npy", black)
    occluder = ",".join(str(v) for v in TRUE_POSITION)
    base = ["reconstruct", str(tmp_path / "capture.npy"), "--setup", str(setup_file)]
    base += ["--occluder", occluder, "--lambda", "1e-3"]
    assert main([*base, "--out", str(tmp_path / "plain")]) == 0
    flat_args = ["--flat-field", str(tmp_path / "flat.npy")]
    assert main([*base, *flat_args, "--out", str(tmp_path / "flat")]) == 0
    plain = np.load(tmp_path / "plain" / "scene.npy")
    flat = np.load(tmp_path / "flat" / "scene.npy")
    assert not np.allclose(plain, flat, rtol=1e-3)
    capsys.readouterr()
    bad = ["--flat-field", str(tmp_path / "black.npy"), "--out", str(tmp_path / "bad")]
    assert main([*base, *bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "flat field" in err[0] and "Traceback" not in err[0]
