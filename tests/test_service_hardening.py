"""Service hardening (issue 34), each against a real ``periscope serve`` on 127.0.0.1.

One test (or a few) per defect of the review: ``.npz`` bombs and OBJ bombs
refused before they are decoded (the server's peak memory measured), the
validation slots, deadline and disconnects, nested TOML, the orphan
cleanup, jobs whose end was lost or that kill their server, uploads deleted
once final and the data folder's quota, ``Host`` and ``Origin`` checks,
per-key separation, messages without server paths, the file-count limit,
idempotent submissions and CORS headers on ``413``.
"""

from __future__ import annotations

import io
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import SMALL_TOML
from service_harness import (  # noqa: F401  (fixtures)
    OCCLUDER,
    SLOW_JOB,
    JobFiles,
    RawFiles,
    Server,
    job_files,
    pid_alive,
    raw_files,
    raw_upload,
    server_factory,
    shared_server,
    submit_form,
    wait_final,
    wait_state,
    worker_pids_of,
)

MiB = 1024 * 1024


def _status_kib(pid: int, field: str) -> int:
    """A ``kB`` field of ``/proc/<pid>/status`` (``VmRSS``, ``VmHWM``), in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def write_npz_bomb(
    path: Path,
    shape: tuple[int, ...],
    *,
    member: str = "capture",
    extra: dict | None = None,
    data: bool = True,
) -> None:
    """An ``.npz`` whose ``member`` is zeros of ``shape`` (float64), deflated ~1000:1.

    Written a chunk at a time, so the test itself never holds the array.
    ``extra`` arrays are stored as further members, first. Without ``data``
    the member is its ``.npy`` header only (a shape declared, nothing behind it).
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, array in (extra or {}).items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(array))
            zf.writestr(name + ".npy", buffer.getvalue())
        with zf.open(member + ".npy", "w", force_zip64=True) as fh:
            header = {"descr": "<f8", "fortran_order": False, "shape": shape}
            np.lib.format.write_array_header_1_0(fh, header)
            left = int(np.prod(shape)) * 8 if data else 0
            chunk = bytes(16 * MiB)
            while left > 0:
                fh.write(chunk[: min(left, len(chunk))])
                left -= len(chunk)


def _setup_upload(text: str = SMALL_TOML, name: str = "small.toml") -> tuple:
    return ("setup", (name, text.encode(), "application/toml"))


def _capture_upload(files: JobFiles, name: str = "wall.npy") -> tuple:
    return ("captures", (name, files.capture.read_bytes(), "application/octet-stream"))


def _post(http: httpx.Client, files: JobFiles, **fields: str) -> str:
    data, upload = submit_form(files, **fields)
    r = http.post("/v1/jobs", data=data, files=upload)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _decoders(server: Server, workers: list[int]) -> list[int]:
    """The server's spawned children that are not its workers: validation decoders."""
    assert server.proc is not None
    return [p for p in worker_pids_of(server.proc.pid) if p not in workers]


# ------------------------------------------------------- 1. .npz bombs


def test_npz_bomb_is_413_before_any_array_is_read(
    server_factory, job_files: JobFiles, tmp_path: Path
) -> None:
    """A 384 MB array deflated to 0.4 MB, as capture or as ground truth: ``413``.

    The server's peak resident memory (``VmHWM``) may grow by at most
    48 MiB over the submissions (the old code read the array, and a float64
    copy of it, into the server: 384-768 MiB), and its ``VmRSS`` after them
    stays within 48 MiB of before.
    """
    server = server_factory(args=("--max-pixels", "1000000")).start()
    assert server.proc is not None
    bomb = tmp_path / "bomb.npz"
    write_npz_bomb(bomb, (4000, 4000, 3))
    assert bomb.stat().st_size < 2 * MiB
    cap = np.load(job_files.capture)
    truth_bomb = tmp_path / "truth.npz"
    write_npz_bomb(truth_bomb, (4000, 4000, 3), member="ground_truth", extra={"capture": cap})
    hwm0 = _status_kib(server.proc.pid, "VmHWM")
    rss0 = _status_kib(server.proc.pid, "VmRSS")
    with server.client() as http:
        for path, member in ((bomb, "capture"), (truth_bomb, "ground_truth")):
            upload = [
                ("captures", (path.name, path.read_bytes(), "application/octet-stream")),
                _setup_upload(),
            ]
            r = http.post("/v1/jobs", files=upload, data={"occluder": OCCLUDER})
            assert r.status_code == 413, r.text
            body = r.json()
            assert body["code"] == "too_many_pixels", body
            assert f"{path.name}[{member}]" in body["message"], body
        hwm1 = _status_kib(server.proc.pid, "VmHWM")
        rss1 = _status_kib(server.proc.pid, "VmRSS")
        assert (hwm1 - hwm0) < 48 * 1024, f"peak RSS grew by {(hwm1 - hwm0) >> 10} MiB"
        assert (rss1 - rss0) < 48 * 1024, f"RSS grew by {(rss1 - rss0) >> 10} MiB"
        # a good .npz (decoded in the isolated process) is still a job
        good = tmp_path / "good.npz"
        np.savez_compressed(good, capture=cap)
        upload = [("captures", ("good.npz", good.read_bytes(), "application/octet-stream"))]
        r = http.post("/v1/jobs", files=[*upload, _setup_upload()], data={"occluder": OCCLUDER})
        assert r.status_code == 202, r.text
        assert wait_final(http, r.json()["id"])["state"] == "succeeded"
    assert not list((server.data_dir / "jobs").glob("*/inputs/capture-0.npz"))


# ------------------------------------------------------- 2. OBJ bombs


def _mesh_setup() -> str:
    return SMALL_TOML.replace('shape = "plate"\nsize = [0.077, 0.075]', 'mesh = "chair.obj"')


def test_mesh_over_its_limits_is_413_naming_the_file(server_factory, job_files: JobFiles) -> None:
    """Triangles of one long fan line, vertices, bytes: each ``413`` naming ``chair.obj``."""
    server = server_factory(args=("--max-triangles", "1000", "--max-mesh-bytes", "200000"))
    server.start()
    square = "v 0 0 0\nv 0.05 0 0\nv 0.05 0 0.05\nv 0 0 0.05\n"
    fan_vertices = "".join(
        f"v {0.01 * np.cos(t):.5f} 0 {0.01 * np.sin(t):.5f}\n" for t in range(1500)
    )
    meshes = {
        # 1500 vertices in one face: 1498 triangles, over 1000
        "fan": (fan_vertices + "f " + " ".join(str(i) for i in range(1, 1501)) + "\n", 413),
        # 3001 vertices, over 3 x 1000
        "vertices": ("v 0 0 0\n" * 3001 + "f 1 2 3\n", 413),
        # 200 kB of comments, over the byte limit
        "bytes": (square + "f 1 2 3 4\n" + "# padding\n" * 25_000, 413),
        "fine": (square + "f 1 2 3 4\n", 202),
    }
    codes = {"fan": "too_many_triangles", "vertices": "too_many_triangles", "bytes": "too_large"}
    with server.client() as http:
        for what, (obj, status) in meshes.items():
            upload = [
                _capture_upload(job_files),
                _setup_upload(_mesh_setup()),
                ("meshes", ("chair.obj", obj.encode(), "text/plain")),
            ]
            r = http.post("/v1/jobs", files=upload, data={"occluder": OCCLUDER})
            assert r.status_code == status, (what, r.text)
            if status == 413:
                body = r.json()
                assert body["code"] == codes[what], (what, body)
                assert "chair.obj" in body["message"] and "mesh-0" not in body["message"], body


# -------------------------------------- 3. validation slots and deadline


def test_validations_past_the_slots_are_429_busy_and_reads_go_on(
    server_factory, raw_files: RawFiles
) -> None:
    """With one validation slot, a second submission during a validation is ``429 busy``.

    Listing jobs and ``/readyz`` answer meanwhile (they do not wait for the
    validation threads).
    """
    server = server_factory(args=("--max-validations", "1")).start()
    assert server.proc is not None
    workers = server.worker_pids()
    results: dict[str, httpx.Response] = {}

    def first() -> None:
        with server.client() as http:
            results["first"] = http.post("/v1/jobs", files=raw_upload(raw_files))

    thread = threading.Thread(target=first)
    thread.start()
    deadline = time.monotonic() + 30
    while not _decoders(server, workers):  # the first submission is being validated
        assert time.monotonic() < deadline and thread.is_alive(), results
        time.sleep(0.01)
    with server.client() as http:
        r = http.post("/v1/jobs", files=raw_upload(raw_files))
        t0 = time.monotonic()
        assert http.get("/v1/jobs").status_code == 200
        assert time.monotonic() - t0 < 5
    thread.join(60)
    assert r.status_code == 429, r.text
    assert r.json()["code"] == "busy" and r.headers["retry-after"] == "1"
    assert results["first"].status_code == 202, results["first"].text


def test_a_validation_past_its_deadline_is_422_and_its_decoder_killed(
    server_factory, raw_files: RawFiles
) -> None:
    server = server_factory(args=("--validation-timeout", "0.02")).start()
    workers = server.worker_pids()
    with server.client() as http:
        t0 = time.monotonic()
        r = http.post("/v1/jobs", files=raw_upload(raw_files))
        took = time.monotonic() - t0
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "validation_timeout" and "0.02 s" in body["message"], body
    assert took < 15, took
    deadline = time.monotonic() + 10
    while _decoders(server, workers):
        assert time.monotonic() < deadline, "the decoder process outlived its validation"
        time.sleep(0.05)
    assert not list((server.data_dir / "jobs").iterdir())


def test_a_client_that_goes_away_stops_its_validation(server_factory, raw_files: RawFiles) -> None:
    """The body is sent, the connection closed: the decoder is killed, nothing is kept."""
    server = server_factory().start()
    workers = server.worker_pids()
    request = httpx.Request("POST", server.url + "/v1/jobs", files=raw_upload(raw_files))
    body = request.read()
    head = ["POST /v1/jobs HTTP/1.1", f"Host: 127.0.0.1:{server.port}"]
    head += [f"{k}: {v}" for k, v in request.headers.items() if k.lower() != "host"]
    with socket.create_connection(("127.0.0.1", server.port)) as sock:
        sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode() + body)
        deadline = time.monotonic() + 30
        while not _decoders(server, workers):
            assert time.monotonic() < deadline, "no validation started"
            time.sleep(0.01)
    deadline = time.monotonic() + 10
    jobs = server.data_dir / "jobs"
    # the warning is logged before the submission's folder is removed: wait for both
    while (
        _decoders(server, workers)
        or "client went away" not in server.log_text()
        or list(jobs.iterdir())
    ):
        assert time.monotonic() < deadline, (list(jobs.iterdir()), server.log_text()[-2000:])
        time.sleep(0.05)
    with server.client() as http:
        assert http.get("/v1/jobs").json()["jobs"] == []


# ------------------------------------------------------- 4. nested TOML


@pytest.mark.parametrize("nested", ["[" * 500 + "]" * 500, "{a = " * 500 + "1" + "}" * 500])
def test_deeply_nested_toml_is_422_naming_the_file(
    shared_server: Server, job_files: JobFiles, nested: str
) -> None:
    text = SMALL_TOML + f"\ndeep = {nested}\n"
    with shared_server.client() as http:
        r = http.post(
            "/v1/jobs", files=[_capture_upload(job_files), _setup_upload(text, "deep.toml")]
        )
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "invalid_setup" and body["message"].startswith("deep.toml:"), body


# ------------------------------------------------- 5. the orphan cleanup


def test_the_janitor_spares_folders_under_validation_only(
    server_factory, raw_files: RawFiles
) -> None:
    """A folder being validated is kept however old it looks; a true orphan goes.

    The janitor runs every 0.5 s here (``--retention 2``); while a
    submission is validated, every folder's time is set an hour back every
    20 ms (the old cleanup went by that time). An orphan folder made just
    before each submission shows when a janitor round ran: submissions are
    repeated until one round fell within a validation (the orphan vanished
    after the submission's folder appeared and before the answer came), and
    every submission must be accepted.
    """
    server = server_factory(args=("--retention", "2")).start()
    jobs = server.data_dir / "jobs"
    done = threading.Event()
    vanished: dict[Path, float] = {}  # orphan → when it was seen gone
    appeared: dict[str, float] = {}  # a submission's folder → when it was first seen

    def age_folders() -> None:
        while not done.is_set():
            old = time.time() - 3600
            for folder in list(vanished):
                if not vanished[folder] and not folder.exists():
                    vanished[folder] = time.monotonic()
            for folder in jobs.iterdir():
                if folder not in vanished:
                    appeared.setdefault(folder.name, time.monotonic())
                try:
                    os.utime(folder, (old, old))
                except OSError:
                    pass
            time.sleep(0.02)

    ager = threading.Thread(target=age_folders)
    ager.start()
    rounds_within = 0
    try:
        with server.client() as http:
            for _ in range(8):
                orphan = jobs / uuid.uuid4().hex
                (orphan / "inputs").mkdir(parents=True)
                vanished[orphan] = 0.0
                r = http.post("/v1/jobs", files=raw_upload(raw_files), data={"occluder": OCCLUDER})
                answered = time.monotonic()
                assert r.status_code == 202, r.text
                time.sleep(0.05)
                seen = appeared.get(r.json()["id"], answered)
                if seen < vanished[orphan] < answered:  # the orphan went mid-validation
                    rounds_within += 1
                    break
    finally:
        done.set()
        ager.join()
    assert rounds_within, "no janitor round fell within a validation"
    deadline = time.monotonic() + 10
    while any(folder.exists() for folder in vanished):
        assert time.monotonic() < deadline, "an orphan folder was never deleted"
        time.sleep(0.1)


# ---------------------------------- 6. lost ends and jobs that kill the server


def test_a_job_whose_results_cannot_be_published_fails(server_factory, job_files: JobFiles) -> None:
    """``out`` is made a file while the job runs: moving the results there fails."""
    server = server_factory().start()
    with server.client() as http:
        job_id = _post(http, job_files, occluder=OCCLUDER)
        (server.data_dir / "jobs" / job_id / "out").write_text("in the way")
        body = wait_final(http, job_id, timeout=60)
        assert body["state"] == "failed", body
        assert body["error"]["code"] == "internal_error", body
        assert str(server.data_dir) not in body["error"]["message"]
        # the dispatcher goes on
        assert wait_final(http, _post(http, job_files, occluder=OCCLUDER))["state"] == "succeeded"


def test_a_job_that_kills_its_server_twice_fails_with_worker_died(
    server_factory, job_files: JobFiles
) -> None:
    server = server_factory().start()
    with server.client() as http:
        job_id = _post(http, job_files, **SLOW_JOB)
    for attempt in (1, 2):
        with server.client() as http:
            wait_state(
                http,
                job_id,
                lambda b, n=attempt: b["state"] == "running" and b["attempts"] == n,
                timeout=90,
            )
        server.kill9()
        server.start(ready=False)  # its worker is busy at once with the job run again
    with server.client() as http:
        body = wait_final(http, job_id, timeout=30)
    assert body["state"] == "failed" and body["attempts"] == 2, body
    assert body["error"]["code"] == "worker_died", body
    assert "server stopped" in body["error"]["message"], body


# ----------------------------------------- 7. final jobs' uploads, quota


def test_final_jobs_keep_no_uploads(shared_server: Server, job_files: JobFiles) -> None:
    jobs = shared_server.data_dir / "jobs"
    with shared_server.client() as http:
        job_id = _post(http, job_files, occluder=OCCLUDER)
        assert wait_final(http, job_id)["state"] == "succeeded"
        assert not (jobs / job_id / "inputs").exists()
        assert http.get(f"/v1/jobs/{job_id}/scene.npy").status_code == 200
        assert http.get(f"/v1/jobs/{job_id}/result").status_code == 200
        # a job cancelled while queued (behind a slow one on each worker)
        slow = [_post(http, job_files, **SLOW_JOB) for _ in range(2)]
        queued = _post(http, job_files, occluder=OCCLUDER)
        assert http.delete(f"/v1/jobs/{queued}").json()["state"] == "cancelled"
        deadline = time.monotonic() + 10
        while (jobs / queued / "inputs").exists():
            assert time.monotonic() < deadline, "a cancelled job kept its uploads"
            time.sleep(0.1)
        for job in slow:
            http.delete(f"/v1/jobs/{job}")


def test_a_full_data_folder_is_507(server_factory, job_files: JobFiles) -> None:
    server = server_factory(args=("--max-data-bytes", "20000")).start()
    with server.client() as http:
        data, upload = submit_form(job_files, occluder=OCCLUDER)
        r = http.post("/v1/jobs", data=data, files=upload)
        assert r.status_code == 507, r.text
        body = r.json()
        assert body["code"] == "insufficient_storage" and "20000 bytes" in body["message"]
        assert http.get("/v1/jobs").status_code == 200
    assert not list((server.data_dir / "jobs").iterdir())


# ------------------------------------------------ 8. Host, Origin, keys


def test_host_and_origin_checks_and_cors_on_413(server_factory, job_files: JobFiles) -> None:
    """Hosts: only the trusted names. Origins: the server's own and the CORS ones.

    Also issue item 15: the ``413`` of the body limit carries the CORS
    headers for an allowed origin (a declared and a streamed length).
    """
    page = "http://page.test"
    server = server_factory(
        args=("--allowed-hosts", "periscope.test,127.0.0.1", "--max-upload-bytes", "300000"),
        env={"PERISCOPE_CORS_ORIGINS": page},
    ).start()
    own = f"http://127.0.0.1:{server.port}"
    data, upload = submit_form(job_files, occluder=OCCLUDER)
    with server.client() as http:
        for host, status in (("periscope.test", 200), ("evil.test", 400), ("localhost", 400)):
            r = http.get("/v1/jobs", headers={"Host": f"{host}:{server.port}"})
            assert r.status_code == status, (host, r.text)
        assert r.json()["code"] == "invalid_host"
        assert http.get("/healthz", headers={"Host": "evil.test"}).status_code == 400
        for origin, status in ((own, 202), (page, 202), ("http://evil.test", 403), ("null", 403)):
            r = http.post("/v1/jobs", data=data, files=upload, headers={"Origin": origin})
            assert r.status_code == status, (origin, r.text)
        assert r.json()["code"] == "forbidden_origin"
        job_id = http.get("/v1/jobs").json()["jobs"][0]["id"]
        r = http.delete(f"/v1/jobs/{job_id}", headers={"Origin": "http://evil.test"})
        assert r.status_code == 403 and r.json()["code"] == "forbidden_origin"
        assert http.get(f"/v1/jobs/{job_id}", headers={"Origin": "http://evil.test"}).is_success
        boundary = "periscopeboundary"
        big = (
            (
                f'--{boundary}\r\nContent-Disposition: form-data; name="captures"; '
                'filename="a.npy"\r\nContent-Type: application/octet-stream\r\n\r\n'
            ).encode()
            + b"\0" * 400_000
            + f"\r\n--{boundary}--\r\n".encode()
        )
        headers = {"Origin": page, "Content-Type": f"multipart/form-data; boundary={boundary}"}
        declared = http.post("/v1/jobs", content=big, headers=headers)

        def chunks():
            for i in range(0, len(big), 64 * 1024):
                yield big[i : i + 64 * 1024]

        streamed = http.post("/v1/jobs", content=chunks(), headers=headers)
    for r in (declared, streamed):
        assert r.status_code == 413 and r.json()["code"] == "too_large", r.text
        assert r.headers.get("access-control-allow-origin") == page, dict(r.headers)


def test_serve_refuses_to_listen_beyond_loopback_without_keys(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "periscope", "serve", "--host", "0.0.0.0"]
    cmd += ["--data-dir", str(tmp_path / "data"), "--port", "1"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PERISCOPE_")}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 2, proc.stderr
    assert "without API keys" in proc.stderr and "--insecure-no-keys" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_each_key_sees_only_its_own_jobs(server_factory, job_files: JobFiles) -> None:
    server = server_factory(
        env={"PERISCOPE_API_KEYS": "key-a,key-b", "PERISCOPE_ADMIN_KEYS": "key-admin"}
    ).start()
    a, b, admin = ({"Authorization": f"Bearer key-{k}"} for k in ("a", "b", "admin"))
    data, upload = submit_form(job_files, occluder=OCCLUDER)
    with server.client() as http:
        r = http.post("/v1/jobs", data=data, files=upload, headers=a)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        r = http.post("/v1/jobs", data=data, files=upload, headers=b)
        b_job = r.json()["id"]
        with server.client(headers=a) as as_a:
            assert wait_final(as_a, job_id)["state"] == "succeeded"

        def listed(headers: dict) -> set[str]:
            return {j["id"] for j in http.get("/v1/jobs", headers=headers).json()["jobs"]}

        assert listed(a) == {job_id} and listed(b) == {b_job}
        assert listed(admin) == {job_id, b_job}
        for path in ("", "/result", "/scene.npy"):
            assert http.get(f"/v1/jobs/{job_id}{path}", headers=a).status_code == 200
            r = http.get(f"/v1/jobs/{job_id}{path}", headers=b)
            assert r.status_code == 404 and r.json()["code"] == "not_found", r.text
            assert http.get(f"/v1/jobs/{job_id}{path}", headers=admin).status_code == 200
        assert http.delete(f"/v1/jobs/{job_id}", headers=b).status_code == 404
        assert http.get(f"/v1/jobs/{job_id}", headers=a).status_code == 200
        assert http.delete(f"/v1/jobs/{job_id}", headers=a).status_code == 204


# ------------------------------------------- 10. no server paths in errors


def test_job_errors_name_uploads_never_server_paths(server_factory, job_files: JobFiles) -> None:
    """Two jobs queued behind a slow one are tampered with on disk, then run.

    One's capture is gone (``invalid_input``), the other's attempt folder is
    in the way (``internal_error``): neither message holds a path of the
    server or an exception's text.
    """
    server = server_factory().start()
    jobs = server.data_dir / "jobs"
    with server.client() as http:
        slow = _post(http, job_files, **SLOW_JOB)
        missing = _post(http, job_files, occluder=OCCLUDER)
        blocked = _post(http, job_files, occluder=OCCLUDER)
        assert http.get(f"/v1/jobs/{blocked}").json()["state"] == "queued"
        (jobs / missing / "inputs" / "capture-0.npy").unlink()
        (jobs / blocked / "attempt-1").write_text("in the way")
        bodies = [wait_final(http, j, timeout=120) for j in (missing, blocked)]
        http.delete(f"/v1/jobs/{slow}")
    codes = [b["error"]["code"] if b["error"] else b["state"] for b in bodies]
    assert codes == ["invalid_input", "internal_error"], bodies
    for body in bodies:
        message = body["error"]["message"]
        assert "/" not in message and "Errno" not in message, message
        assert str(server.data_dir) not in message
    assert "wall.npy" in bodies[0]["error"]["message"], bodies[0]


# ------------------------------------------------- 11. the file-count limit


def test_captures_and_flat_field_may_each_have_max_frames_files(
    server_factory, job_files: JobFiles
) -> None:
    """``--max-frames 2``: 2 captures, 2 flat-field files, 16 meshes and the setup pass."""
    server = server_factory(args=("--max-frames", "2")).start()
    flat = io.BytesIO()
    np.save(flat, np.ones_like(np.load(job_files.capture)))
    square = b"v 0 0 0\nv 0.05 0 0\nv 0.05 0 0.05\nf 1 2 3\n"
    upload = [_capture_upload(job_files, f"wall{i}.npy") for i in range(2)]
    upload += [("flat_field", (f"flat{i}.npy", flat.getvalue(), "x/y")) for i in range(2)]
    upload += [("meshes", (f"m{i}.obj", square, "text/plain")) for i in range(16)]
    upload.append(_setup_upload())
    with server.client() as http:
        r = http.post("/v1/jobs", files=upload, data={"occluder": OCCLUDER})
        assert r.status_code == 202, r.text
        # one mesh less, one flat-field file more: within the file count, over the frames
        more = [*upload[:-2], upload[-1], ("flat_field", ("flat2.npy", flat.getvalue(), "x/y"))]
        r = http.post("/v1/jobs", files=more, data={"occluder": OCCLUDER})
        assert r.status_code == 413 and r.json()["code"] == "too_many_frames", r.text


# ----------------------------------------------- 12. idempotent submissions


class _LoseFirstAnswer(httpx.BaseTransport):
    """A real HTTP transport that, once, drops a submission's answer after the server sent it.

    It records every request (its headers and timeouts) it forwards.
    """

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.requests: list[httpx.Request] = []
        self.dropped = False

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        response = self.inner.handle_request(request)
        if request.method == "POST" and not self.dropped:
            self.dropped = True
            response.read()
            response.close()
            raise httpx.ReadTimeout("the answer was lost", request=request)
        return response

    def close(self) -> None:
        self.inner.close()


def test_a_submission_retried_after_a_lost_answer_is_one_job(
    shared_server: Server, job_files: JobFiles
) -> None:
    from periscope.client import Client

    transport = _LoseFirstAnswer()
    with Client(shared_server.url, transport=transport) as client:
        before = {j.id for j in client.list_jobs(limit=100)}
        job = client.submit([job_files.capture], job_files.setup, occluder=OCCLUDER)
        after = {j.id for j in client.list_jobs(limit=100)}
    posts = [r for r in transport.requests if r.method == "POST"]
    assert len(posts) == 2 and transport.dropped
    keys = {r.headers["idempotency-key"] for r in posts}
    assert len(keys) == 1 and len(keys.pop()) >= 16
    assert all(r.extensions["timeout"]["read"] >= 600 for r in posts)
    assert after - before == {job.id}
    # the same key again, by hand: the same job; another key: another job
    data, upload = submit_form(job_files, occluder=OCCLUDER)
    with shared_server.client() as http:
        first = http.post("/v1/jobs", data=data, files=upload, headers={"Idempotency-Key": "k1"})
        again = http.post("/v1/jobs", data=data, files=upload, headers={"Idempotency-Key": "k1"})
        other = http.post("/v1/jobs", data=data, files=upload, headers={"Idempotency-Key": "k2"})
        bad = http.post("/v1/jobs", data=data, files=upload, headers={"Idempotency-Key": "a b"})
    assert first.status_code == again.status_code == other.status_code == 202
    assert first.json()["id"] == again.json()["id"] != other.json()["id"]
    assert bad.status_code == 422 and bad.json()["code"] == "invalid_request"
