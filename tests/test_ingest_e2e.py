"""End to end: a simulated scene photographed obliquely as a noisy DNG burst.

The small setup's wall is simulated on a 4× finer grid (no inverse crime:
the simulator's finer scene sampling too), the "ideal array" is its block
average on the setup's wall grid. A camera then photographs the wall at an
angle: the four corners of the wall rectangle land on a skewed quadrilateral
of a 540 × 420 sensor, each colour pixel (one 2 × 2 GRBG tile) records the
mean of the wall over its footprint (the wall continues beyond the
rectangle), with a black level of 512, Poisson noise at up to ~9000 data
numbers and 2 DN read noise, at three exposure times; a fourth frame was
taken with the room lights brighter. ``periscope run`` on the four DNGs
(``[camera] corners``) must reject the fourth frame, rectify the others and
find the same occluder as ``periscope run`` on the ideal array, within 5 mm.

The search box is narrowed to ± 4 cm around the true position: on these
tiny grids (6 × 7 scene patches of 6 cm) the search's landscape has minima a
patch apart, and over the full box a 0.1 % change in the data moved both
runs' estimates by several centimetres (the ideal array's own estimate was
26 cm from the truth), which would test the search, not the ingestion.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION
from periscope.engine.capture.rectify import homography
from periscope.engine.model.setup import load_setup_text
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, simulate_capture
from rawfiles import mosaic_from_planes, write_dng

from periscope.cli import main

TOML = (
    SMALL_TOML.replace("x = [0.1, 0.6]", "x = [0.43, 0.51]")
    .replace("y = [0.1, 0.6]", "y = [0.53, 0.61]")
    .replace("z = [0.0, 0.3]", "z = [0.17, 0.24]")
)
CORNERS = [[80.0, 60.0], [472.0, 104.0], [452.0, 372.0], [100.0, 344.0]]
SENSOR = (420, 540)  # rows, cols of sensor pixels
FINE = 4  # simulation grid per wall cell axis


def photograph(fine: np.ndarray, grid: tuple[int, int], sub: int = 6) -> np.ndarray:
    """Colour planes (rows/2, cols/2, 3) of the oblique photo of the fine wall image."""
    rows, cols = grid
    hinv = np.linalg.inv(homography(CORNERS, grid))
    ph, pw = SENSOR[0] // 2, SENSOR[1] // 2
    off = 2.0 * (np.arange(sub) + 0.5) / sub  # a colour pixel is 2 sensor pixels wide
    v = (2 * np.arange(ph)[:, None] + off).ravel()
    u = (2 * np.arange(pw)[:, None] + off).ravel()
    vv, uu = np.meshgrid(v, u, indexing="ij")
    q = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ hinv.T
    s, t = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    fi = np.clip((t * FINE).astype(int), 0, rows * FINE - 1)
    fj = np.clip((s * FINE).astype(int), 0, cols * FINE - 1)
    return fine[fi, fj].reshape(ph, sub, pw, sub, 3).mean(axis=(1, 3))


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("e2e")
    setup = load_setup_text(TOML)
    rows, cols = setup.wall.shape
    truth = builtin_scene("letters", setup.scene.shape)
    fine = simulate_capture(
        setup.with_wall_shape((rows * FINE, cols * FINE)),
        truth,
        TRUE_POSITION,
        model=CaptureModel(photons=np.inf, ambient=0.2),
    ).astype(np.float64)
    np.save(folder / "ideal.npy", fine.reshape(rows, FINE, cols, FINE, 3).mean(axis=(1, 3)))
    (folder / "plain.toml").write_text(TOML)
    (folder / "oblique.toml").write_text(TOML + f"\n[camera]\ncorners = {CORNERS}\n")
    planes = photograph(fine, (rows, cols))
    rate = 9000.0 / planes.max() / 0.3  # data numbers per second at the brightest pixel
    rng = np.random.default_rng(1)
    for i, (exposure, lights) in enumerate([(0.1, 1.0), (0.2, 1.0), (0.3, 1.0), (0.2, 1.5)]):
        signal = mosaic_from_planes(planes * rate * exposure * lights, "GRBG")
        dn = 512 + rng.poisson(signal) + rng.normal(0.0, 2.0, signal.shape)
        mosaic = np.clip(np.round(dn), 0, 16383).astype(np.uint16)
        write_dng(folder / f"frame{i}.dng", mosaic, cfa="GRBG", black=(512,) * 4, exposure=exposure)
    return folder


def _run(capsys, *argv: str) -> dict:
    status = main(["run", *argv])
    err = capsys.readouterr().err
    assert status == 0, err
    return json.loads((Path(argv[argv.index("--out") + 1]) / "result.json").read_text())


def test_dng_burst_gives_the_ideal_arrays_occluder(capture: Path, capsys) -> None:
    ideal = _run(
        capsys,
        str(capture / "ideal.npy"),
        "--setup",
        str(capture / "plain.toml"),
        "--out",
        str(capture / "ideal"),
    )
    frames = sorted(str(p) for p in capture.glob("frame*.dng"))
    raw = _run(
        capsys, *frames, "--setup", str(capture / "oblique.toml"), "--out", str(capture / "raw")
    )
    diff = np.subtract(raw["occluder_position"], ideal["occluder_position"])
    assert 1000 * np.linalg.norm(diff) < 5.0, (raw["occluder_position"], ideal["occluder_position"])
    cap = raw["capture"]
    assert cap["frames_used"] == 3 and cap["frames_rejected"] == ["frame3.dng"]
    assert cap["camera"]["make"] == "Periscope" and cap["cfa"] == "GRBG"
    assert cap["region"] == {"kind": "corners", "corners": CORNERS}
    assert cap["black_level"]["R"] == 512 and cap["exposure_s"][0] == pytest.approx(0.1)
    assert cap["saturated_fraction"] == {"R": 0.0, "G": 0.0, "B": 0.0}
    assert raw["measurement"]["sources"] == [Path(f).name for f in frames]


def test_rectified_burst_matches_the_ideal_array(capture: Path) -> None:
    from periscope.engine.capture.ingest import load_capture
    from periscope.engine.model.setup import load_setup

    ideal = np.load(capture / "ideal.npy")
    m = load_capture(sorted(capture.glob("frame*.dng")), load_setup(capture / "oblique.toml"))
    gain = float((m.data * ideal).sum() / (m.data**2).sum())
    err = np.abs(gain * m.data - ideal).max() / ideal.max()
    assert err < 5e-3, err
