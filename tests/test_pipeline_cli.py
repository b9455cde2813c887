"""The job commands: ``periscope localize``, ``reconstruct`` and ``run`` — bad input and outputs.

Bad input must give exit status 2 and one line on standard error, never a
traceback. The matrix of bad inputs × commands runs in-process through
:func:`periscope.cli.main` (the same code path as the console script, and
fast); a few cases run as real processes to check what a user sees.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION, assert_one_line_error, bare_wall, run_cli
from periscope.engine.model.setup import load_setup
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, oversampled_shape, simulate_capture
from PIL import Image

from periscope import __version__
from periscope.cli import main

COMMANDS = ("localize", "reconstruct", "run")
WALL = (16, 20)  # SMALL_TOML's wall grid
SCENE = (6, 7)  # and scene grid


def out_args(command: str, tmp: Path) -> list[str]:
    return ["--json", str(tmp / "o.json")] if command == "localize" else ["--out", str(tmp / "o")]


def write_setup(folder: Path, text: str = SMALL_TOML, name: str = "small.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A small setup and a good simulated capture of it."""
    folder = tmp_path_factory.mktemp("job")
    setup_path = write_setup(folder)
    setup = load_setup(setup_path)
    truth = builtin_scene("letters", oversampled_shape(setup))
    y = simulate_capture(
        setup, truth, TRUE_POSITION, model=CaptureModel(photons=1e6, ambient=0.2), seed=0
    )
    np.save(folder / "capture.npy", y)
    return folder


# ---------------------------------------------------------------- bad input


class _Tripwire:
    """Unpickling this creates the folder ``self.marker``: proof that a pickle was loaded."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


def _pickled(path: Path) -> None:
    """A pickled object array of the right shape whose loading would leave a trace."""
    arr = np.empty(WALL + (3,), dtype=object)
    arr[...] = 1.0
    arr[0, 0, 0] = _Tripwire(path.with_suffix(".unpickled"))
    np.save(path, arr, allow_pickle=True)


def _one_nan() -> np.ndarray:
    a = np.ones(WALL + (3,), dtype=np.float32)
    a[3, 4, 1] = np.nan
    return a


BAD_CAPTURES = {
    # id: (writer, words the message must contain)
    "two-dimensional": (lambda p: np.save(p, np.ones(WALL)), ["shape"]),
    "four-channels": (lambda p: np.save(p, np.ones(WALL + (4,))), ["shape"]),
    "smaller-than-wall": (lambda p: np.save(p, np.ones((8, 10, 3))), ["smaller"]),
    "nan": (lambda p: np.save(p, _one_nan()), ["nan"]),
    "infinite": (lambda p: np.save(p, np.full(WALL + (3,), np.inf)), ["infinite"]),
    "all-zero": (lambda p: np.save(p, np.zeros(WALL + (3,), dtype=np.float32)), ["zero"]),
    "pickled": (_pickled, ["object"]),
    "not-an-npy": (lambda p: p.write_bytes(b"this is not a numpy file at all"), ["capture.npy"]),
}


def _in_process(capsys, *argv: str) -> tuple[int, str]:
    status = main(list(argv))
    err = capsys.readouterr().err
    # the progress bar, if one started, is erased with carriage returns: keep the last line
    return status, err.split("\r")[-1].strip()


def _check_one_line(status: int, err: str, words: list[str]) -> None:
    assert status == 2, err
    assert err.startswith("periscope ") and "error" in err, err
    assert "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w.lower() in err.lower(), f"{w!r} not in {err!r}"


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", sorted(BAD_CAPTURES))
def test_bad_capture_is_one_line_and_status_2(
    tmp_path: Path, workdir: Path, capsys, command: str, case: str
) -> None:
    writer, words = BAD_CAPTURES[case]
    path = tmp_path / "capture.npy"
    writer(path)
    status, err = _in_process(
        capsys,
        command,
        str(path),
        "--setup",
        str(workdir / "small.toml"),
        *out_args(command, tmp_path),
    )
    _check_one_line(status, err, words)
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.json").exists()
    assert not path.with_suffix(".unpickled").exists(), "the capture's pickle was loaded"


@pytest.mark.parametrize("command", COMMANDS)
def test_missing_capture_file(tmp_path: Path, workdir: Path, capsys, command: str) -> None:
    status, err = _in_process(
        capsys,
        command,
        str(tmp_path / "nope.npy"),
        "--setup",
        str(workdir / "small.toml"),
        *out_args(command, tmp_path),
    )
    _check_one_line(status, err, ["nope.npy", "no such file"])


@pytest.mark.parametrize("command", COMMANDS)
def test_search_box_beyond_the_wall(tmp_path: Path, workdir: Path, capsys, command: str) -> None:
    """[search] y reaching past the wall (y = 1.03 m) is refused when the setup loads."""
    bad = write_setup(tmp_path, SMALL_TOML.replace("y = [0.1, 0.6]", "y = [0.1, 1.2]"))
    status, err = _in_process(
        capsys,
        command,
        str(workdir / "capture.npy"),
        "--setup",
        str(bad),
        *out_args(command, tmp_path),
    )
    _check_one_line(status, err, ["search", "y"])


@pytest.mark.parametrize("command", ["localize", "run"])
def test_search_box_where_the_occluder_never_fits(
    tmp_path: Path, workdir: Path, capsys, command: str
) -> None:
    """Inside (0, D) but a 10 cm deep box at y ≥ 0.95 m always pokes through the wall."""
    plate = 'shape = "plate"\nsize = [0.077, 0.075]\nstand_width = 0.007\n'
    plate += "position = [0.470, 0.570, 0.204]"
    text = SMALL_TOML.replace(plate, 'shape = "box"\nsize = [0.05, 0.10, 0.05]')
    text = text.replace("y = [0.1, 0.6]", "y = [0.95, 1.0]")
    assert 'shape = "box"' in text
    bad = write_setup(tmp_path, text)
    status, err = _in_process(
        capsys,
        command,
        str(workdir / "capture.npy"),
        "--setup",
        str(bad),
        *out_args(command, tmp_path),
    )
    _check_one_line(status, err, ["search"])


def test_bad_lambda_and_occluder_options(tmp_path: Path, workdir: Path, capsys) -> None:
    common = [str(workdir / "capture.npy"), "--setup", str(workdir / "small.toml")]
    status, err = _in_process(
        capsys, "reconstruct", *common, "--lambda", "-1", *out_args("r", tmp_path)
    )
    _check_one_line(status, err, ["lambda"])
    status, err = _in_process(
        capsys, "reconstruct", *common, "--occluder", "0.4,0.5", *out_args("r", tmp_path)
    )
    _check_one_line(status, err, ["--occluder"])
    status, err = _in_process(
        capsys, "reconstruct", *common, "--occluder", "0.4,1.5,0.2", *out_args("r", tmp_path)
    )
    _check_one_line(status, err, ["outside"])


@pytest.mark.parametrize(
    "command, case",
    [("localize", "nan"), ("reconstruct", "pickled"), ("run", "all-zero"), ("run", "missing")],
)
def test_bad_input_in_a_real_process(
    tmp_path: Path, workdir: Path, command: str, case: str
) -> None:
    path = tmp_path / "capture.npy"
    if case != "missing":
        BAD_CAPTURES[case][0](path)
    proc = run_cli(
        command, str(path), "--setup", str(workdir / "small.toml"), *out_args(command, tmp_path)
    )
    assert_one_line_error(proc, "capture.npy")


# ------------------------------------------------------------------ outputs


@pytest.fixture(scope="module")
def run_output(workdir: Path) -> Path:
    """``periscope run`` on the small setup, as a user runs it."""
    out = workdir / "run"
    proc = run_cli(
        "run",
        str(workdir / "capture.npy"),
        "--setup",
        str(workdir / "small.toml"),
        "--out",
        str(out),
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "occluder at" in proc.stdout
    (workdir / "run.stderr").write_text(proc.stderr)
    return out


def test_run_writes_result_json(run_output: Path) -> None:
    result = json.loads((run_output / "result.json").read_text())
    for key in (
        "occluder_position",
        "occluder_position_per_channel",
        "lambda",
        "timings",
        "version",
        "setup",
    ):
        assert key in result, key
    pos = result["occluder_position"]
    assert len(pos) == 3 and all(isinstance(v, float) for v in pos)
    per_channel = result["occluder_position_per_channel"]
    assert len(per_channel) == 3 and all(len(p) == 3 for p in per_channel)
    lam = result["lambda"]
    assert len(lam) == 3 and all(v > 0 for v in lam)
    assert result["version"] == __version__
    timings = result["timings"]
    assert {"localize", "reconstruct", "total"} <= set(timings)
    assert all(v >= 0 for v in timings.values())
    assert timings["total"] >= timings["localize"]
    assert result["setup"]["wall"]["shape"] == list(WALL)
    assert result["setup"]["scene"]["shape"] == list(SCENE)
    # the estimate lies in the search box of the setup
    box = [result["setup"]["search"][k] for k in "xyz"]
    assert all(lo <= v <= hi for v, (lo, hi) in zip(pos, box, strict=True))
    # its uncertainty, within the scene patch's shadow: trusted, and no warning
    u = result["uncertainty"]
    assert u["method"] == "evidence-curvature" and u["trusted"] is True, u["reason"]
    assert np.array(u["covariance_m2"]).shape == (3, 3)
    assert all(0 < s < h for s, h in zip(u["sigma_cm"], u["shadow_scale_cm"], strict=True))
    assert u["warning"] is None and result["warnings"] == []
    assert "warning" not in (run_output.parent / "run.stderr").read_text()


def test_run_warns_when_the_position_is_not_trusted(tmp_path: Path, workdir: Path, capsys) -> None:
    """A bare wall (photon noise, no shadow): the job still succeeds (status 0), and
    one line on stderr, result.json and the report say not to trust the position."""
    np.save(tmp_path / "bare.npy", bare_wall(WALL))
    out = tmp_path / "o"
    status, err = _in_process(
        capsys,
        "run",
        str(tmp_path / "bare.npy"),
        "--setup",
        str(workdir / "small.toml"),
        "--out",
        str(out),
    )
    assert status == 0, err
    lines = [line for line in err.splitlines() if "warning" in line]
    assert len(lines) == 1, err
    assert lines[0].startswith("periscope run: warning: the occluder position is not trusted")
    result = json.loads((out / "result.json").read_text())
    assert result["uncertainty"]["trusted"] is False
    assert result["warnings"] == [result["uncertainty"]["warning"]]
    assert lines[0].endswith(result["uncertainty"]["warning"])
    assert (out / "report.png").stat().st_size > 0


def test_run_writes_scene_npy(run_output: Path) -> None:
    scene = np.load(run_output / "scene.npy", allow_pickle=False)
    assert scene.dtype == np.float32
    assert scene.shape == (*SCENE, 3)
    assert np.all(np.isfinite(scene)) and scene.min() >= 0.0 and scene.max() > 0.0


@pytest.mark.parametrize("name", ["scene.png", "report.png"])
def test_run_writes_valid_pngs(run_output: Path, name: str) -> None:
    path = run_output / name
    with Image.open(path) as img:
        assert img.format == "PNG"
        img.verify()
    with Image.open(path) as img:
        img.load()
        if name == "scene.png":
            assert img.size == (SCENE[1], SCENE[0]) and img.mode == "RGB"
        else:
            assert img.size[0] > 400 and img.size[1] > 100


def _reconstruct(capsys, workdir: Path, out: Path, *extra: str, setup: Path | None = None):
    status, err = _in_process(
        capsys,
        "reconstruct",
        str(workdir / "capture.npy"),
        "--setup",
        str(setup or workdir / "small.toml"),
        "--out",
        str(out),
        *extra,
    )
    assert status == 0, err
    return json.loads((out / "result.json").read_text()), np.load(out / "scene.npy")


def test_reconstruct_uses_the_given_occluder_position(
    tmp_path: Path, workdir: Path, capsys
) -> None:
    given = (0.455, 0.555, 0.214)
    result, scene = _reconstruct(
        capsys, workdir, tmp_path / "a", "--occluder", ",".join(map(str, given))
    )
    assert result["occluder_position"] == pytest.approx(given)
    assert result["occluder_localized"] is False
    assert result["occluder_position_per_channel"] is None
    assert "localize" not in result["timings"]
    # a given position has no uncertainty, and no warning
    assert result["uncertainty"]["method"] == "none" and result["uncertainty"]["trusted"] is None
    assert result["uncertainty"]["sigma_cm"] is None and result["warnings"] == []
    # the same as a setup whose own position is the given one, not as the setup's position
    moved = write_setup(
        tmp_path,
        SMALL_TOML.replace(
            "position = [0.470, 0.570, 0.204]", f"position = [{given[0]}, {given[1]}, {given[2]}]"
        ),
        "moved.toml",
    )
    same, scene_same = _reconstruct(capsys, workdir, tmp_path / "b", setup=moved)
    assert same["occluder_position"] == pytest.approx(given)
    np.testing.assert_array_equal(scene, scene_same)
    default, scene_default = _reconstruct(capsys, workdir, tmp_path / "c")
    assert default["occluder_position"] == pytest.approx(TRUE_POSITION)
    assert np.abs(scene - scene_default).max() > 0.05 * scene_default.max()


def test_reconstruct_honours_lambda(tmp_path: Path, workdir: Path, capsys) -> None:
    result, scene = _reconstruct(capsys, workdir, tmp_path / "a", "--lambda", "0.003")
    assert result["lambda"] == [0.003, 0.003, 0.003]
    assert [ch["lambda"] for ch in result["reconstruction"]["channels"]] == [0.003] * 3
    auto, scene_auto = _reconstruct(capsys, workdir, tmp_path / "b")
    assert auto["lambda"] != [0.003] * 3
    assert not np.array_equal(scene, scene_auto)


def test_reconstruct_prints_and_records_a_fitted_falloff(
    tmp_path: Path, workdir: Path, capsys
) -> None:
    fitted = write_setup(
        tmp_path,
        SMALL_TOML.replace("[emitter]", '[emitter]\nfit_falloff = ["vertical"]'),
        "fit.toml",
    )
    argv = ["reconstruct", str(workdir / "capture.npy"), "--setup", str(fitted)]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    result = json.loads((tmp_path / "a" / "result.json").read_text())
    entry = result["reconstruction"]["calibration"]["falloff_vertical"]
    assert entry["fitted"] is True and entry["nominal"] == 20.0
    assert len(entry["exponents"]) == len(entry["heldout_chi2"]) >= 7
    assert f"falloff vertical exponent fitted {entry['exponent']:.2f}" in out
    assert result["reconstruction"]["calibration"]["falloff_horizontal"]["fitted"] is False
    assert "calibrate" in result["timings"]
    plain, _ = _reconstruct(capsys, workdir, tmp_path / "b")
    assert plain["reconstruction"]["calibration"] is None
    assert "fitted" not in capsys.readouterr().out
