"""``periscope bench real``: capture folders in, the figures a lab needs out.

The folders here are simulated (the real ones live outside the project, in
``../shared/real``, and run in ``periscope bench real``, not in the tests):
the nature2019 geometry on a 16 × 20 wall and a 6 × 7 scene grid, the
scene drawn at 2 × 2 pixels per patch by the simulator's finer model, 1e4
photo-electrons (there the patches' own approximation error is below the
noise: χ²/ν 1.2–1.4 per channel, against 7–15 at 1e6). One capture is what
the model explains; the other has a wall albedo of ± 25 % the inversion
does not know, which χ²/ν must show (13–19).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION, small_setup
from periscope.engine.bench.real import compare_with_truth, read_capture_folder
from periscope.engine.errors import InputError
from periscope.engine.sim.simulate import CaptureModel, draw_builtin_scene, simulate_capture

from periscope.cli import main


def _folder(
    root: Path, name: str, *, albedo: float = 0.0, photons: float = 1e4, manifest: bool = True
) -> Path:
    setup = small_setup()
    drawn, truth = draw_builtin_scene("letters", setup)
    rows, cols = setup.wall.shape
    v, u = np.meshgrid(np.linspace(0, 1, rows), np.linspace(0, 1, cols), indexing="ij")
    gain = 1.0 + albedo * np.sin(2 * np.pi * 2.3 * u) * np.cos(2 * np.pi * 1.7 * v)
    y = simulate_capture(
        setup, drawn, TRUE_POSITION, model=CaptureModel(photons=photons), seed=4, wall_gain=gain
    )
    d = root / name
    d.mkdir()
    np.save(d / "capture.npy", y)
    np.save(d / "truth.npy", (truth / truth.max()).astype(np.float32))
    (d / "setup.toml").write_text(SMALL_TOML)
    if manifest:
        (d / "manifest.toml").write_text(
            f'name = "{name}"\n[occluder]\nposition = {list(TRUE_POSITION)}\nuncertainty = 0.01\n'
            "[reference]\npublished_correlation = 0.9\n"
        )
    return d


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("real")
    return _folder(root, "clean"), _folder(root, "albedo", albedo=0.25)


def test_known_position_reports_correlation_and_a_misfit_that_sees_model_error(
    folders, tmp_path, capsys
):
    clean, albedo = folders
    out, md = tmp_path / "real.json", tmp_path / "real.md"
    argv = ["bench", "real", str(clean), str(albedo), "--known-position"]
    assert main([*argv, "--json", str(out), "--markdown", str(md)]) == 0
    text = capsys.readouterr().out
    assert "chi2/nu" in text and "clean" in text and "albedo" in text
    data = json.loads(out.read_text())
    assert data["benchmark"] == "real" and data["known_position"] is True
    a, b = data["cases"]
    for c in (a, b):
        assert c["error_cm"] == pytest.approx(0.0, abs=1e-9)  # reconstructed where it stands
        assert c["uncertainty_cm"] == pytest.approx(1.0)
        assert c["published_correlation"] == pytest.approx(0.9)
        assert len(c["lambdas"]) == 3 and min(c["lambdas"]) > 0
        assert c["timings"]["total"] > 0 and c["timings"]["load"] >= 0
    print("clean", a["correlation"], a["chi2_nu"], "albedo", b["correlation"], b["chi2_nu"])
    assert a["correlation"] > 0.6
    # the clean capture's misfit is near the noise; the unmodelled albedo's far above it
    assert max(a["chi2_nu"]) < 2.0
    assert min(b["chi2_nu"]) > 3.0 * max(a["chi2_nu"])
    # held out, the albedo's misfit is model error beyond its standard error
    assert min(b["heldout_chi2"]) > max(a["heldout_chi2"])
    assert all(
        v > 3.0 * e
        for v, e in zip(b["model_error_variance"], b["model_error_variance_error"], strict=True)
    )
    # the position was given: no uncertainty, and no reason for one
    assert a["sigma_cm"] is None and a["trusted"] is None and a["uncertainty_reason"] is None
    page = md.read_text()
    assert "| clean |" in page and "| albedo |" in page


def test_whole_job_reports_the_estimates_own_uncertainty(folders, tmp_path) -> None:
    clean, _ = folders
    out = tmp_path / "job.json"
    assert main(["bench", "real", str(clean), "--json", str(out)]) == 0
    (case,) = json.loads(out.read_text())["cases"]
    assert case["error_cm"] is not None and case["error_cm"] < 5.0
    assert len(case["sigma_cm"]) == 3 and all(v > 0 for v in case["sigma_cm"])
    assert isinstance(case["trusted"], bool)
    # an estimate not trusted says why
    assert case["trusted"] or case["uncertainty_reason"]


def test_compare_with_truth_is_invariant_to_scale_and_sees_a_wrong_image() -> None:
    rng = np.random.default_rng(2)
    truth = rng.uniform(0, 1, (6, 7, 3))
    corr, per, psnr = compare_with_truth(3.7 * truth, truth)
    assert corr == pytest.approx(1.0) and np.allclose(per, 1.0) and psnr > 100
    corr, per, psnr = compare_with_truth(truth[::-1, ::-1], truth)
    assert abs(corr) < 0.5 and psnr < 15


def test_a_folder_without_a_manifest_is_read_by_its_file_names(tmp_path) -> None:
    d = _folder(tmp_path, "plain", manifest=False)
    folder = read_capture_folder(d)
    assert folder.capture.name == "capture.npy" and folder.truth is not None
    assert folder.position is None and folder.name == "plain"


@pytest.mark.parametrize(
    ("damage", "needle"),
    [
        (lambda d: (d / "setup.toml").unlink(), "no setup file"),
        (lambda d: (d / "capture.npy").unlink(), "no capture file"),
        (lambda d: (d / "manifest.toml").write_text("[occluder]\nposition = [1, 2]\n"), "three"),
        (lambda d: (d / "manifest.toml").write_text("name = \n"), "invalid TOML"),
    ],
)
def test_a_bad_folder_is_one_line_and_status_2(tmp_path, capsys, damage, needle) -> None:
    d = _folder(tmp_path, "bad")
    damage(d)
    with pytest.raises(InputError, match=needle):
        read_capture_folder(d)
    assert main(["bench", "real", str(d), "--known-position"]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1


def test_known_position_needs_a_position(tmp_path, capsys) -> None:
    d = _folder(tmp_path, "nopos", manifest=False)
    assert main(["bench", "real", str(d), "--known-position"]) == 2
    assert "needs [occluder] position" in capsys.readouterr().err


def test_a_setup_that_fits_the_falloff_reports_the_fit(tmp_path, capsys) -> None:
    folder = _folder(tmp_path, "fit", photons=1e6)
    (folder / "setup.toml").write_text(
        SMALL_TOML.replace("[emitter]", '[emitter]\nfit_falloff = ["vertical"]')
    )
    out = tmp_path / "fit.json"
    assert main(["bench", "real", str(folder), "--known-position", "--json", str(out)]) == 0
    assert "fitted fall-off" in capsys.readouterr().out
    (case,) = json.loads(out.read_text())["cases"]
    assert set(case["fitted_falloff"]) == {"vertical"}
    assert 0.0 <= case["fitted_falloff"]["vertical"] <= 40.0
