"""Video-rate reconstruction: the cached, warm-started frames against the one-shot solver,
and the ``periscope video`` / ``periscope bench video`` commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION, assert_one_line_error, run_cli
from periscope.engine.bench.video import drifting_scene
from periscope.engine.errors import InputError
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.reconstruct import reconstruct_scene
from periscope.engine.inverse.video import FrameReconstructor, reconstruct_frames
from periscope.engine.model.setup import load_setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.report import psnr
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, simulate_capture
from PIL import Image

from periscope.cli import main


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A small setup, its normal system and four frames of a drifting scene."""
    folder = tmp_path_factory.mktemp("video")
    path = folder / "small.toml"
    path.write_text(SMALL_TOML.replace("shape = [6, 7]", "shape = [10, 12]"))
    setup = load_setup(path)
    model = CaptureModel(photons=1e6, ambient=0.2)
    base = builtin_scene("mushroom", setup.scene.shape)
    truths = [drifting_scene(base, k) for k in range(4)]
    frames = [
        simulate_capture(setup, t, TRUE_POSITION, model=model, seed=k).astype(np.float64)
        for k, t in enumerate(truths)
    ]
    system = NormalSystem.build(TransportModel(setup).matrix(TRUE_POSITION), setup.wall.shape)
    paths = []
    for k, y in enumerate(frames):
        paths.append(folder / f"frame{k}.npy")
        np.save(paths[-1], y.astype(np.float32))
    return setup, path, system, truths, frames, paths


def test_cached_frames_match_the_one_shot_reconstruction(sequence):
    setup, _, system, truths, frames, _ = sequence
    video = reconstruct_frames(
        system, frames, scene_shape=setup.scene.shape, max_iter=4000, tol=1e-8
    )
    assert video.frames.shape == (4, *setup.scene.shape, 3)
    assert video.frames.dtype == np.float32 and video.frames.min() >= 0.0
    for k in (1, 3):
        one = reconstruct_scene(
            system, frames[k], scene_shape=setup.scene.shape, lam=video.lam, max_iter=4000
        )
        # the same objective, solved warm from the previous frame: the same image
        assert psnr(video.frames[k], one.image) > 40.0
        assert abs(psnr(video.frames[k], truths[k]) - psnr(one.image, truths[k])) < 0.3
    # lambda was chosen on the first frame by the automatic rule
    first = reconstruct_scene(system, frames[0], scene_shape=setup.scene.shape)
    assert video.lam == first.lam
    assert video.frames_per_second > 0 and len(video.timings) == 3


def test_warm_start_saves_iterations_on_a_still_scene(sequence):
    setup, _, system, _, frames, _ = sequence
    lam = [3e-3] * 3
    still = [frames[0], frames[0], frames[0]]
    warm = FrameReconstructor(system, setup.scene.shape, lam=lam, max_iter=300, tol=1e-4)
    cold = FrameReconstructor(
        system, setup.scene.shape, lam=lam, max_iter=300, tol=1e-4, warm_start=False
    )
    its_warm = [warm.reconstruct(y)[1].iterations for y in still]
    its_cold = [cold.reconstruct(y)[1].iterations for y in still]
    assert its_warm[2] < its_cold[2] / 3


def test_frames_are_checked(sequence):
    setup, _, system, _, frames, _ = sequence
    rec = FrameReconstructor(system, setup.scene.shape, lam=1e-3)
    with pytest.raises(InputError, match="wall grid"):
        rec.reconstruct(frames[0][:-1])
    bad = frames[0].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        rec.reconstruct(bad)
    with pytest.raises(InputError, match="lambda"):
        FrameReconstructor(system, setup.scene.shape, lam=[1e-3, -1.0, 1e-3])


def test_video_command_writes_frames_and_rate(sequence, tmp_path, capsys):
    setup, setup_path, _, _, _, paths = sequence
    out = tmp_path / "v"
    args = ["video", *map(str, paths), "--setup", str(setup_path), "--out", str(out)]
    assert main(args) == 0
    assert "frames per second" in capsys.readouterr().out
    scenes = np.load(out / "scenes.npy")
    assert scenes.shape == (4, *setup.scene.shape, 3)
    summary = json.loads((out / "video.json").read_text())
    assert summary["frames_per_second"] > 0 and len(summary["per_frame"]) == 3
    assert summary["occluder_position"] == list(TRUE_POSITION)
    pngs = sorted((out / "frames").glob("frame_*.png"))
    assert len(pngs) == 4
    assert np.asarray(Image.open(pngs[0])).shape == (*setup.scene.shape, 3)
    sheet = np.asarray(Image.open(out / "contact.png"))
    assert sheet.shape[2] == 3 and sheet.max() > 0


def test_video_command_bad_input(sequence, tmp_path: Path):
    _, setup_path, _, _, _, paths = sequence
    proc = run_cli(
        "video", str(paths[0]), str(tmp_path / "nope.npy"), "--setup", str(setup_path),
        "--out", str(tmp_path / "o"),
    )  # fmt: skip
    assert_one_line_error(proc, "nope.npy", "no such file")
    wrong = tmp_path / "wrong.npy"
    np.save(wrong, np.ones((5, 5, 3), np.float32))
    proc = run_cli(
        "video", str(paths[0]), str(wrong), "--setup", str(setup_path),
        "--out", str(tmp_path / "o2"),
    )  # fmt: skip
    assert_one_line_error(proc, "wrong.npy")
    lit = tmp_path / "lit.toml"
    lit.write_text(setup_path.read_text().replace("[scene]", "[scene]\nmargin = 0.2", 1))
    proc = run_cli(
        "video", *map(str, paths), "--setup", str(lit), "--out", str(tmp_path / "o3"),
    )  # fmt: skip
    assert_one_line_error(proc, "margin to 0")
    fit = tmp_path / "fit.toml"
    text = setup_path.read_text()
    assert "[emitter]" in text
    fit.write_text(text.replace("[emitter]", '[emitter]\nfit_falloff = ["vertical"]', 1))
    proc = run_cli(
        "video", *map(str, paths), "--setup", str(fit), "--out", str(tmp_path / "o4"),
    )  # fmt: skip
    assert_one_line_error(proc, "fit_falloff")


def test_bench_video_runs_and_reports_a_ratio(sequence, tmp_path: Path):
    _, setup_path, _, _, _, _ = sequence
    out = tmp_path / "b.json"
    proc = run_cli(
        "bench", "video", "--setup", str(setup_path), "--frames", "3",
        "--baseline-frames", "1", "--json", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["benchmark"] == "video" and data["frames"] == 3
    assert data["ratio"] > 1.0 and data["seconds_per_frame"] > 0
    assert len(data["psnr_db"]) == 3 and min(data["psnr_db"]) > 10.0
