"""The reconstruction's vertical difference taken at the patch shadow's scale.

The scale comes from the setup's geometry (one scene patch's vertical
shadow on the wall, in rows); the λ of such a system comes from the blocked
cross-validation. Checked here: the rule against the geometry worked by
hand, the λ rule against a sweep of the same system judged by the truth, and
that the job and the command line record and honour the scale.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    SMALL_TOML,
    TRUE_POSITION,
    assert_one_line_error,
    honest_capture,
    run_cli,
    small_setup,
)
from periscope.engine.bench.real import compare_with_truth
from periscope.engine.inverse.difference_scale import (
    SCALE_PER_SHADOW,
    difference_scale,
    patch_shadow_rows,
    reconstruction_system,
)
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.reconstruct import (
    CROSS_VALIDATION_GRID,
    LAMBDA_GRID,
    reconstruct_scene,
)
from periscope.engine.model.setup import load_setup
from periscope.engine.model.transport import TransportModel


def test_the_scale_is_a_patch_shadow_in_wall_rows() -> None:
    """s = h_p (D − y_o) / y_o over the wall row's height, for the preset's plate."""
    setup = load_setup("nature2019")
    patch = (0.4445 - 0.1282) / 29
    row = (0.4854 - 0.0482) / 126
    by_hand = patch * (1.03 - 0.570) / 0.570 / row
    assert patch_shadow_rows(setup, TRUE_POSITION) == pytest.approx(by_hand, rel=1e-9)
    assert difference_scale(setup, TRUE_POSITION) == pytest.approx(SCALE_PER_SHADOW * by_hand)
    # nearer the wall, a patch's shadow shrinks; κ = 0 is the plain difference
    nearer = (TRUE_POSITION[0], 0.8, TRUE_POSITION[2])
    assert patch_shadow_rows(setup, nearer) == pytest.approx(patch * 0.23 / 0.8 / row)
    assert difference_scale(setup, TRUE_POSITION, per_shadow=0.0) == 0.0
    system = reconstruction_system(
        TransportModel(small_setup()).matrix(TRUE_POSITION), small_setup(), TRUE_POSITION
    )
    assert system.smoothing == pytest.approx(difference_scale(small_setup(), TRUE_POSITION))


@pytest.fixture(scope="module")
def medium() -> tuple:
    """An honest-renderer capture (finer scene, sub-patch offset, Bayer mosaic) on 63 × 63."""
    setup = small_setup(wall=(63, 63), scene=(15, 18), subsamples=4)
    a = TransportModel(setup).matrix(TRUE_POSITION)
    y, truth = honest_capture(setup, TRUE_POSITION, scene="bars", seed=5)
    return setup, a, y, truth


def test_cross_validated_lambda_is_near_the_best_of_a_sweep(medium: tuple) -> None:
    """The smoothed system's automatic λ lies inside its grid and within 1 dB of its best λ."""
    setup, a, y, truth = medium
    system = reconstruction_system(a, setup, TRUE_POSITION)
    assert system.smoothing > 1.0
    auto = reconstruct_scene(system, y, scene_shape=setup.scene.shape)
    _, _, auto_db = compare_with_truth(auto.image, truth)
    cv = auto.diagnostics["channels"][0]["sweep"]["cross_validation"]
    for lam in auto.lam:
        assert cv["lambda"][0] < lam < cv["lambda"][-1]
    assert cv["lambda"][-1] == pytest.approx(CROSS_VALIDATION_GRID[-1])
    swept = [
        compare_with_truth(
            reconstruct_scene(system, y, scene_shape=setup.scene.shape, lam=float(lam)).image,
            truth,
        )[2]
        for lam in LAMBDA_GRID[::2]
    ]
    assert auto_db > max(swept) - 1.0
    assert cv["pick"] == cv["lambda"][int(np.argmin(cv["error"]))]
    model_error = auto.diagnostics["model_error"]
    # the held-out misfit against white noise of Immerkær's σ̂ through the
    # smoothed difference: the demosaicing's correlated noise counts in it
    assert all(0.8 < chi2 < 5.0 for chi2 in model_error["heldout_chi2"])
    assert all(v > 0 for v in model_error["noise_variance"])


def test_the_smoothed_difference_is_no_worse_than_the_plain_one(medium: tuple) -> None:
    """On the honest capture the scale's image is at least as close to the truth.

    (At full size on ``nature2019`` it is 1–6 dB closer: ``docs/decisions.md``.)
    """
    setup, a, y, truth = medium
    plain = reconstruct_scene(
        NormalSystem.build(a, setup.wall.shape), y, scene_shape=setup.scene.shape
    )
    smoothed = reconstruct_scene(
        reconstruction_system(a, setup, TRUE_POSITION), y, scene_shape=setup.scene.shape
    )
    _, _, plain_db = compare_with_truth(plain.image, truth)
    _, _, smoothed_db = compare_with_truth(smoothed.image, truth)
    assert smoothed_db > plain_db + 0.3


def test_the_command_line_records_and_honours_the_scale(tmp_path: Path) -> None:
    setup_path = tmp_path / "small.toml"
    setup_path.write_text(SMALL_TOML)
    setup = load_setup(setup_path)
    y, _ = honest_capture(setup, TRUE_POSITION, scene="blobs", seed=3)
    np.save(tmp_path / "capture.npy", y)
    results = {}
    for name, extra in (("rule", []), ("plain", ["--difference-scale", "0"])):
        proc = run_cli(
            "reconstruct",
            str(tmp_path / "capture.npy"),
            "--setup",
            str(setup_path),
            "--out",
            str(tmp_path / name),
            *extra,
        )
        assert proc.returncode == 0, proc.stderr
        results[name] = json.loads((tmp_path / name / "result.json").read_text())
    scale = results["rule"]["reconstruction"]["difference_scale"]
    assert scale == pytest.approx(difference_scale(setup, TRUE_POSITION))
    assert results["plain"]["reconstruction"]["difference_scale"] == 0.0
    # the plain difference is the risk's λ, as before the scale existed
    a = TransportModel(setup).matrix(TRUE_POSITION)
    plain = reconstruct_scene(NormalSystem.build(a, setup.wall.shape), y, scene_shape=(6, 7))
    np.testing.assert_allclose(results["plain"]["lambda"], plain.lam)
    bad = run_cli(
        "reconstruct",
        str(tmp_path / "capture.npy"),
        "--setup",
        str(setup_path),
        "--out",
        str(tmp_path / "bad"),
        "--difference-scale",
        "-1",
    )
    assert bad.returncode == 2
    assert_one_line_error(bad, "--difference-scale")
