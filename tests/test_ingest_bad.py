"""Bad captures: each a one-line error naming the file and the problem, exit status 2.

The decoder runs in a spawned child with a time, memory and size budget, so
a crafted file can neither crash nor hang the caller; these tests check the
messages through the command line (in process, and a few as real processes)
and the isolation itself with decoders that hang, abort or over-allocate.
"""

from __future__ import annotations

import multiprocessing
import time
import zlib
from pathlib import Path

import misbehave
import numpy as np
import pytest
import tifffile
from conftest import SMALL_TOML, assert_one_line_error, run_cli
from periscope.engine.capture.isolate import DecodeLimits, run_isolated
from periscope.engine.errors import InputError
from pngfiles import write_png, write_png_bomb
from rawfiles import write_dng

from periscope.cli import main


def good_dng(path: Path, **kw) -> Path:
    mosaic = np.random.default_rng(0).integers(100, 9000, size=(64, 80), dtype=np.uint16)
    return write_dng(path, mosaic, **kw)


def truncated(folder: Path) -> list[Path]:
    data = good_dng(folder / "full.dng").read_bytes()
    (folder / "cut.dng").write_bytes(data[: len(data) // 2])
    return [folder / "cut.dng"]


def random_bytes(folder: Path) -> list[Path]:
    path = folder / "noise.dng"
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    return [path]


def empty(folder: Path) -> list[Path]:
    (folder / "empty.dng").write_bytes(b"")
    return [folder / "empty.dng"]


def huge_header(folder: Path) -> list[Path]:
    """A valid DNG whose width and height (and tile size) are patched to 65535."""
    path = good_dng(folder / "huge.dng")
    data = bytearray(path.read_bytes())
    with tifffile.TiffFile(path) as tif:
        tags = tif.pages.first.tags
        entries = [(tags[code].offset, tags[code].dtype) for code in (256, 257, 322, 323)]
    for offset, dtype in entries:
        size = 4 if int(dtype) == 4 else 2
        data[offset + 8 : offset + 8 + size] = (65535).to_bytes(size, "little")
    path.write_bytes(bytes(data))
    return [path]


def tiff_bomb(folder: Path) -> list[Path]:
    """20000 × 20000 × 3 16-bit pixels (2.4 GB) in deflate tiles of zeros: a few MB."""
    tile = zlib.compress(bytes(512 * 512 * 3 * 2), 9)
    n = (-(-20000 // 512)) ** 2
    tifffile.imwrite(
        folder / "bomb.tif",
        data=(tile for _ in range(n)),
        shape=(20000, 20000, 3),
        dtype=np.uint16,
        tile=(512, 512),
        compression="zlib",
        photometric="rgb",
    )
    return [folder / "bomb.tif"]


def png_bomb(folder: Path) -> list[Path]:
    """A 16-bit RGB PNG whose header claims 60000 × 60000 (21.6 GB decoded) in a few kB."""
    return [write_png_bomb(folder / "bomb.png", 60000, 60000)]


def png_over_memory(folder: Path) -> list[Path]:
    """Within the pixel cap (196 MP) but 1.18 GB decoded: over a quarter of the 4 GiB limit."""
    return [write_png_bomb(folder / "wide.png", 14000, 14000)]


def truncated_png(folder: Path) -> list[Path]:
    img = np.random.default_rng(2).integers(0, 65535, size=(64, 80, 3), dtype=np.uint16)
    data = write_png(folder / "full.png", img).read_bytes()
    (folder / "cut.png").write_bytes(data[: len(data) // 2])
    return [folder / "cut.png"]


def npy_huge_shape(folder: Path) -> list[Path]:
    path = folder / "huge.npy"
    with path.open("wb") as fh:
        header = {"descr": "<f8", "fortran_order": False, "shape": (100000, 100000, 3)}
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\0" * 64)
    return [path]


def npy_pickle(folder: Path) -> list[Path]:
    arr = np.empty((16, 20, 3), dtype=object)
    arr[...] = 1.0
    np.save(folder / "pickled.npy", arr, allow_pickle=True)
    return [folder / "pickled.npy"]


def corrupt_mat(folder: Path) -> list[Path]:
    import scipy.io

    scipy.io.savemat(folder / "ok.mat", {"image": np.ones((64, 80)), "shutter_speed": 0.2})
    data = (folder / "ok.mat").read_bytes()
    (folder / "broken.mat").write_bytes(data[:200] + bytes(len(data) - 200))
    return [folder / "broken.mat"]


def two_cameras(folder: Path) -> list[Path]:
    return [good_dng(folder / "a.dng"), good_dng(folder / "b.dng", model="Another Camera")]


BAD = {
    # id: (maker, file named in the message, words of the problem)
    "truncated-raw": (truncated, "cut.dng", ["truncated"]),
    "random-bytes-dng": (random_bytes, "noise.dng", ["not a raw file"]),
    "empty-file": (empty, "empty.dng", ["empty"]),
    "header-65535": (huge_header, "huge.dng", ["65535x65535", "limit"]),
    "tiff-bomb": (tiff_bomb, "bomb.tif", ["20000x20000", "limit"]),
    "png-bomb": (png_bomb, "bomb.png", ["60000x60000", "limit"]),
    "png-over-memory": (png_over_memory, "wide.png", ["14000x14000", "too large"]),
    "truncated-png": (truncated_png, "cut.png", ["not a readable png"]),
    "npy-huge-shape": (npy_huge_shape, "huge.npy", ["too large"]),
    "npy-pickle": (npy_pickle, "pickled.npy", ["pickle"]),
    "corrupt-mat": (corrupt_mat, "broken.mat", ["matlab"]),
    "two-cameras": (two_cameras, "b.dng", ["one camera", "model"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_capture_is_one_line_naming_the_file(tmp_path: Path, capsys, case: str) -> None:
    maker, name, words = BAD[case]
    files = maker(tmp_path)
    (tmp_path / "s.toml").write_text(SMALL_TOML)
    t0 = time.monotonic()
    status = main(
        ["run", *map(str, files), "--setup", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip()
    assert time.monotonic() - t0 < 60
    assert status == 2, err
    assert "\n" not in err and "Traceback" not in err, err
    assert err.startswith("periscope run: error: ") and name in err, err
    for w in words:
        assert w.lower() in err.lower(), f"{w!r} not in {err!r}"
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("case", ["truncated-raw", "tiff-bomb", "png-bomb"])
def test_bad_capture_in_a_real_process(tmp_path: Path, case: str) -> None:
    """What a user sees: one line (LibRaw's own complaints are not shown), status 2."""
    maker, name, words = BAD[case]
    files = maker(tmp_path)
    (tmp_path / "s.toml").write_text(SMALL_TOML)
    proc = run_cli(
        "localize",
        *map(str, files),
        "--setup",
        str(tmp_path / "s.toml"),
        "--json",
        str(tmp_path / "o.json"),
        timeout=120,
    )
    assert_one_line_error(proc, name, *words)


def test_a_hanging_decoder_is_killed_after_its_timeout() -> None:
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"slow.dng: decoding timed out after 1 s"):
        run_isolated(misbehave.hang, [None], ["slow.dng"], limits=DecodeLimits(timeout_s=1))
    assert time.monotonic() - t0 < 30
    assert not multiprocessing.active_children()


def test_a_crashing_decoder_is_reported_not_propagated() -> None:
    with pytest.raises(InputError, match=r"bad.nef: the decoder crashed on this file .*SIGABRT"):
        run_isolated(misbehave.crash, [None], ["bad.nef"])
    assert not multiprocessing.active_children()


def test_the_memory_limit_stops_a_runaway_allocation() -> None:
    limits = DecodeLimits(memory_bytes=256 << 20)
    with pytest.raises(InputError, match=r"big.cr2: ran out of memory \(limit 256 MiB\)"):
        run_isolated(misbehave.allocate, [2 << 30], ["big.cr2"], limits=limits)
    # within the limit it works, and results come back in order
    assert run_isolated(misbehave.allocate, [1 << 20], ["ok.cr2"], limits=limits) == [1 << 20]
    assert run_isolated(misbehave.echo, [1, 2, 3], ["a", "b", "c"]) == [1, 2, 3]


def test_the_megapixel_cap_is_checked_before_unpacking(tmp_path: Path) -> None:
    from conftest import small_setup
    from periscope.engine.capture.ingest import load_capture

    path = good_dng(tmp_path / "cap.dng")
    with pytest.raises(InputError, match=r"cap.dng: the header claims 80x64 pixels"):
        load_capture(path, small_setup(), limits=DecodeLimits(max_megapixels=0.001))
