"""The service's API against a real ``periscope serve``: jobs, results, limits, bad input.

Results must be those of the command line on the same files: the service
runs the same pipeline (``run_job``) on the same ingestion (``load_capture``).
Captures are a simulated ``.npy`` and a DNG burst of the same setup written
with pidng (``tests/rawfiles.py``), decoded by LibRaw in ingestion's
isolated process, before ``202`` and again in the worker.
"""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import SMALL_TOML, bare_wall, run_cli
from PIL import Image
from rawfiles import write_dng
from service_harness import (  # noqa: F401  (fixtures)
    OCCLUDER,
    SHARED_LIMITS,
    SLOW_JOB,
    JobFiles,
    RawFiles,
    Server,
    job_files,
    raw_files,
    raw_upload,
    shared_server,
    submit_form,
    wait_final,
    wait_idle,
    wait_state,
    write_raw_burst,
)


def _submit(http: httpx.Client, files: JobFiles, **fields: str) -> httpx.Response:
    data, upload = submit_form(files, **fields)
    return http.post("/v1/jobs", data=data, files=upload)


def _same_as_cli(http: httpx.Client, job_id: str, reference: Path) -> None:
    result = http.get(f"/v1/jobs/{job_id}/result").json()
    expected = json.loads((reference / "result.json").read_text())
    np.testing.assert_allclose(
        result["occluder_position"], expected["occluder_position"], atol=1e-9
    )
    np.testing.assert_allclose(result["lambda"], expected["lambda"], rtol=1e-9)
    assert result["setup"] == expected["setup"]
    assert result["measurement"]["sources"] == expected["measurement"]["sources"]
    scene = np.load(io.BytesIO(http.get(f"/v1/jobs/{job_id}/scene.npy").content))
    np.testing.assert_allclose(scene, np.load(reference / "scene.npy"), rtol=1e-5, atol=1e-7)


# ------------------------------------------------------------------- jobs


def test_job_localizes_like_periscope_run(shared_server: Server, job_files: JobFiles) -> None:
    with shared_server.client() as http:
        response = _submit(http, job_files)
        assert response.status_code == 202, response.text
        job = response.json()
        assert response.headers["location"] == f"/v1/jobs/{job['id']}"
        assert job["state"] == "queued" and job["captures"] == ["wall.npy"]
        seen = set()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            body = http.get(f"/v1/jobs/{job['id']}").json()
            seen.add((body["state"], body["progress"]["stage"]))
            if body["state"] in ("succeeded", "failed"):
                break
            time.sleep(0.1)
        assert body["state"] == "succeeded", body
        assert any(stage and stage.startswith("localize") for _, stage in seen), seen
        assert body["progress"]["percent"] == 100.0 and body["attempts"] == 1
        assert body["timings"]["queued"] >= 0 and body["timings"]["running"] > 0
        assert {"localize", "reconstruct", "total"} <= set(body["timings"]["stages"])
        # its uncertainty is within the scene patch's shadow: no warning
        assert body["occluder_trusted"] is True and body["warnings"] == []
        assert len(body["occluder_sigma_cm"]) == 3 and min(body["occluder_sigma_cm"]) > 0
        _same_as_cli(http, job["id"], job_files.run_out)
        for name in ("scene.png", "report.png", "measurement.png"):
            r = http.get(f"/v1/jobs/{job['id']}/{name}")
            assert r.status_code == 200 and r.headers["content-type"] == "image/png"
            Image.open(io.BytesIO(r.content)).verify()


def test_dng_burst_localizes_like_periscope_run(shared_server: Server, raw_files: RawFiles) -> None:
    with shared_server.client() as http:
        r = http.post("/v1/jobs", files=raw_upload(raw_files))
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["captures"] == ["frame0.dng", "frame1.dng", "frame2.dng"]
        # stored under safe names that keep the suffix ingestion goes by
        # (looked at at once: a final job's uploads are deleted)
        inputs = shared_server.data_dir / "jobs" / job["id"] / "inputs"
        stored = sorted(p.name for p in inputs.iterdir())
        assert stored == ["capture-0.dng", "capture-1.dng", "capture-2.dng", "setup.toml"]
        body = wait_final(http, job["id"])
        assert body["state"] == "succeeded", body
        assert "localize" in body["timings"]["stages"]
        _same_as_cli(http, job["id"], raw_files.run_out)
        result = http.get(f"/v1/jobs/{job['id']}/result").json()
    expected = json.loads((raw_files.run_out / "result.json").read_text())
    # ingestion's report, with the client's file names (not the stored ones)
    assert result["capture"] == expected["capture"]
    cap = result["capture"]
    assert cap["format"] == "raw" and cap["frames_used"] == 3 and cap["frames_rejected"] == []
    assert cap["camera"]["make"] == "Periscope" and cap["camera"]["model"] == "Test Camera"
    assert cap["black_level"]["R"] == 512 and cap["white_level"]["R"] == 16383
    assert cap["region"] == {"kind": "crop", "crop": list(map(float, raw_files.crop))}
    assert [f["file"] for f in cap["frames"]] == ["frame0.dng", "frame1.dng", "frame2.dng"]
    assert not inputs.exists() and (inputs.parent / "out" / "result.json").is_file()


def test_known_occluder_like_periscope_reconstruct(
    shared_server: Server, job_files: JobFiles
) -> None:
    with shared_server.client() as http:
        response = _submit(http, job_files, occluder=OCCLUDER)
        assert response.status_code == 202, response.text
        body = wait_final(http, response.json()["id"])
        assert body["state"] == "succeeded", body
        assert "localize" not in body["timings"]["stages"]
        assert body["occluder_sigma_cm"] is None and body["occluder_trusted"] is None
        assert body["warnings"] == []
        _same_as_cli(http, body["id"], job_files.reconstruct_out)


def test_difference_scale_field_reaches_the_reconstruction(
    shared_server: Server, job_files: JobFiles
) -> None:
    """``difference_scale=0`` gives the paper's difference (what
    ``periscope reconstruct --difference-scale 0`` does); without the field the
    setup's rule holds, as in ``periscope reconstruct``."""
    expected = json.loads((job_files.reconstruct_out / "result.json").read_text())
    rule = expected["reconstruction"]["difference_scale"]
    assert rule > 0
    with shared_server.client() as http:
        response = _submit(http, job_files, occluder=OCCLUDER, difference_scale="0")
        assert response.status_code == 202, response.text
        body = wait_final(http, response.json()["id"])
        assert body["state"] == "succeeded", body
        result = http.get(f"/v1/jobs/{body['id']}/result").json()
    assert result["reconstruction"]["difference_scale"] == 0.0


def test_untrusted_position_warns_in_the_job_and_from_submit(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    """A bare wall (noise, no shadow) localized through ``periscope submit``: the job
    succeeds, its resource carries the warning, and submit prints it on one line."""
    capture = tmp_path / "bare.npy"
    np.save(capture, bare_wall((16, 20)))
    proc = run_cli(
        "submit",
        str(capture),
        "--setup",
        str(job_files.setup),
        "--server",
        shared_server.url,
        "--out",
        str(tmp_path / "out"),
        "--quiet",
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "warning" in line]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("periscope submit: warning: the occluder position is not trusted")
    job_id = proc.stdout.split("; job ")[1].split(";")[0]
    with shared_server.client() as http:
        body = http.get(f"/v1/jobs/{job_id}").json()
    assert body["state"] == "succeeded" and body["occluder_trusted"] is False
    assert len(body["warnings"]) == 1 and lines[0].endswith(body["warnings"][0])
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["warnings"] == body["warnings"]


def test_periscope_submit_writes_what_run_writes(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    proc = run_cli(
        "submit",
        str(job_files.capture),
        "--setup",
        str(job_files.setup),
        "--server",
        shared_server.url,
        "--occluder",
        OCCLUDER,
        "--out",
        str(out),
        "--quiet",
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    assert "occluder at" in proc.stdout
    ref = job_files.reconstruct_out
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in ref.iterdir())
    np.testing.assert_allclose(np.load(out / "scene.npy"), np.load(ref / "scene.npy"), rtol=1e-5)
    got, want = (json.loads((d / "result.json").read_text()) for d in (out, ref))
    assert got["occluder_position"] == pytest.approx(want["occluder_position"])
    with Image.open(out / "scene.png") as a, Image.open(ref / "scene.png") as b:
        assert a.size == b.size


def test_submit_command_reports_a_bad_setup_in_one_line(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    proc = run_cli(
        "submit",
        str(job_files.capture),
        "--setup",
        "no-such-preset",
        "--server",
        shared_server.url,
        "--out",
        str(tmp_path / "o"),
    )
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert "\n" not in err and "Traceback" not in err and "unknown_preset" in err, err


def test_submit_command_sends_the_flat_field_and_reports_a_bad_one(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    """``--flat-field`` reaches the service: a black frame is refused in one line, exit 2."""
    black = tmp_path / "black.npy"
    np.save(black, np.zeros_like(np.load(job_files.capture)))
    proc = run_cli(
        "submit",
        str(job_files.capture),
        "--setup",
        str(job_files.setup),
        "--server",
        shared_server.url,
        "--flat-field",
        str(black),
        "--out",
        str(tmp_path / "o"),
    )
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert "flat field" in err and "black.npy" in err and "invalid_capture" in err, err


def test_list_is_newest_first_and_paginated(shared_server: Server, job_files: JobFiles) -> None:
    with shared_server.client() as http:
        ids = []
        for _ in range(3):
            r = _submit(http, job_files, occluder=OCCLUDER)
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        first = http.get("/v1/jobs", params={"limit": 2}).json()
        assert [j["id"] for j in first["jobs"]] == ids[::-1][:2]
        assert first["next"]
        second = http.get("/v1/jobs", params={"limit": 2, "before": first["next"]}).json()
        assert second["jobs"][0]["id"] == ids[0]
        for job_id in ids:
            assert wait_final(http, job_id)["state"] == "succeeded"


def test_cancel_a_running_job_then_delete_it(shared_server: Server, job_files: JobFiles) -> None:
    with shared_server.client() as http:
        job_id = _submit(http, job_files, **SLOW_JOB).json()["id"]
        wait_state(http, job_id, lambda b: b["state"] == "running" and b["progress"]["stage"])
        r = http.delete(f"/v1/jobs/{job_id}")
        assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
        assert r.json()["error"]["code"] == "cancelled"
        time.sleep(0.5)
        assert http.get(f"/v1/jobs/{job_id}").json()["state"] == "cancelled"
        r = http.get(f"/v1/jobs/{job_id}/scene.npy")
        assert r.status_code == 409 and r.json()["code"] == "not_ready"
        assert http.delete(f"/v1/jobs/{job_id}").status_code == 204
        r = http.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 404 and r.json()["code"] == "not_found"
        assert not (shared_server.data_dir / "jobs" / job_id).exists()
        shared_server.wait_until(ready=True, timeout=60)  # the killed worker was replaced


def test_eight_at_once_succeed_and_a_ninth_is_429(
    shared_server: Server, job_files: JobFiles
) -> None:
    assert SHARED_LIMITS["max_queued"] == 8
    with shared_server.client() as http:
        wait_idle(http)
        answers: list[httpx.Response] = []

        def post() -> None:
            with shared_server.client() as own:
                answers.append(_submit(own, job_files))

        threads = [threading.Thread(target=post) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert [r.status_code for r in answers] == [202] * 8, [r.text for r in answers]
        ninth = _submit(http, job_files)
        assert ninth.status_code == 429, ninth.text
        assert ninth.json()["code"] == "queue_full" and int(ninth.headers["retry-after"]) > 0
        for r in answers:
            body = wait_final(http, r.json()["id"], timeout=300)
            assert body["state"] == "succeeded", body
            _same_as_cli(http, body["id"], job_files.run_out)


# -------------------------------------------------------------- bad input


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _case_files(case: str, files: JobFiles) -> tuple[dict, list]:
    capture = files.capture.read_bytes()
    setup = files.setup.read_bytes()
    data: dict = {}
    cap = ("wall.npy", capture, "application/octet-stream")
    upload = {"captures": [cap], "setup": [("small.toml", setup, "application/toml")]}
    if case == "truncated":
        upload["captures"] = [("wall.npy", capture[: len(capture) // 2], "x")]
    elif case == "truncated-raw":
        upload["captures"] = [("photo.dng", b"II*\x00\x08\x00\x00\x00" + capture[:200], "x")]
    elif case == "random-bytes":
        rng = np.random.default_rng(0)
        upload["captures"] = [("wall.npy", rng.bytes(5000), "x")]
    elif case == "empty-file":
        upload["captures"] = [("wall.npy", b"", "x")]
    elif case == "no-capture":
        del upload["captures"]
    elif case == "malformed-setup":
        upload["setup"] = [("small.toml", b"[scene\nshape = ", "x")]
    elif case == "invalid-setup":
        bad = SMALL_TOML.replace("shape = [6, 7]", "shape = [6, -7]").encode()
        upload["setup"] = [("small.toml", bad, "x")]
    elif case == "unknown-preset":
        del upload["setup"]
        data["preset"] = "atlantis"
    elif case == "setup-and-preset":
        data["preset"] = "nature2019"
    elif case == "capture-too-small-for-preset":
        del upload["setup"]
        data["preset"] = "nature2019"
    elif case == "mesh-not-uploaded":
        text = SMALL_TOML.replace(
            'shape = "plate"\nsize = [0.077, 0.075]\nstand_width = 0.007\n',
            'mesh = "../../../etc/passwd"\n',
        ).encode()
        upload["setup"] = [("small.toml", text, "x")]
    elif case == "bad-occluder":
        data["occluder"] = "0.4,0.5"
    elif case == "occluder-through-wall":
        data["occluder"] = "0.4,1.5,0.2"
    elif case == "negative-lambda":
        data["lambda"] = "-1"
    elif case == "bad-difference-scale":
        data["difference_scale"] = "wide"
    elif case == "unknown-field":
        data["colour"] = "blue"
    elif case == "too-many-frames":
        upload["captures"] = [cap] * (SHARED_LIMITS["max_frames"] + 1)
    elif case == "too-many-pixels":
        big = _npy_bytes(np.ones((800, 800, 3), dtype=np.uint8))
        upload["captures"] = [("big.npy", big, "x")]
    else:
        raise AssertionError(case)
    return data, [(k, v) for k, vs in upload.items() for v in vs]


BAD_CASES = {
    # case: (status, code, words in the message)
    "truncated": (422, "invalid_capture", ["wall.npy"]),
    "truncated-raw": (422, "invalid_capture", ["photo.dng"]),
    "random-bytes": (422, "invalid_capture", ["wall.npy"]),
    "empty-file": (422, "invalid_capture", ["wall.npy"]),
    "no-capture": (422, "invalid_request", ["captures"]),
    "malformed-setup": (422, "invalid_setup", ["small.toml", "toml"]),
    "invalid-setup": (422, "invalid_setup", ["shape"]),
    "unknown-preset": (422, "unknown_preset", ["atlantis"]),
    "setup-and-preset": (422, "invalid_setup", ["preset"]),
    "capture-too-small-for-preset": (422, "invalid_capture", ["smaller"]),
    "mesh-not-uploaded": (422, "invalid_setup", ["mesh", "not uploaded"]),
    "bad-occluder": (422, "invalid_option", ["occluder"]),
    "occluder-through-wall": (422, "invalid_option", ["occluder", "outside"]),
    "negative-lambda": (422, "invalid_option", ["lambda"]),
    "bad-difference-scale": (422, "invalid_option", ["difference_scale", "wall rows"]),
    "unknown-field": (422, "invalid_request", ["colour"]),
    "too-many-frames": (413, "too_many_frames", ["limit"]),
    "too-many-pixels": (413, "too_many_pixels", ["big.npy"]),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_submission_is_4xx_with_code_and_message(
    shared_server: Server, job_files: JobFiles, case: str
) -> None:
    status, code, words = BAD_CASES[case]
    data, upload = _case_files(case, job_files)
    with shared_server.client() as http:
        before = len(list((shared_server.data_dir / "jobs").iterdir()))
        r = http.post("/v1/jobs", data=data, files=upload)
        assert r.status_code == status, r.text
        body = r.json()
        assert body["code"] == code, body
        assert "\n" not in body["message"] and "Traceback" not in body["message"]
        for word in words:
            assert word.lower() in body["message"].lower(), body
        # nothing kept of a refused submission
        assert len(list((shared_server.data_dir / "jobs").iterdir())) == before


def _bad_raw_upload(case: str, raw: RawFiles, folder: Path) -> tuple[list, str]:
    """The captures of a bad raw submission, and the file its message must name."""
    good = [(f.name, f.read_bytes(), "image/x-adobe-dng") for f in raw.frames]
    if case == "truncated-dng":
        data = raw.frames[1].read_bytes()
        return [good[0], ("cut.dng", data[: len(data) // 2], "x"), good[2]], "cut.dng"
    if case == "random-bytes-dng":
        return [("noise.dng", np.random.default_rng(0).bytes(20_000), "x")], "noise.dng"
    if case == "empty-dng":
        return [good[0], ("empty.dng", b"", "x")], "empty.dng"
    if case == "two-cameras":
        other = write_raw_burst(folder, raw.setup.read_text(), exposures=(0.2,), model="Other")
        return [*good[:2], ("other.dng", other[0].read_bytes(), "x")], "other.dng"
    if case == "tiff-header-dng":  # a TIFF header that promises a DNG and stops
        return [("header.dng", b"II*\x00\x08\x00\x00\x00" + b"\x00" * 64, "x")], "header.dng"
    raise AssertionError(case)


BAD_RAW_CASES = {
    # case: words in the message besides the file's name
    "truncated-dng": [],
    "random-bytes-dng": [],
    "empty-dng": ["empty"],
    "two-cameras": ["one camera", "Other"],
    "tiff-header-dng": [],
}


@pytest.mark.parametrize("case", sorted(BAD_RAW_CASES))
def test_bad_raw_upload_is_422_naming_the_file(
    shared_server: Server, raw_files: RawFiles, tmp_path: Path, case: str
) -> None:
    captures, name = _bad_raw_upload(case, raw_files, tmp_path)
    upload = [("captures", c) for c in captures]
    upload.append(("setup", ("raw.toml", raw_files.setup.read_bytes(), "application/toml")))
    with shared_server.client() as http:
        before = len(list((shared_server.data_dir / "jobs").iterdir()))
        r = http.post("/v1/jobs", data={"occluder": OCCLUDER}, files=upload)
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["code"] == "invalid_capture", body
        message = body["message"]
        assert "\n" not in message and "Traceback" not in message, message
        assert message.startswith(name + ":"), message  # the client's name, not capture-<i>
        assert "capture-" not in message, message
        for word in BAD_RAW_CASES[case]:
            assert word.lower() in message.lower(), message
        assert len(list((shared_server.data_dir / "jobs").iterdir())) == before
        # the decoder's trouble stayed in its own process: the server goes on
        assert http.get("/healthz").status_code == 200
        r = http.post("/v1/jobs", data={"occluder": OCCLUDER}, files=raw_upload(raw_files))
        assert r.status_code == 202, r.text
        assert wait_final(http, r.json()["id"])["state"] == "succeeded"


def test_raw_over_the_pixel_limit_is_413(shared_server: Server, tmp_path: Path) -> None:
    """``--max-pixels`` reaches ingestion's decoder: it refuses from the header."""
    sites = SHARED_LIMITS["max_pixels"] + 2 * 1024
    width = 1024
    big = write_dng(tmp_path / "big.dng", np.full((sites // width, width), 600, np.uint16))
    upload = [
        ("captures", ("huge.dng", big.read_bytes(), "image/x-adobe-dng")),
        ("setup", ("small.toml", SMALL_TOML.encode(), "application/toml")),
    ]
    with shared_server.client() as http:
        r = http.post("/v1/jobs", data={"occluder": OCCLUDER}, files=upload)
        assert r.status_code == 413, r.text
        body = r.json()
        assert body["code"] == "too_many_pixels", body
        assert body["message"].startswith("huge.dng: the header claims 1024x"), body
        assert "0.5 MP limit" in body["message"], body
        assert http.get("/healthz").status_code == 200


def test_raw_names_never_become_paths(
    shared_server: Server, raw_files: RawFiles, tmp_path: Path
) -> None:
    names = ["../../" + str(tmp_path / "a.DNG"), "..\\..\\b.Dng", "c.dng/../../d.dng"]
    upload = [
        ("captures", (n, f.read_bytes(), "image/x-adobe-dng"))
        for n, f in zip(names, raw_files.frames, strict=True)
    ]
    upload.append(("setup", ("raw.toml", raw_files.setup.read_bytes(), "application/toml")))
    with shared_server.client() as http:
        r = http.post("/v1/jobs", data={"occluder": OCCLUDER}, files=upload)
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["captures"] == ["a.DNG", "b.Dng", "d.dng"]
        inputs = shared_server.data_dir / "jobs" / job["id"] / "inputs"
        stored = sorted(p.name for p in inputs.iterdir())  # before the job is final
        assert stored == ["capture-0.dng", "capture-1.dng", "capture-2.dng", "setup.toml"]
        assert wait_final(http, job["id"])["state"] == "succeeded"
        result = http.get(f"/v1/jobs/{job['id']}/result").json()
    assert result["measurement"]["sources"] == ["a.DNG", "b.Dng", "d.dng"]
    assert not list(tmp_path.iterdir())


def test_other_bad_requests_are_4xx(shared_server: Server, job_files: JobFiles) -> None:
    with shared_server.client() as http:
        r = http.post("/v1/jobs", json={"captures": ["x"]})
        assert r.status_code == 415 and r.json()["code"] == "unsupported_media_type"
        fields = {f"f{i}": "x" for i in range(10_000)}
        r = http.post("/v1/jobs", data=fields, files={"captures": ("a.npy", b"x")})
        assert r.status_code == 413 and r.json()["code"] == "too_many_fields", r.text
        many = [
            ("captures", (f"{i}.dng", b"x", "x")) for i in range(SHARED_LIMITS["max_frames"] + 30)
        ]
        r = http.post("/v1/jobs", files=many)
        assert r.status_code == 413 and r.json()["code"] == "too_many_files", r.text
        headers = {"content-type": "multipart/form-data; boundary=b"}
        r = http.post("/v1/jobs", content=b"--b\r\nnot a part\r\n--b--\r\n", headers=headers)
        assert r.status_code == 422 and r.json()["code"] == "invalid_request", r.text
        r = http.get("/v1/jobs/../../etc/passwd")
        assert r.status_code == 404
        r = http.get("/v1/jobs/" + "0" * 32)
        assert r.status_code == 404 and r.json()["code"] == "not_found"
        r = http.get("/v1/jobs", params={"limit": 0})
        assert r.status_code == 422 and r.json()["code"] == "invalid_request"
        r = http.get("/v1/jobs", params={"before": "x"})
        assert r.status_code == 422
        r = http.put("/v1/jobs")
        assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"
        assert http.get("/healthz").status_code == 200


@pytest.mark.parametrize("how", ["declared", "streamed"])
def test_over_limit_body_is_413(shared_server: Server, job_files: JobFiles, how: str) -> None:
    size = SHARED_LIMITS["max_upload_bytes"] + 1024 * 1024
    boundary = "periscopeboundary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="captures"; filename="a.npy"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    body = head + b"\0" * size + f"\r\n--{boundary}--\r\n".encode()
    headers = {"content-type": f"multipart/form-data; boundary={boundary}"}
    with shared_server.client() as http:
        if how == "declared":
            r = http.post("/v1/jobs", content=body, headers=headers)
        else:

            def chunks():
                for i in range(0, len(body), 256 * 1024):
                    yield body[i : i + 256 * 1024]

            r = http.post("/v1/jobs", content=chunks(), headers=headers)
        assert r.status_code == 413, r.text
        assert r.json()["code"] == "too_large"
        assert http.get("/healthz").status_code == 200


def test_uploaded_names_never_become_paths(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    evil = "../../../../" + str(tmp_path / "escaped.npy")
    upload = [
        ("captures", (evil, job_files.capture.read_bytes(), "application/octet-stream")),
        ("setup", ("../setup.toml", job_files.setup.read_bytes(), "application/toml")),
    ]
    with shared_server.client() as http:
        r = http.post("/v1/jobs", data={"occluder": OCCLUDER}, files=upload)
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["captures"] == ["escaped.npy"] and job["setup"] == "setup.toml"
        inputs = shared_server.data_dir / "jobs" / job["id"] / "inputs"
        stored = sorted(p.name for p in inputs.iterdir())  # before the job is final
        assert stored == ["capture-0.npy", "setup.toml"]
        assert wait_final(http, job["id"])["state"] == "succeeded"
    assert not (tmp_path / "escaped.npy").exists()


def test_health_ready_docs_and_presets(shared_server: Server) -> None:
    with shared_server.client() as http:
        assert http.get("/healthz").json() == {"status": "ok"}
        ready = http.get("/readyz").json()
        assert ready["status"] == "ready" and ready["free_workers"] >= 1
        assert "Portable Computing Language" in ready["device"] or ready["device"]
        assert ready["limits"]["max_queued"] == SHARED_LIMITS["max_queued"]
        assert http.get("/docs").status_code == 200
        spec = http.get("/openapi.json").json()
        assert "/v1/jobs" in spec["paths"] and "/v1/jobs/{job_id}" in spec["paths"]
        presets = http.get("/v1/presets").json()["presets"]
        assert any(p["name"] == "nature2019" for p in presets)
        # CORS is closed: no allow-origin header for a foreign origin
        r = http.get("/v1/jobs", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in r.headers


def test_stored_names_are_replaced_by_the_clients_in_one_pass() -> None:
    from periscope.server.uploads import capture_file_name, user_names

    names = [f"IMG_{i}.DNG" for i in range(12)]
    spec = {"captures": [{"file": capture_file_name(i, n), "name": n} for i, n in enumerate(names)]}
    assert spec["captures"][10]["file"] == "capture-10.dng"
    text = "capture-10.dng: a burst must come from one camera, unlike capture-1.dng's"
    assert (
        user_names(text, spec)
        == "IMG_10.DNG: a burst must come from one camera, unlike IMG_1.DNG's"
    )
    odd = {
        "captures": [{"file": "capture-0", "name": "capture-1"}, {"file": "capture-1", "name": "x"}]
    }
    assert user_names("capture-0 and capture-1", odd) == "capture-1 and x"
