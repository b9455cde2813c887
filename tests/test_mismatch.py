"""Simulated model mismatch, and the pipeline / mismatch benchmarks at a tiny size.

The benchmarks report, they do not assert: the tests here check that each
mismatch really changes the capture (and nothing else breaks), and that the
benchmark functions and commands return and print the documented structure.
No timing and no accuracy is checked.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION, small_setup
from periscope.engine.bench import mismatch as bm
from periscope.engine.bench import pipeline as bp
from periscope.engine.bench.tables import mismatch_tables
from periscope.engine.errors import InputError
from periscope.engine.localize import SearchSchedule, SubspaceConfig, ValleyConfig
from periscope.engine.model.geometry import Occluder, OccluderPart
from periscope.engine.sim.mismatch import (
    GEOMETRIC,
    MISMATCHES,
    albedo_gain,
    mismatched_setup,
    rounded_plate_triangles,
    second_bounce,
    simulate_mismatched,
    tilted_plate_triangles,
    vignetting_gain,
)
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, simulate_capture

from periscope.cli import main

KINDS = [k for k in MISMATCHES if k != "none"]

#: A search small enough for the tiny grids (seconds, not minutes).
TINY_SCHEDULE = SearchSchedule(
    subspace=SubspaceConfig(
        coarse_points=(2, 2, 2),
        refine_spans=(0.02,),
        refine_kappas=(0.5,),
        refine_points=3,
        wall_shape=None,
        scene_shape=None,
        subsamples=None,
    ),
    valley=ValleyConfig(
        polish_rounds=(((0.004, 0.004, 0.004), 3, "xz"),),
        polish_wall_shape=None,
        polish_subsamples=None,
    ),
)


@pytest.fixture(scope="module")
def setup():
    return small_setup()


@pytest.fixture(scope="module")
def bench_setup():
    """Small grids, but a scene of at least 7 x 7 (SSIM's window)."""
    return small_setup(scene=(8, 9))


@pytest.fixture(scope="module")
def scene(setup):
    return builtin_scene("mushroom", setup.scene.shape)


@pytest.fixture(scope="module")
def nominal_clean(setup, scene):
    model = CaptureModel(photons=np.inf, ambient=0.2)
    return simulate_capture(setup, scene, TRUE_POSITION, model=model)


def test_every_mismatch_is_described():
    assert "none" in MISMATCHES
    assert set(KINDS) == {
        "falloff18",
        "rounded_corner",
        "thick_stand",
        "tilt",
        "albedo",
        "vignetting",
        "second_bounce",
    }
    assert all(isinstance(v, str) and v for v in MISMATCHES.values())


@pytest.mark.parametrize("kind", KINDS)
def test_mismatch_changes_the_noiseless_capture(kind, setup, scene, nominal_clean):
    model = CaptureModel(photons=np.inf, ambient=0.2)
    y = simulate_mismatched(setup, scene, TRUE_POSITION, kind, model=model, seed=0)
    assert y.shape == (*setup.wall.shape, 3) and y.dtype == np.float32
    assert np.all(np.isfinite(y)) and np.all(y > 0)
    diff = np.abs(y.astype(np.float64) - nominal_clean)
    assert diff.max() > 1e-5 * float(nominal_clean.max()), f"{kind} left the capture unchanged"


@pytest.mark.parametrize("kind", KINDS)
def test_mismatched_noisy_capture_is_finite_and_positive(kind, setup, scene):
    model = CaptureModel(photons=1e6, ambient=0.2)
    y = simulate_mismatched(setup, scene, TRUE_POSITION, kind, model=model, seed=3)
    nominal = simulate_capture(setup, scene, TRUE_POSITION, model=model, seed=3)
    assert np.all(np.isfinite(y)) and np.all(y > 0)
    assert not np.array_equal(y, nominal)


@pytest.mark.parametrize("photons", [1e6, np.inf])
def test_none_is_the_nominal_capture(photons, setup, scene):
    model = CaptureModel(photons=photons, ambient=0.2, read_noise=2.0)
    y = simulate_mismatched(setup, scene, TRUE_POSITION, "none", model=model, seed=7)
    nominal = simulate_capture(setup, scene, TRUE_POSITION, model=model, seed=7)
    np.testing.assert_array_equal(y, nominal)


def test_neutral_hooks_leave_simulate_capture_unchanged(setup, scene):
    model = CaptureModel(photons=1e5, ambient=0.5)
    plain = simulate_capture(setup, scene, TRUE_POSITION, model=model, seed=1)
    hooked = simulate_capture(
        setup,
        scene,
        TRUE_POSITION,
        model=model,
        seed=1,
        wall_gain=np.ones(setup.wall.shape),
        extra_signal=lambda s: np.zeros_like(s),
    )
    np.testing.assert_array_equal(plain, hooked)


def test_hooks_act_on_the_noiseless_signal(setup, scene, nominal_clean):
    model = CaptureModel(photons=np.inf, ambient=0.2)
    gain = np.full((*setup.wall.shape, 3), 2.0)
    doubled = simulate_capture(setup, scene, TRUE_POSITION, model=model, wall_gain=gain)
    np.testing.assert_allclose(doubled, 2.0 * nominal_clean, rtol=1e-6)
    extra = np.full((*setup.wall.shape, 3), 0.25)
    shifted = simulate_capture(
        setup, scene, TRUE_POSITION, model=model, extra_signal=extra, wall_gain=gain
    )
    np.testing.assert_allclose(shifted, 2.0 * (nominal_clean + 0.25), rtol=1e-6)


def test_hook_shapes_are_checked(setup, scene):
    with pytest.raises(InputError, match="wall_gain"):
        simulate_capture(setup, scene, TRUE_POSITION, wall_gain=np.ones((3, 3)))
    with pytest.raises(InputError, match="extra_signal"):
        simulate_capture(setup, scene, TRUE_POSITION, extra_signal=np.ones((3, 3, 3)))


def test_unknown_mismatch_is_an_input_error(setup, scene):
    with pytest.raises(InputError, match="unknown mismatch"):
        simulate_mismatched(setup, scene, TRUE_POSITION, "wobble", model=CaptureModel(), seed=0)


def test_geometric_mismatches_change_only_the_rendering_setup(setup):
    assert set(GEOMETRIC) == {"falloff18", "rounded_corner", "thick_stand", "tilt"}
    assert mismatched_setup(setup, "falloff18").emitter.falloff_vertical == 18.0
    assert setup.emitter.falloff_vertical == 20.0
    thick = mismatched_setup(setup, "thick_stand").occluder.parts[0]
    assert thick.kind == "plate" and thick.stand_width == pytest.approx(0.012)
    for kind in ("rounded_corner", "tilt"):
        part = mismatched_setup(setup, kind).occluder.parts[0]
        assert part.kind == "mesh"
        assert part.stand_width == setup.occluder.parts[0].stand_width
    for kind in ("none", "albedo", "vignetting", "second_bounce"):
        assert mismatched_setup(setup, kind) is setup


def test_plate_mismatch_needs_a_plate(setup):
    boxed = dataclasses.replace(
        setup, occluder=Occluder((OccluderPart.box((0.05, 0.05, 0.05)),), None)
    )
    with pytest.raises(InputError, match="no part"):
        mismatched_setup(boxed, "tilt")
    with pytest.raises(InputError, match="no part"):
        mismatched_setup(boxed, "thick_stand")


def _area_xz(tris: np.ndarray) -> float:
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 2] - a[:, 2]) - (b[:, 2] - a[:, 2]) * (c[:, 0] - a[:, 0])
    return float(np.sum(np.abs(cross)) / 2)


def test_rounded_plate_geometry():
    w, h, r = 0.077, 0.075, 0.015
    tris = rounded_plate_triangles(w, h, r, segments=64)
    pts = tris.reshape(-1, 3)
    assert np.all(pts[:, 1] == 0.0)
    np.testing.assert_allclose(pts.min(axis=0), [0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(pts.max(axis=0), [w, 0, h], atol=1e-15)
    assert _area_xz(tris) == pytest.approx(w * h - r * r * (1 - np.pi / 4), rel=1e-4)
    # the top-right corner itself is gone: no vertex near (w, h)
    assert np.min(np.hypot(pts[:, 0] - w, pts[:, 2] - h)) > 0.9 * r * (np.sqrt(2) - 1)


def test_tilted_plate_geometry():
    w, h = 0.077, 0.075
    tris = tilted_plate_triangles(w, h, 4.0)
    pts = tris.reshape(-1, 3)
    np.testing.assert_allclose(pts.mean(axis=0)[[0, 1]], [w / 2, 0.0], atol=1e-3)
    half_depth = 0.5 * w * np.sin(np.deg2rad(4.0))
    assert pts[:, 1].max() == pytest.approx(half_depth)
    assert pts[:, 1].min() == pytest.approx(-half_depth)
    assert _area_xz(tris) == pytest.approx(w * h * np.cos(np.deg2rad(4.0)))


def test_photometric_patterns():
    shape = (40, 50)
    g = albedo_gain(shape)
    assert g.shape == shape
    assert g.max() == pytest.approx(1.1, abs=2e-3) and g.min() == pytest.approx(0.9, abs=2e-3)
    v = vignetting_gain(shape)
    assert v.max() <= 1.0 and v.max() > 0.999
    assert v[0, 0] == pytest.approx(0.8, abs=0.01) and v[-1, -1] == pytest.approx(0.8, abs=0.01)
    s = np.random.default_rng(0).uniform(1.0, 2.0, (*shape, 3))
    e = second_bounce(s)
    assert e.shape == s.shape and np.all(e > 0)
    np.testing.assert_allclose(e.mean(axis=(0, 1)), 0.03 * s.mean(axis=(0, 1)), rtol=1e-12)
    # strongly blurred: far smoother than the signal
    assert np.std(np.diff(e, axis=1)) < 1e-2 * np.std(np.diff(0.03 * s, axis=1))


# ------------------------------------------------------------ benchmarks


def _check_sweep(sweep: bp.LambdaSweep, lambdas: tuple[float, ...]) -> None:
    assert sweep.lambdas == list(lambdas)
    assert len(sweep.psnr_db) == len(lambdas)
    assert sweep.best_lambda in sweep.lambdas
    assert sweep.best_psnr_db == max(sweep.psnr_db)
    assert len(sweep.auto_lambda) == 3
    assert sweep.gap_db == pytest.approx(sweep.best_psnr_db - sweep.auto_psnr_db)


def test_bench_pipeline_structure(bench_setup):
    setup = bench_setup
    lambdas = (1e-5, 1e-3)
    labels: list[tuple[str, float]] = []
    seen: list[bp.PipelineCase] = []
    r = bp.bench_pipeline(
        setup,
        scenes=["bars", "blobs"],
        photons=[1e5],
        schedule=TINY_SCHEDULE,
        lambdas=lambdas,
        progress=lambda label, f: labels.append((label, f)),
        on_case=seen.append,
    )
    assert isinstance(r, bp.PipelineBench)
    assert (r.wall_shape, r.scene_shape, r.quick) == (setup.wall.shape, setup.scene.shape, False)
    assert [(c.scene, c.photons) for c in r.cases] == [("bars", 1e5), ("blobs", 1e5)]
    assert seen == r.cases
    for c in r.cases:
        assert c.true_position == TRUE_POSITION
        assert len(c.estimate) == 3 and len(c.subspace_estimate) == 3
        assert len(c.per_channel) == 3
        err = 100 * (np.array(c.estimate) - TRUE_POSITION)
        np.testing.assert_allclose(c.error_axes_cm, err)
        assert c.error_cm == pytest.approx(np.linalg.norm(err))
        for value in (
            c.psnr_est_db,
            c.psnr_true_db,
            c.ssim_est,
            c.ssim_true,
            c.psnr_est_registered_db,
        ):
            assert np.isfinite(value)
        assert len(c.lambda_est) == 3 and len(c.lambda_true) == 3
        _check_sweep(c.sweep_est, lambdas)
        _check_sweep(c.sweep_true, lambdas)
        assert c.sweep_est.auto_psnr_db == c.psnr_est_db
        assert c.sweep_true.auto_psnr_db == c.psnr_true_db
        for stage in ("simulate", "localize", "transport", "reconstruct", "reconstruct_true"):
            assert c.timings[stage] >= 0
        assert c.peak_rss_bytes > 0
    assert r.peak_rss_bytes >= max(c.peak_rss_bytes for c in r.cases)
    fractions = [f for _, f in labels]
    assert fractions and 0.0 <= min(fractions) and max(fractions) == pytest.approx(1.0)
    data = json.loads(json.dumps(r.to_dict()))
    assert data["benchmark"] == "pipeline"
    assert data["cases"][0]["sweep_est"]["lambdas"] == list(lambdas)


def test_bench_pipeline_rejects_bad_input(bench_setup):
    setup = bench_setup
    with pytest.raises(InputError, match="unknown built-in scene"):
        bp.bench_pipeline(setup, scenes=["nope"], schedule=TINY_SCHEDULE)
    with pytest.raises(InputError, match="photons"):
        bp.bench_pipeline(setup, scenes=["bars"], photons=[0.0], schedule=TINY_SCHEDULE)


def test_bench_mismatch_structure(bench_setup):
    setup = bench_setup
    r = bm.bench_mismatch(setup, kinds=["tilt", "albedo"], schedule=TINY_SCHEDULE)
    assert isinstance(r, bm.MismatchBench)
    assert [c.kind for c in r.cases] == ["none", "tilt", "albedo", "albedo+flat"]
    assert r.true_position == TRUE_POSITION and r.scene == "mushroom"
    none = r.cases[0]
    assert none.shift_cm == (0.0, 0.0, 0.0) and none.shift_norm_cm == 0.0
    for c in r.cases:
        assert c.description.startswith(MISMATCHES[c.kind.removesuffix("+flat")])
        shift = 100 * (np.array(c.estimate) - none.estimate)
        np.testing.assert_allclose(c.shift_cm, shift)
        assert c.shift_norm_cm == pytest.approx(np.linalg.norm(shift))
        error = 100 * (np.array(c.estimate) - TRUE_POSITION)
        np.testing.assert_allclose(c.error_cm, error)
        assert c.error_norm_cm == pytest.approx(np.linalg.norm(error))
        assert len(c.subspace_shift_cm) == 3 and len(c.subspace_error_cm) == 3
        assert np.isfinite(c.psnr_est_db) and np.isfinite(c.psnr_true_db)
        assert len(c.lambda_est) == 3
        assert c.timings["localize"] >= 0
    # the nominal fine transport is shared by the photometric kinds
    assert r.cases[2].timings["fine_transport"] == 0.0
    assert r.cases[1].timings["fine_transport"] > 0.0
    assert "flat field" in r.cases[3].description
    data = json.loads(json.dumps(r.to_dict()))
    assert data["benchmark"] == "mismatch"
    assert [c["kind"] for c in data["cases"]] == ["none", "tilt", "albedo", "albedo+flat"]
    plain = bm.bench_mismatch(setup, kinds=["albedo"], schedule=TINY_SCHEDULE, flat_field=False)
    assert [c.kind for c in plain.cases] == ["none", "albedo"]
    assert all(c.fitted_falloff == {} for c in r.cases)


def test_bench_mismatch_records_a_fitted_falloff(bench_setup):
    setup = dataclasses.replace(
        bench_setup,
        emitter=dataclasses.replace(bench_setup.emitter, fit_falloff=("vertical",)),
    )
    r = bm.bench_mismatch(setup, kinds=["falloff18"], schedule=TINY_SCHEDULE)
    for c in r.cases:
        assert set(c.fitted_falloff) == {"vertical"}
        assert 0.0 <= c.fitted_falloff["vertical"] <= 40.0
    (table,) = mismatch_tables(json.loads(json.dumps(r.to_dict())))
    assert table.headers[:3] == ["setup", "mismatch", "fitted"]
    assert [row[2].split()[0] for row in table.rows] == ["v", "v"]


def test_bench_mismatch_rejects_unknown_kind(bench_setup):
    setup = bench_setup
    with pytest.raises(InputError, match="unknown mismatch"):
        bm.bench_mismatch(setup, kinds=["wobble"], schedule=TINY_SCHEDULE)


@pytest.fixture
def tiny_cli(tmp_path, monkeypatch):
    """A small setup file, and the benchmarks' default search made tiny."""
    path = tmp_path / "small.toml"
    path.write_text(SMALL_TOML.replace("shape = [6, 7]", "shape = [8, 9]"))
    for module in (bp, bm):
        monkeypatch.setattr(module, "default_schedule", lambda quick: TINY_SCHEDULE)
    monkeypatch.setattr(bp, "SWEEP_LAMBDAS", (1e-4,))
    return path


def test_cli_bench_pipeline_prints_tables_and_json(tiny_cli, tmp_path, capsys):
    out = tmp_path / "pipeline.json"
    argv = ["bench", "pipeline", "--setup", str(tiny_cli), "--scenes", "letters"]
    assert main([*argv, "--photons", "1e6", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for label in (
        "err cm",
        "PSNR est",
        "PSNR true",
        "est regist.",
        "best lambda",
        "localize",
        "peak MiB",
    ):
        assert label in text
    data = json.loads(out.read_text())
    assert data["benchmark"] == "pipeline" and len(data["cases"]) == 1
    assert data["partial"] is False
    assert data["machine"]["cpus"] >= 1 and data["machine"]["date"].endswith("UTC")
    # the docs' tables are re-made from the JSON: the same rows as printed
    case = data["cases"][0]
    error = f"{case['error_cm']:.2f}"
    printed = next(line for line in text.splitlines() if line.strip().startswith("letters"))
    assert error in printed.split()
    md = tmp_path / "accuracy.md"
    argv = ["bench", "markdown", str(out), str(out), "--out", str(md), "--part", "accuracy"]
    assert main([*argv, "--title", "Accuracy"]) == 0
    page = md.read_text()
    assert page.startswith("# Accuracy") and data["machine"]["date"] in page
    rows = [r for r in page.splitlines() if r.startswith("| letters |")]
    # localization and lambda tables, each with the row of both results
    assert len(rows) == 4 and all(f"| {error} |" in r for r in rows[:2])
    assert "seconds per stage" not in page  # a performance table
    perf = tmp_path / "performance.md"
    assert main(["bench", "markdown", str(out), "--out", str(perf), "--part", "performance"]) == 0
    assert "seconds per stage" in perf.read_text() and "err cm" not in perf.read_text()
    # against itself: nothing moved, nothing slower
    capsys.readouterr()
    assert main(["bench", "compare", str(out), "--baseline", str(out)]) == 0
    assert "largest move of the estimate 0.000 mm" in capsys.readouterr().out
    # against a baseline twice as fast and 1 dB better: both tolerances fail, exit 1
    faster = json.loads(out.read_text())
    faster["cases"][0]["timings"]["total"] /= 2.0
    faster["cases"][0]["psnr_est_db"] += 1.0
    base = tmp_path / "faster.json"
    base.write_text(json.dumps(faster))
    assert main(["bench", "compare", str(out), "--baseline", str(base)]) == 1
    err = capsys.readouterr().err
    assert "100 % slower" in err and "1.00 dB worse" in err
    # a baseline of other captures compares nothing: a user error
    faster["cases"][0]["scene"] = "bars"
    base.write_text(json.dumps(faster))
    assert main(["bench", "compare", str(out), "--baseline", str(base)]) == 2
    assert "no case of the run is in the baseline" in capsys.readouterr().err


def test_cli_bench_mismatch_prints_table_and_json(tiny_cli, tmp_path, capsys):
    out = tmp_path / "mismatch.json"
    argv = ["bench", "mismatch", "--setup", str(tiny_cli), "--kinds", "vignetting"]
    assert main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for label in ("mismatch", "|moved|", "|error|", "none", "vignetting", "PSNR est"):
        assert label in text
    data = json.loads(out.read_text())
    assert [c["kind"] for c in data["cases"]] == ["none", "vignetting", "vignetting+flat"]


def test_cli_bench_markdown_rejects_what_is_not_a_finished_result(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    partial = tmp_path / "partial.json"
    bad.write_text("{not json")
    partial.write_text(json.dumps({"benchmark": "pipeline", "partial": True, "cases": []}))
    for path, word in ((bad, "JSON"), (partial, "partial"), (tmp_path / "none.json", "JSON")):
        assert main(["bench", "markdown", str(path), "--out", str(tmp_path / "o.md")]) == 2
        err = capsys.readouterr().err.strip()
        assert word in err and str(path) in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o.md").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["bench", "pipeline", "--photons", "0"],
        ["bench", "pipeline", "--ambient", "-1"],
        ["bench", "mismatch", "--photons", "0"],
        ["bench", "pipeline", "--setup", "no-such-setup"],
    ],
)
def test_cli_bench_job_rejects_bad_input(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "error" in err and "\n" not in err
