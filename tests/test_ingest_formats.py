"""Other captures: 16-bit TIFF, PNG, .npz and the published dataset's MATLAB files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import tifffile
from conftest import SMALL_TOML, TRUE_POSITION, small_setup
from periscope.engine.capture.ingest import load_capture
from periscope.engine.errors import InputError
from periscope.engine.model.grids import Camera
from periscope.engine.model.setup import load_setup_text
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, simulate_capture
from PIL import Image
from pngfiles import write_png
from rawfiles import mosaic_from_planes

from periscope.cli import main

WALL = (16, 20)


def blocks(a: np.ndarray, k: int = 2) -> np.ndarray:
    h, w = a.shape[0] // k, a.shape[1] // k
    return a.astype(np.float64).reshape(h, k, w, k, -1).mean(axis=(1, 3))


def test_16_bit_tiff(tmp_path: Path) -> None:
    img = np.random.default_rng(0).integers(0, 60000, size=(32, 40, 3), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "c.tif", img, photometric="rgb")
    m = load_capture(tmp_path / "c.tif", small_setup(wall=WALL))
    np.testing.assert_allclose(m.data, blocks(img), rtol=1e-12)
    assert m.metadata["format"] == "tiff" and m.metadata["exposure_normalized"] is False
    assert m.metadata["saturated_fraction"] == {"R": 0.0, "G": 0.0, "B": 0.0}


def test_planar_tiff_with_crop(tmp_path: Path) -> None:
    img = np.random.default_rng(1).random((3, 40, 50)).astype(np.float32)
    tifffile.imwrite(tmp_path / "p.tiff", img, photometric="rgb", planarconfig="separate")
    setup = dataclasses.replace(small_setup(wall=WALL), camera=Camera(crop=(5, 4, 45, 36)))
    m = load_capture(tmp_path / "p.tiff", setup)
    np.testing.assert_allclose(m.data, blocks(np.moveaxis(img, 0, 2)[4:36, 5:45]), rtol=1e-6)


def test_8_bit_png(tmp_path: Path) -> None:
    img = np.random.default_rng(2).integers(1, 255, size=(32, 40, 3), dtype=np.uint8)
    Image.fromarray(img).save(tmp_path / "c.png")
    m = load_capture(tmp_path / "c.png", small_setup(wall=WALL))
    np.testing.assert_allclose(m.data, blocks(img), rtol=1e-12)


def test_npz_with_ground_truth(tmp_path: Path) -> None:
    setup = small_setup(wall=WALL)
    cap = np.random.default_rng(3).random((16, 20, 3))
    truth = np.random.default_rng(4).random((*setup.scene.shape, 3))
    np.savez(tmp_path / "c.npz", capture=cap, ground_truth=truth)
    m = load_capture(tmp_path / "c.npz", setup)
    np.testing.assert_array_equal(m.data, cap)
    assert m.ground_truth is not None
    np.testing.assert_array_equal(m.ground_truth, truth)


def write_mat(path: Path, rate_planes: np.ndarray, *, cfa: str = "RGGB", **fields) -> Path:
    """A dataset-style file: 'image' the Bayer mosaic of the summed frames."""
    shutter, n = fields.pop("shutter_speed", 0.2), fields.pop("iterations", 20)
    image = mosaic_from_planes(rate_planes * shutter * n, cfa)
    scipy.io.savemat(path, {"image": image, "shutter_speed": shutter, "iterations": n, **fields})
    return path


def test_mat_is_demosaiced_in_the_configured_layout_and_normalized(tmp_path: Path) -> None:
    rate = np.random.default_rng(5).uniform(1, 2, size=(32, 40, 3))
    path = write_mat(tmp_path / "d.mat", rate, cfa="RGGB")
    m = load_capture(path, small_setup(wall=WALL))
    np.testing.assert_allclose(m.data, blocks(rate), rtol=1e-6)
    assert m.metadata["shutter_speed"] == 0.2 and m.metadata["iterations"] == 20
    assert m.metadata["exposure_s"] == [pytest.approx(4.0)]
    # the same file read as BGGR swaps red and blue
    bggr = dataclasses.replace(small_setup(wall=WALL), camera=Camera(cfa="BGGR"))
    swapped = load_capture(path, bggr)
    np.testing.assert_allclose(swapped.data, blocks(rate)[:, :, ::-1], rtol=1e-6)


def test_mat_averaged_iterations_take_precedence(tmp_path: Path) -> None:
    rate = np.ones((32, 40, 3))
    path = write_mat(tmp_path / "d.mat", rate, iterations=20, averaged_iterations=10)
    m = load_capture(path, small_setup(wall=WALL))
    np.testing.assert_allclose(m.data, 2.0, rtol=1e-9)  # summed over 20, divided by 0.2 · 10
    assert m.metadata["averaged_iterations"] == 10


@pytest.mark.parametrize("channels", [3, 4])
def test_16_bit_png_reads_back_exactly(tmp_path: Path, channels: int) -> None:
    """All 16 bits survive (values above 255, odd low bytes), alpha is dropped."""
    img = np.random.default_rng(6).integers(0, 65535, size=(*WALL, channels), dtype=np.uint16)
    img[0, :4, :3] = 65535  # 4 of 320 cells saturated in every channel
    img[1, 0, :3] = (256, 257, 65534)
    write_png(tmp_path / "deep.png", img)
    m = load_capture(tmp_path / "deep.png", small_setup(wall=WALL))
    assert m.data.dtype == np.float64 and m.data.max() > 255
    np.testing.assert_array_equal(m.data, img[:, :, :3].astype(np.float64))
    assert m.metadata["format"] == "png" and m.metadata["dtype"] == "uint16"
    assert m.metadata["saturated_fraction"] == {"R": 4 / 320, "G": 4 / 320, "B": 4 / 320}


def test_16_bit_png_with_crop_matches_tiff(tmp_path: Path) -> None:
    """The same pixels as PNG and as TIFF give the same measurement."""
    img = np.random.default_rng(7).integers(0, 65535, size=(40, 50, 3), dtype=np.uint16)
    write_png(tmp_path / "c.png", img)
    tifffile.imwrite(tmp_path / "c.tif", img, photometric="rgb")
    setup = dataclasses.replace(small_setup(wall=WALL), camera=Camera(crop=(5, 4, 45, 36)))
    from_png = load_capture(tmp_path / "c.png", setup)
    np.testing.assert_array_equal(from_png.data, load_capture(tmp_path / "c.tif", setup).data)
    np.testing.assert_allclose(from_png.data, blocks(img[4:36, 5:45]), rtol=1e-12)


@pytest.mark.parametrize("channels", [1, 2])
def test_greyscale_png_is_refused_like_greyscale_tiff(tmp_path: Path, channels: int) -> None:
    img = np.full((*WALL, channels), 1000, dtype=np.uint16)
    write_png(tmp_path / "grey.png", img)
    with pytest.raises(InputError, match=r"grey.png: expected an RGB or RGBA PNG .* greyscale"):
        load_capture(tmp_path / "grey.png", small_setup(wall=WALL))


def test_dataset_file_ground_truth_reaches_the_report(tmp_path: Path) -> None:
    """A .mat capture with ground_truth: the report computes PSNR and SSIM against it."""
    setup = load_setup_text(SMALL_TOML)
    truth = builtin_scene("letters", setup.scene.shape)
    y = simulate_capture(
        setup.with_wall_shape((32, 40)),
        truth,
        TRUE_POSITION,
        model=CaptureModel(photons=np.inf, ambient=0.2),
    )
    write_mat(tmp_path / "cap.mat", y.astype(np.float64) * 1000, ground_truth=truth)
    (tmp_path / "s.toml").write_text(SMALL_TOML)
    status = main(
        [
            "reconstruct",
            str(tmp_path / "cap.mat"),
            "--setup",
            str(tmp_path / "s.toml"),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert status == 0
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["capture"]["format"] == "mat"
    assert result["quality"]["psnr_db"] > 10 and -1 <= result["quality"]["ssim"] <= 1
