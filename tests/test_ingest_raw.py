"""Camera raw files: real DNGs from synthetic mosaics, read through LibRaw.

Every expected value here is computed from the mosaic the test wrote, site
by site, without the engine's helpers: per-position black levels, the
colour of each tile position from the CFA string, the two greens averaged,
2 × 2 (or other) blocks of colour pixels averaged, division by the exposure.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import rawpy
from conftest import small_setup
from periscope.engine.capture.ingest import load_capture
from periscope.engine.errors import InputError
from periscope.engine.model.grids import Camera
from rawfiles import write_dng

CFAS = ("RGGB", "BGGR", "GRBG", "GBRG")
WALL = (16, 20)
BLACK = (100, 110, 120, 130)  # per tile position: TL, TR, BL, BR
WHITE = 15000
EXPOSURE = 0.25  # exact in binary, so the expected values are exact too


def expected_measurement(
    mosaic: np.ndarray, cfa: str, black=BLACK, block: tuple[int, int] = (2, 2)
) -> np.ndarray:
    """Block averages per colour from the sites, greens averaged, per second."""
    pos = {(0, 0): 0, (0, 1): 1, (1, 0): 2, (1, 1): 3}
    sites = {k: mosaic[r::2, c::2].astype(np.float64) - black[k] for (r, c), k in pos.items()}
    red = sites[cfa.index("R")]
    blue = sites[cfa.index("B")]
    g1, g2 = (sites[k] for k in range(4) if cfa[k] == "G")
    planes = np.stack([red, 0.5 * (g1 + g2), blue], axis=2)
    h, w = planes.shape[0] // block[0], planes.shape[1] // block[1]
    return planes.reshape(h, block[0], w, block[1], 3).mean(axis=(1, 3)) / EXPOSURE


def random_mosaic(shape=(64, 80), seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(200, 14000, size=shape, dtype=np.uint16)


@pytest.mark.parametrize("cfa", CFAS)
def test_dng_round_trip_is_bit_exact(tmp_path: Path, cfa: str) -> None:
    """pidng writes what LibRaw reads back: data, CFA, levels and exposure."""
    mosaic = random_mosaic()
    path = write_dng(tmp_path / "a.dng", mosaic, cfa=cfa, black=BLACK, white=WHITE)
    with rawpy.imread(str(path)) as raw:
        data = raw.raw_image_visible.copy()
        desc = raw.color_desc.decode()
        colours = raw.raw_colors_visible.copy()
        black = list(raw.black_level_per_channel)
        white = raw.white_level
        exposure = raw.other.shutter_speed
    np.testing.assert_array_equal(data, mosaic)
    tile = "".join(desc[k] for k in colours[:2, :2].ravel())
    assert tile == cfa
    np.testing.assert_array_equal(colours, np.tile(colours[:2, :2], (32, 40)))
    assert [black[k] for k in colours[:2, :2].ravel()] == list(BLACK)
    assert white == WHITE and exposure == EXPOSURE


@pytest.mark.parametrize("cfa", CFAS)
def test_every_cfa_phase_gives_the_expected_block_averages(tmp_path: Path, cfa: str) -> None:
    mosaic = random_mosaic(seed=CFAS.index(cfa))
    path = write_dng(tmp_path / f"{cfa}.dng", mosaic, cfa=cfa, black=BLACK, white=WHITE)
    m = load_capture(path, small_setup(wall=WALL))
    expected = expected_measurement(mosaic, cfa)
    assert m.data.shape == (*WALL, 3)
    np.testing.assert_allclose(m.data, expected, rtol=1e-12, atol=0)
    meta = m.metadata
    assert meta["format"] == "raw" and meta["cfa"] == cfa
    assert meta["camera"]["make"] == "Periscope" and meta["camera"]["model"] == "Test Camera"
    assert meta["exposure_s"] == [EXPOSURE] and meta["iso"] == [100.0]
    black = meta["black_level"]
    assert black["R"] == BLACK[cfa.index("R")] and black["B"] == BLACK[cfa.index("B")]
    assert sorted(black["G"]) == sorted(BLACK[k] for k in range(4) if cfa[k] == "G")
    assert meta["white_level"]["R"] == WHITE
    assert meta["saturated_fraction"] == {"R": 0.0, "G": 0.0, "B": 0.0}
    assert meta["warnings"] == [] and meta["frames_used"] == 1
    assert m.sources == [path.name]


@pytest.mark.parametrize("cfa", ["RGGB", "GBRG"])
def test_saturated_sites_are_counted_per_channel(tmp_path: Path, cfa: str) -> None:
    mosaic = random_mosaic(seed=7)
    r_row, r_col = divmod(cfa.index("R"), 2)
    g_row, g_col = divmod(cfa.index("G"), 2)
    mosaic[r_row::2, r_col::2][:4, :10] = WHITE  # 40 of 1280 red sites
    mosaic[g_row::2, g_col::2][10, :2] = WHITE + 5  # two green sites (above white)
    path = write_dng(tmp_path / "s.dng", mosaic, cfa=cfa, black=BLACK, white=WHITE)
    m = load_capture(path, small_setup(wall=WALL))
    sat = m.metadata["saturated_fraction"]
    assert sat["R"] == pytest.approx(40 / 1280)
    assert sat["G"] == pytest.approx(2 / 1280)
    assert sat["B"] == 0.0
    warnings = m.metadata["warnings"]
    assert len(warnings) == 2 and "R" in warnings[0] and "G" in warnings[1]
    # saturated sites keep their (clipped) values in the averages
    np.testing.assert_allclose(m.data, expected_measurement(mosaic, cfa), rtol=1e-12)


def test_crop_takes_exactly_the_blocks_inside_it(tmp_path: Path) -> None:
    mosaic = random_mosaic((96, 120), seed=3)
    path = write_dng(tmp_path / "c.dng", mosaic, cfa="GRBG", black=BLACK)
    setup = small_setup(wall=WALL)
    setup = dataclasses.replace(setup, camera=Camera(crop=(20.0, 16.0, 100.0, 80.0)))
    m = load_capture(path, setup)
    inside = mosaic[16:80, 20:100]
    np.testing.assert_allclose(m.data, expected_measurement(inside, "GRBG"), rtol=1e-12)
    assert m.metadata["region"] == {"kind": "crop", "crop": [20.0, 16.0, 100.0, 80.0]}


def test_larger_blocks_average_more_colour_pixels(tmp_path: Path) -> None:
    """The paper's reduction: 2 × 2 sites → one colour pixel → k × k blocks."""
    mosaic = random_mosaic((16 * 8, 20 * 8), seed=4)
    path = write_dng(tmp_path / "b.dng", mosaic, cfa="BGGR", black=BLACK)
    m = load_capture(path, small_setup(wall=WALL))
    np.testing.assert_allclose(
        m.data, expected_measurement(mosaic, "BGGR", block=(4, 4)), rtol=1e-12
    )


def test_black_level_from_masked_margins_when_metadata_says_zero(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    full = rng.normal(600, 3, size=(72, 90)).round().astype(np.uint16)
    signal = rng.integers(0, 5000, size=(64, 80)).astype(np.uint16)
    full[4:68, 6:86] = 600 + signal
    path = write_dng(tmp_path / "m.dng", full, black=(0, 0, 0, 0), active_area=(4, 6, 68, 86))
    m = load_capture(path, small_setup(wall=WALL))
    black = m.metadata["black_level"]
    assert "masked margins" in black["source"]
    assert black["R"] == pytest.approx(600, abs=1) and black["B"] == pytest.approx(600, abs=1)
    expected = expected_measurement(full[4:68, 6:86], "RGGB", black=(black["R"],) * 4)
    np.testing.assert_allclose(m.data, expected, rtol=1e-3)


def test_white_balance_gains_come_from_the_file(tmp_path: Path) -> None:
    path = write_dng(tmp_path / "w.dng", random_mosaic(), black=BLACK)
    m = load_capture(path, small_setup(wall=WALL))
    assert m.channel_gains == pytest.approx((1.0, 1.0, 1.0))


def test_x_trans_is_an_unsupported_sensor_layout(tmp_path: Path) -> None:
    xtrans = "GGRGGBGGBGGRBRGRBGGGBGGRGGRGGBRBGBRG"
    path = write_dng(tmp_path / "xt.raf.dng", random_mosaic((48, 60)), cfa=xtrans)
    with pytest.raises(InputError, match="unsupported sensor layout") as info:
        load_capture(path, small_setup(wall=WALL))
    assert "xt.raf.dng" in str(info.value) and "\n" not in str(info.value)


def test_region_smaller_than_the_wall_grid_is_refused(tmp_path: Path) -> None:
    path = write_dng(tmp_path / "tiny.dng", random_mosaic((30, 36)))
    with pytest.raises(InputError, match="smaller than the wall grid"):
        load_capture(path, small_setup(wall=WALL))
