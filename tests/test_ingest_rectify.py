"""The wall region: crop boxes, four corners and the projective rectification."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML, assert_one_line_error, run_cli, small_setup
from periscope.engine.capture.rectify import Region, homography, resample
from periscope.engine.errors import SetupError
from periscope.engine.model.grids import Camera
from periscope.engine.model.quadrilateral import quadrilateral_problem
from periscope.engine.model.setup import load_setup_text

GRID = (16, 20)
OBLIQUE = ((41.3, 30.2), (236.0, 52.5), (225.4, 186.1), (50.7, 171.6))


def wall_function(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A smooth wall image in grid coordinates (s along columns, t along rows), 3 channels."""
    base = 1.0 + 0.5 * np.sin(0.4 * s + 0.2) * np.cos(0.3 * t) + 0.02 * s
    return np.stack([base, base * (1 + 0.01 * t), 2.0 - 0.5 * base], axis=-1)


def ideal_cells(grid, n: int = 64) -> np.ndarray:
    """Cell means of :func:`wall_function` (n × n midpoint rule per cell)."""
    rows, cols = grid
    sub = (np.arange(n) + 0.5) / n
    s = (np.arange(cols)[:, None] + sub).ravel()
    t = (np.arange(rows)[:, None] + sub).ravel()
    tt, ss = np.meshgrid(t, s, indexing="ij")
    return wall_function(ss, tt).reshape(rows, n, cols, n, 3).mean(axis=(1, 3))


def photograph(corners, grid, size, sub: int = 8) -> np.ndarray:
    """The photo a camera takes of the wall: each pixel the mean over its footprint.

    Pixel (i, j) covers [j, j+1) × [i, i+1); its sub × sub points are mapped to
    the wall by H⁻¹ and :func:`wall_function` is evaluated there (the wall
    continues outside the rectangle).
    """
    h, w = size
    hinv = np.linalg.inv(homography(corners, grid))
    off = (np.arange(sub) + 0.5) / sub
    v = (np.arange(h)[:, None] + off).ravel()
    u = (np.arange(w)[:, None] + off).ravel()
    vv, uu = np.meshgrid(v, u, indexing="ij")
    q = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ hinv.T
    vals = wall_function(q[..., 0] / q[..., 2], q[..., 1] / q[..., 2])
    return vals.reshape(h, sub, w, sub, 3).mean(axis=(1, 3))


def test_homography_sends_the_grid_corners_to_the_given_corners() -> None:
    hmat = homography(OBLIQUE, GRID)
    rows, cols = GRID
    for (s, t), (u, v) in zip([(0, 0), (cols, 0), (cols, rows), (0, rows)], OBLIQUE, strict=True):
        q = hmat @ [s, t, 1.0]
        assert q[:2] / q[2] == pytest.approx((u, v), abs=1e-9)


def test_axis_aligned_corners_agree_with_the_crop() -> None:
    img = np.random.default_rng(0).random((50, 60, 3))
    crop = (10.0, 6.0, 50.0, 38.0)  # 2 pixels per cell
    corners = ((10.0, 6.0), (50.0, 6.0), (50.0, 38.0), (10.0, 38.0))
    a = resample(img, Region(crop=crop), GRID)
    b = resample(img, Region(corners=corners), GRID, samples=4)
    expected = img[6:38, 10:50].reshape(16, 2, 20, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(a, expected, rtol=1e-12)
    np.testing.assert_allclose(b, expected, rtol=1e-12)


def test_oblique_view_is_rectified_to_the_ideal_cell_means() -> None:
    """A photo taken at an angle (known homography) rectifies to the wall's cell means."""
    ideal = ideal_cells(GRID)
    photo = photograph(OBLIQUE, GRID, (210, 270))
    rect = resample(photo, Region(corners=OBLIQUE), GRID)
    err = np.abs(rect - ideal).max() / np.abs(ideal).max()
    assert err < 1e-3, err
    # point sampling at the cell centres would be worse than integrating
    centres = wall_function(*np.meshgrid(np.arange(20) + 0.5, np.arange(16) + 0.5))
    assert np.abs(centres - ideal).max() / np.abs(ideal).max() > 2 * err


@pytest.mark.parametrize(
    "corners, words",
    [
        (((0, 0), (10, 0), (2, 2), (0, 10)), "convex"),
        (((0, 0), (10, 10), (10, 0), (0, 10)), "convex"),
        (((0, 0), (0, 10), (10, 10), (10, 0)), "counter-clockwise"),
        (((0, 0), (5, 0), (10, 0), (0, 10)), "line"),
        (((0, 0), (0, 0), (10, 10), (0, 10)), "line"),
    ],
)
def test_bad_quadrilaterals_are_named(corners, words: str) -> None:
    problem = quadrilateral_problem(corners)
    assert problem and words in problem


def test_camera_table_parses_and_round_trips() -> None:
    text = SMALL_TOML + '\n[camera]\ncorners = [[1, 2], [30, 3], [29, 25], [2, 24]]\ncfa = "bggr"\n'
    s = load_setup_text(text)
    assert s.camera.corners == ((1, 2), (30, 3), (29, 25), (2, 24))
    assert s.camera.cfa == "BGGR" and s.camera.crop is None
    assert s.to_dict()["camera"]["corners"][2] == [29, 25]
    plain = load_setup_text(SMALL_TOML)
    assert plain.camera == Camera()


@pytest.mark.parametrize(
    "table, words",
    [
        ("corners = [[0, 0], [10, 10], [10, 0], [0, 10]]", ["corners", "convex"]),
        ("corners = [[0, 0], [10, 0]]", ["corners", "four"]),
        ("crop = [10, 0, 5, 8]", ["crop", "u0 < u1"]),
        ("crop = [-1, 0, 5, 8]", ["crop", "negative"]),
        ("crop = [0, 0, 5, 8]\ncorners = [[0, 0], [9, 0], [9, 9], [0, 9]]", ["either"]),
        ('cfa = "RGBG"', ["cfa", "RGGB"]),
        ("burst_tolerance = 0", ["burst_tolerance", "positive"]),
        ("lens = 1", ["unknown key 'lens'"]),
    ],
)
def test_bad_camera_table_is_one_line(table: str, words: list[str]) -> None:
    with pytest.raises(SetupError) as info:
        load_setup_text(SMALL_TOML + "\n[camera]\n" + table + "\n", origin="s.toml")
    msg = str(info.value)
    assert "\n" not in msg and "[camera]" in msg
    for w in words:
        assert w in msg, msg


def test_non_convex_corners_exit_2_on_the_command_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL_TOML + "\n[camera]\ncorners = [[0, 0], [10, 10], [10, 0], [0, 10]]\n")
    np.save(tmp_path / "cap.npy", np.ones((16, 20, 3)))
    proc = run_cli("localize", str(tmp_path / "cap.npy"), "--setup", str(bad), "--json", "o.json")
    assert_one_line_error(proc, "bad.toml", "corners", "convex")


def test_corners_outside_the_image_name_the_file(tmp_path: Path) -> None:
    from periscope.engine.capture.ingest import load_capture
    from periscope.engine.errors import InputError

    np.save(tmp_path / "cap.npy", np.ones((40, 50, 3)))
    setup = dataclasses.replace(
        small_setup(wall=GRID), camera=Camera(corners=((0, 0), (60, 0), (50, 40), (0, 40)))
    )
    with pytest.raises(InputError, match="cap.npy: .*outside the 50x40 image"):
        load_capture(tmp_path / "cap.npy", setup)
