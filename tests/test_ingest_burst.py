"""Bursts: exposure normalization, rejection of outlying frames, one camera only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import small_setup
from periscope.engine.capture.burst import combine_frames
from periscope.engine.capture.decoders import Frame
from periscope.engine.capture.ingest import load_capture
from periscope.engine.errors import InputError
from rawfiles import mosaic_from_planes, write_dng

WALL = (16, 20)
BLACK = 256


def planes(seed: int = 0) -> np.ndarray:
    """A linear scene on the colour planes (32 × 40 × 3), data numbers per second."""
    rng = np.random.default_rng(seed)
    return rng.uniform(2000, 20000, size=(32, 40, 3))


def frame_file(path: Path, rate: np.ndarray, exposure: float, **kw) -> Path:
    """Exactly rate × exposure above black at every site (rounded to integers)."""
    sig = np.round(mosaic_from_planes(rate * exposure, "RGGB"))
    return write_dng(
        path, (sig + BLACK).astype(np.uint16), black=(BLACK,) * 4, exposure=exposure, **kw
    )


def test_frames_are_normalized_by_exposure_and_averaged(tmp_path: Path) -> None:
    rate = planes()
    exposures = [0.125, 0.25, 0.5]  # exact in binary
    files = [frame_file(tmp_path / f"f{i}.dng", rate, t) for i, t in enumerate(exposures)]
    m = load_capture(files, small_setup(wall=WALL))
    expected = np.mean(
        [np.round(rate * t).reshape(16, 2, 20, 2, 3).mean(axis=(1, 3)) / t for t in exposures],
        axis=0,
    )
    np.testing.assert_allclose(m.data, expected, rtol=1e-12)
    meta = m.metadata
    assert meta["frames_used"] == 3 and meta["frames_rejected"] == []
    assert meta["exposure_normalized"] is True
    assert [f["exposure_s"] for f in meta["frames"]] == exposures
    assert m.sources == ["f0.dng", "f1.dng", "f2.dng"]


def test_a_frame_off_the_median_is_rejected_and_reported(tmp_path: Path) -> None:
    rate = planes(1)
    files = [frame_file(tmp_path / f"f{i}.dng", rate, 0.25) for i in range(3)]
    files.append(frame_file(tmp_path / "lights-on.dng", rate * 1.3, 0.25))
    m = load_capture(files, small_setup(wall=WALL))
    assert m.metadata["frames_used"] == 3
    assert m.metadata["frames_rejected"] == ["lights-on.dng"]
    bad = m.metadata["frames"][3]
    assert bad["used"] is False and bad["deviation_from_median"] == pytest.approx(0.3, rel=0.05)
    alone = load_capture(files[0], small_setup(wall=WALL))
    np.testing.assert_allclose(m.data, alone.data, rtol=1e-12)


def test_a_burst_from_two_cameras_is_refused(tmp_path: Path) -> None:
    rate = planes(2)
    a = frame_file(tmp_path / "a.dng", rate, 0.25)
    b = frame_file(tmp_path / "b.dng", rate, 0.25, model="Other Camera")
    with pytest.raises(InputError, match="b.dng: a burst must come from one camera: model"):
        load_capture([a, b], small_setup(wall=WALL))


def test_a_burst_mixing_formats_is_refused(tmp_path: Path) -> None:
    a = frame_file(tmp_path / "a.dng", planes(), 0.25)
    np.save(tmp_path / "b.npy", np.ones((16, 20, 3)))
    with pytest.raises(InputError, match="one format"):
        load_capture([a, tmp_path / "b.npy"], small_setup(wall=WALL))


def _frame(name: str, value: float, exposure: float | None) -> Frame:
    return Frame(name, np.full((2, 2, 3), value), exposure, None, {"format": "npy"})


def test_tolerance_and_unknown_exposures() -> None:
    frames = [_frame("a", 1.0, None), _frame("b", 1.04, None), _frame("c", 1.2, None)]
    data, report = combine_frames(frames, tolerance=0.05)
    assert report["frames_rejected"] == ["c"] and report["exposure_normalized"] is False
    assert data.mean() == pytest.approx(1.02)
    _, loose = combine_frames(frames, tolerance=0.3)
    assert loose["frames_used"] == 3
    with pytest.raises(InputError, match="b: no exposure time"):
        combine_frames([_frame("a", 1.0, 0.1), _frame("b", 1.0, None)], tolerance=0.1)
    with pytest.raises(InputError, match="every frame"):
        combine_frames([_frame("a", 1.0, None), _frame("b", 2.0, None)], tolerance=0.1)
