"""The ``periscope`` command line, and the simulator behind ``periscope simulate``."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from conftest import (
    SMALL_TOML,
    TRUE_POSITION,
    assert_one_line_error,
    relative_error,
    run_cli,
    small_setup,
)
from periscope.engine.arrays import resize_area
from periscope.engine.errors import InputError
from periscope.engine.model.oracle import oracle_area_transport
from periscope.engine.model.setup import load_setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim.scenes import BUILTIN_SCENES, PHOTOGRAPHS, SYNTHETIC_SCENES, builtin_scene
from periscope.engine.sim.simulate import (
    CaptureModel,
    oversampled_shape,
    reference_scene,
    simulate_capture,
)

from periscope.cli import build_parser, main


@pytest.fixture
def setup_file(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL_TOML)
    return path


def simulate(setup_file, out, *extra: str):
    """``periscope simulate`` of the bars scene on the small setup; returns the capture."""
    proc = run_cli(
        "simulate", "--setup", str(setup_file), "--scene", "bars", "--out", str(out), *extra
    )
    assert proc.returncode == 0, proc.stderr
    return np.load(out)


# ------------------------------------------------------------- help, presets


def test_top_level_help_lists_the_subcommands() -> None:
    proc = run_cli("--help")
    assert proc.returncode == 0, proc.stderr
    for name in ("presets", "devices", "simulate", "transport"):
        assert name in proc.stdout


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def test_every_subcommand_has_a_help_line() -> None:
    parser = build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {a.dest: a.help for a in action._choices_actions}
    assert set(helps) == set(action.choices)
    for name, text in helps.items():
        assert text and len(text) > 10, f"'periscope {name}' has no help line"


@pytest.mark.parametrize("name", sorted(subcommands()))
def test_each_subcommand_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: periscope {name}")
    assert len(out.splitlines()) > 2


def test_subcommand_help_in_a_process() -> None:
    proc = run_cli("transport", "--help")
    assert proc.returncode == 0
    assert "--setup" in proc.stdout and "--occluder" in proc.stdout and "--out" in proc.stdout


def test_presets_lists_nature2019() -> None:
    proc = run_cli("presets")
    assert proc.returncode == 0, proc.stderr
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("nature2019"))
    assert "126x126" in line and "29x36" in line


def test_devices_names_a_default(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "default:" in out


# ------------------------------------------------------------- transport


def test_transport_writes_a_matching_float32_matrix(setup_file, tmp_path) -> None:
    out = tmp_path / "A.npy"
    proc = run_cli("transport", "--setup", str(setup_file), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    a = np.load(out)
    setup = load_setup(setup_file)
    assert a.dtype == np.float32 and a.shape == (16 * 20, 6 * 7)
    np.testing.assert_allclose(a, TransportModel(setup).matrix(TRUE_POSITION), rtol=1e-6, atol=0)
    assert relative_error(a, oracle_area_transport(setup, TRUE_POSITION)) <= 1e-4


def test_transport_occluder_option_overrides_the_setup(setup_file, tmp_path) -> None:
    out = tmp_path / "A.npy"
    where = (0.42, 0.5, 0.18)
    proc = run_cli(
        "transport", "--setup", str(setup_file), "--occluder", "0.42,0.5,0.18", "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr
    setup = load_setup(setup_file)
    a = np.load(out)
    np.testing.assert_allclose(a, TransportModel(setup).matrix(where), rtol=1e-6, atol=0)
    assert relative_error(a, TransportModel(setup).matrix(TRUE_POSITION)) > 1e-2


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("0.4,0.5", ["--occluder", "x,y,z"]),
        ("a,b,c", ["--occluder", "x,y,z"]),
        ("0.4,0.5,0.2,0.1", ["--occluder"]),
        ("0.4,1.5,0.2", ["outside"]),  # beyond the wall
        ("0.4,-0.2,0.2", ["outside"]),  # behind the scene plane
    ],
)
@pytest.mark.parametrize("command", ["transport", "simulate"])
def test_bad_occluder_text_exits_2(setup_file, tmp_path, command, text, words) -> None:
    out = tmp_path / "out.npy"
    extra = ["--scene", "bars"] if command == "simulate" else []
    proc = run_cli(
        command, "--setup", str(setup_file), *extra, f"--occluder={text}", "--out", str(out)
    )
    assert_one_line_error(proc, *words)
    assert not out.exists()


def test_preset_name_is_accepted_as_a_setup(tmp_path) -> None:
    """``--setup nature2019`` loads the preset (checked cheaply: its wall is at y = 1.03)."""
    proc = run_cli(
        "transport",
        "--setup",
        "nature2019",
        "--occluder",
        "0.4,1.2,0.2",
        "--out",
        str(tmp_path / "a"),
    )
    assert_one_line_error(proc, "outside", "1.03")


# ------------------------------------------------------------- simulate


def test_simulate_writes_a_capture(setup_file, tmp_path) -> None:
    y = simulate(setup_file, tmp_path / "y.npy", "--seed", "1")
    assert y.shape == (16, 20, 3) and y.dtype == np.float32
    assert np.all(np.isfinite(y)) and np.all(y >= 0) and y.max() > 0
    # bars: every channel carries light
    assert np.all(y.reshape(-1, 3).mean(axis=0) > 0)


def test_simulate_seed_reproducibility(setup_file, tmp_path) -> None:
    a = simulate(setup_file, tmp_path / "a.npy", "--seed", "7", "--photons", "1e4")
    b = simulate(setup_file, tmp_path / "b.npy", "--seed", "7", "--photons", "1e4")
    c = simulate(setup_file, tmp_path / "c.npy", "--seed", "8", "--photons", "1e4")
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # the difference is noise, not signal: both are close to each other overall
    assert relative_error(c, a) < 0.1


def test_simulate_scene_oversample_and_saved_truth(setup_file, tmp_path) -> None:
    """The bars rendered at 2 x 2 pixels per patch (default) differ from the bars on the
    grid (--scene-oversample 1); --save-scene writes their average on the scene grid."""
    fine = simulate(
        setup_file, tmp_path / "a.npy", "--photons", "inf", "--save-scene", str(tmp_path / "t.npy")
    )
    on_grid = simulate(
        setup_file, tmp_path / "b.npy", "--photons", "inf", "--scene-oversample", "1"
    )
    assert relative_error(fine, on_grid) > 1e-3
    truth = np.load(tmp_path / "t.npy")
    setup = load_setup(setup_file)
    expected = builtin_scene("bars", oversampled_shape(setup)).reshape(6, 2, 7, 2, 3)
    np.testing.assert_allclose(truth, expected.mean(axis=(1, 3)), rtol=1e-6)
    for bad in ("0", "5"):
        proc = run_cli(
            "simulate", "--setup", str(setup_file), "--scene", "bars",
            "--out", str(tmp_path / "c.npy"), "--scene-oversample", bad,
        )  # fmt: skip
        assert_one_line_error(proc, "--scene-oversample")


def test_simulate_ambient_adds_a_smooth_positive_background(setup_file, tmp_path) -> None:
    clean = simulate(setup_file, tmp_path / "a.npy", "--photons", "inf")
    lit = simulate(setup_file, tmp_path / "b.npy", "--photons", "inf", "--ambient", "0.3")
    background = lit.astype(np.float64) - clean
    assert np.all(background > 0)
    # its level: 0.3 × the mean signal of each channel
    np.testing.assert_allclose(
        background.mean(axis=(0, 1)), 0.3 * clean.mean(axis=(0, 1)), rtol=1e-4
    )
    # smooth: second differences along both axes are tiny next to the level
    for axis in (0, 1):
        curvature = np.abs(np.diff(background, n=2, axis=axis)).max()
        assert curvature < 1e-3 * background.mean()
    # whereas the shadow-bearing signal itself is not that smooth
    assert np.abs(np.diff(clean, n=2, axis=1)).max() > 1e-2 * clean.mean()


def test_simulate_png_and_npy_scenes(setup_file, tmp_path) -> None:
    """One bright pixel at the top-left of an image: PNG (sRGB 255 = 1.0) equals NPY."""
    from PIL import Image

    pixels = np.zeros((6, 7, 3), dtype=np.uint8)
    pixels[0, 0] = 255
    Image.fromarray(pixels).save(tmp_path / "dot.png")
    np.save(tmp_path / "dot.npy", pixels.astype(np.float64) / 255)
    ys = []
    for name in ("dot.png", "dot.npy"):
        out = tmp_path / f"{name}.capture.npy"
        proc = run_cli(
            "simulate",
            "--setup",
            str(setup_file),
            "--scene",
            str(tmp_path / name),
            "--photons",
            "inf",
            "--out",
            str(out),
        )
        assert proc.returncode == 0, proc.stderr
        ys.append(np.load(out))
    np.testing.assert_allclose(ys[0], ys[1], rtol=1e-6)
    setup = load_setup(setup_file)
    # the simulator: 2x the samples per patch axis, 2 x 2 points per wall pixel averaged
    # (the image is rendered at 2 x 2 pixels per patch: the dot fills its patch's four)
    fine = setup.with_subsamples(6).with_wall_shape((32, 40))
    a_fine = TransportModel(fine).matrix(TRUE_POSITION).astype(np.float64)
    a_fine = a_fine.reshape(16, 2, 20, 2, -1).mean(axis=(1, 3)).reshape(16 * 20, -1)
    expected = a_fine[:, 0]
    np.testing.assert_allclose(
        ys[1][:, :, 0].ravel(), expected, rtol=1e-5, atol=1e-7 * expected.max()
    )


@pytest.mark.parametrize(
    ("name", "content", "words"),
    [
        ("nosuch", None, ["nosuch"]),
        ("junk.npy", b"not an array", ["junk.npy", "npy"]),
        ("junk.png", b"not an image", ["junk.png", "decode"]),
    ],
)
def test_simulate_bad_scene_exits_2(setup_file, tmp_path, name, content, words) -> None:
    if content is not None:
        (tmp_path / name).write_bytes(content)
        name = str(tmp_path / name)
    proc = run_cli(
        "simulate", "--setup", str(setup_file), "--scene", name, "--out", str(tmp_path / "y")
    )
    assert_one_line_error(proc, *words)


# ------------------------------------------------- the simulator in-process


def test_noiseless_simulation_equals_fine_transport_times_scene() -> None:
    """photons = inf, ambient = 0: y = A_fine f.

    A_fine: 2× the cells per patch axis and 2 × 2 points per wall pixel averaged.
    """
    setup = small_setup(wall=(16, 16), scene=(6, 7), subsamples=2)
    scene = builtin_scene("mushroom", setup.scene.shape)
    y = simulate_capture(
        setup, scene, TRUE_POSITION, model=CaptureModel(photons=np.inf, ambient=0.0)
    )
    fine = setup.with_subsamples(4).with_wall_shape((32, 32))
    a_fine = oracle_area_transport(fine, TRUE_POSITION).reshape(16, 2, 16, 2, -1).mean(axis=(1, 3))
    expected = (a_fine.reshape(256, -1) @ scene.reshape(-1, 3)).reshape(16, 16, 3)
    assert relative_error(y, expected) <= 1e-4
    # and it is the fine model, not the reconstruction's own sampling
    a_coarse = oracle_area_transport(setup, TRUE_POSITION)
    assert relative_error(y, (a_coarse @ scene.reshape(-1, 3)).reshape(16, 16, 3)) > 1e-3


def test_oversampled_scene_is_rendered_on_its_own_finer_grid() -> None:
    """A scene at 2x the scene shape: y = A_fine' f' with 2 x 2 scene pixels per patch.

    A_fine' (oracle): the 2x scene grid sampled at the same density per metre
    as the on-grid fine model; a scene that repeats each patch's value over its
    four sub-pixels renders exactly as the on-grid scene; any other does not.
    """
    setup = small_setup(wall=(16, 16), scene=(6, 7), subsamples=2)
    model = CaptureModel(photons=np.inf, ambient=0.0)
    drawn = builtin_scene("mushroom", oversampled_shape(setup))
    y = simulate_capture(setup, drawn, TRUE_POSITION, model=model)
    fine = setup.with_scene_shape((12, 14)).with_subsamples(2).with_wall_shape((32, 32))
    a_fine = oracle_area_transport(fine, TRUE_POSITION).reshape(16, 2, 16, 2, -1).mean(axis=(1, 3))
    expected = (a_fine.reshape(256, -1) @ drawn.reshape(-1, 3)).reshape(16, 16, 3)
    assert relative_error(y, expected) <= 1e-4
    on_grid = builtin_scene("blobs", setup.scene.shape)
    repeated = np.repeat(np.repeat(on_grid, 2, axis=0), 2, axis=1)
    same = simulate_capture(setup, repeated, TRUE_POSITION, model=model)
    plain = simulate_capture(setup, on_grid, TRUE_POSITION, model=model)
    assert relative_error(same, plain) <= 1e-5
    reference = reference_scene(drawn, setup)
    assert reference.shape == (6, 7, 3)
    assert np.allclose(reference, drawn.reshape(6, 2, 7, 2, 3).mean(axis=(1, 3)))


def test_simulator_rejects_a_scene_shape_that_is_no_multiple_of_the_grid() -> None:
    setup = small_setup(wall=(16, 16), scene=(6, 7), subsamples=2)
    with pytest.raises(InputError, match="integer multiple"):
        simulate_capture(setup, np.ones((12, 13, 3)), TRUE_POSITION)
    with pytest.raises(InputError, match="must divide"):
        simulate_capture(setup, np.ones((18, 21, 3)), TRUE_POSITION, model=CaptureModel(fine=1))


def test_photon_noise_has_poisson_statistics() -> None:
    """With k = photons / max(signal), (y − s)·k is Poisson: variance s·k (+ read noise²)."""
    setup = small_setup(wall=(20, 20))
    scene = builtin_scene("blobs", setup.scene.shape)
    clean = simulate_capture(setup, scene, TRUE_POSITION, model=CaptureModel(photons=np.inf))
    s = clean.astype(np.float64)
    for photons, read in ((2e4, 0.0), (2e4, 60.0)):
        model = CaptureModel(photons=photons, read_noise=read)
        y = simulate_capture(setup, scene, TRUE_POSITION, model=model, seed=3).astype(np.float64)
        gain = photons / s.max()
        z = (y - s) * gain / np.sqrt(s * gain + read**2)
        assert abs(z.mean()) < 0.15
        assert 0.9 < z.std() < 1.1, (photons, read, z.std())


def test_builtin_scenes_are_drawn_at_any_shape() -> None:
    for name in BUILTIN_SCENES:
        for shape in ((5, 6), (29, 36)):
            img = builtin_scene(name, shape)
            assert img.shape == (*shape, 3)
            assert img.min() >= 0 and img.max() <= 1 and img.max() > img.min()


@pytest.mark.parametrize("name", PHOTOGRAPHS)
def test_photographs_are_centre_cropped_linear_and_area_averaged(name: str) -> None:
    """A photograph keeps its proportions (cropped about its centre, not stretched),
    is decoded from sRGB to linear radiance, and keeps the mean radiance of the crop."""
    import skimage.data

    picture = np.asarray(getattr(skimage.data, name)())[:, :, :3] / 255.0
    h, w = picture.shape[:2]
    for shape in ((29, 36), (12, 12), (8, 20)):
        aspect = shape[1] / shape[0]
        if w / h > aspect:  # too wide: keep the middle columns
            keep = round(h * aspect)
            crop = picture[:, (w - keep) // 2 : (w - keep) // 2 + keep]
        else:
            keep = round(w / aspect)
            crop = picture[(h - keep) // 2 : (h - keep) // 2 + keep]
        # the sRGB decoding curve, written out here independently of scene_io
        linear = np.where(crop <= 0.04045, crop / 12.92, ((crop + 0.055) / 1.055) ** 2.4)
        img = builtin_scene(name, shape)
        assert img.shape == (*shape, 3)
        np.testing.assert_allclose(img.mean(axis=(0, 1)), linear.mean(axis=(0, 1)), rtol=1e-9)
        # left and right halves (top and bottom) of the crop stay where they were
        half = shape[1] // 2
        if shape[1] % 2 == 0 and crop.shape[1] % 2 == 0:
            np.testing.assert_allclose(
                img[:, :half].mean(), linear[:, : crop.shape[1] // 2].mean(), rtol=1e-9
            )
    # drawn twice as fine and area-averaged, the same image (area averaging all the way)
    fine, coarse = builtin_scene(name, (58, 72)), builtin_scene(name, (29, 36))
    np.testing.assert_allclose(resize_area(fine, (29, 36)), coarse, atol=1e-12)


def test_bench_pipeline_reports_the_drawn_scenes_by_default_and_takes_photographs() -> None:
    parser = build_parser()
    assert parser.parse_args(["bench", "pipeline"]).scenes == list(SYNTHETIC_SCENES)
    args = parser.parse_args(["bench", "pipeline", "--scenes", *PHOTOGRAPHS])
    assert args.scenes == list(PHOTOGRAPHS)
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "pipeline", "--scenes", "lena"])
