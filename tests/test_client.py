"""The Python client (``periscope.client``) against a real server.

It must give the command line's results, raise typed errors carrying the
server's code and message, retry what is transient (connection refused,
``429``), and import nothing but httpx and numpy.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TRUE_POSITION, bare_wall
from periscope.client import (
    AsyncClient,
    AuthenticationError,
    Client,
    ClientError,
    ConnectionFailedError,
    InvalidRequestError,
    JobCancelledError,
    NotFoundError,
    RetryPolicy,
    WaitTimeoutError,
)
from service_harness import (  # noqa: F401  (fixtures)
    OCCLUDER,
    JobFiles,
    Server,
    free_port,
    job_files,
    server_factory,
    shared_server,
)


def test_client_imports_only_httpx_and_numpy() -> None:
    code = (
        "import sys, periscope.client\n"
        "bad = [m for m in sys.modules if m.startswith(('periscope.engine', 'periscope.server',"
        " 'pyopencl', 'scipy', 'matplotlib', 'fastapi', 'starlette'))]\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_submit_wait_result(shared_server: Server, job_files: JobFiles, tmp_path: Path) -> None:
    seen = []
    with Client(shared_server.url) as client:
        job = client.submit([job_files.capture], job_files.setup, occluder=TRUE_POSITION)
        result = job.wait(progress=seen.append, timeout=120)
        assert seen and seen[-1].state == "succeeded" and seen[-1].percent == 100.0
        # a given position: no uncertainty, no warning
        assert seen[-1].warnings == () and seen[-1].occluder_trusted is None
        assert result.warnings == [] and result.uncertainty is not None
        assert result.occluder_position == pytest.approx(TRUE_POSITION)
        ref = job_files.reconstruct_out
        np.testing.assert_allclose(result.scene, np.load(ref / "scene.npy"), rtol=1e-5)
        assert result.report_png.startswith(b"\x89PNG")
        assert result.raw["lambda"] == pytest.approx(
            json.loads((ref / "result.json").read_text())["lambda"]
        )
        result.save(tmp_path / "out")
        assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
            "report.png",
            "result.json",
            "scene.npy",
            "scene.png",
        ]
        assert any(s.id == job.id for s in client.list_jobs(limit=50))
        assert job.status().done
        assert job.cancel() is None  # finished: deleted
        with pytest.raises(NotFoundError) as info:
            job.status()
        assert info.value.code == "not_found" and info.value.status == 404


def test_status_and_result_carry_the_positions_warning(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    """A bare wall (noise, no shadow), localized: not trusted, in the job and the result."""
    capture = tmp_path / "bare.npy"
    np.save(capture, bare_wall((16, 20)))
    with Client(shared_server.url) as client:
        job = client.submit([capture], job_files.setup)
        result = job.wait(timeout=120)
        status = job.status()
    assert status.occluder_trusted is False and len(status.warnings) == 1
    assert "not trusted" in status.warnings[0]
    assert result.warnings == list(status.warnings)
    assert result.uncertainty is not None and result.uncertainty["trusted"] is False


def test_typed_errors(shared_server: Server, job_files: JobFiles) -> None:
    with Client(shared_server.url) as client:
        with pytest.raises(InvalidRequestError) as info:
            client.submit([("wall.npy", b"not an array")], job_files.setup)
        assert info.value.code == "invalid_capture" and "wall.npy" in info.value.message
        with pytest.raises(InvalidRequestError) as info:
            client.submit([job_files.capture], "atlantis")
        assert info.value.code == "unknown_preset"
        with pytest.raises(InvalidRequestError) as info:
            client.submit([job_files.capture], job_files.setup, occluder=(0.4, 1.5, 0.2))
        assert info.value.code == "invalid_option" and info.value.status == 422
        job = client.submit([job_files.capture], job_files.setup)  # localizes: seconds
        with pytest.raises(WaitTimeoutError):
            job.wait(timeout=0.2)
        status = job.cancel()
        assert status is not None and status.state == "cancelled"
        with pytest.raises(JobCancelledError) as cancelled:
            job.wait(timeout=30)
        assert cancelled.value.code == "cancelled"


def test_async_client(shared_server: Server, job_files: JobFiles) -> None:
    async def go():
        async with AsyncClient(shared_server.url) as client:
            jobs = [
                await client.submit(job_files.capture, job_files.setup, occluder=OCCLUDER, lam=lam)
                for lam in (0.001, 0.01)
            ]
            return await asyncio.gather(*(j.wait(timeout=120) for j in jobs))

    results = asyncio.run(go())
    assert [r.raw["lambda"] for r in results] == [[0.001] * 3, [0.01] * 3]
    assert not np.allclose(results[0].scene, results[1].scene)


def test_retries_connection_refused_until_the_server_is_up(
    server_factory, job_files: JobFiles
) -> None:
    server = server_factory(port=free_port())
    starter = threading.Timer(1.5, server.start, kwargs={"ready": False})
    starter.start()
    try:
        with Client(server.url, retry=RetryPolicy(retries=12, backoff=0.5, max_delay=2)) as c:
            t0 = time.monotonic()
            job = c.submit(job_files.capture, job_files.setup, occluder=OCCLUDER)
            assert time.monotonic() - t0 > 1.0  # it did wait for the server
            assert job.wait(timeout=120).occluder_position == pytest.approx(TRUE_POSITION)
    finally:
        starter.join()
    with Client(f"http://127.0.0.1:{free_port()}", retry=RetryPolicy(retries=1, backoff=0.1)) as c:
        with pytest.raises(ConnectionFailedError):
            c.list_jobs()


def test_retries_429_until_the_queue_has_room(server_factory, job_files: JobFiles) -> None:
    server = server_factory(args=("--max-queued", "1")).start()
    with Client(server.url, retry=RetryPolicy(retries=30, backoff=0.5, max_delay=1)) as client:
        first = client.submit(job_files.capture, job_files.setup)  # localizes: seconds
        second = client.submit(job_files.capture, job_files.setup, occluder=OCCLUDER)
        # the second got in (after 429s) only once the first had finished
        done = first.status()
        assert done.state == "succeeded"
        assert second.status().raw["created_at"] >= done.raw["finished_at"]
        assert second.wait(timeout=120).occluder_position == pytest.approx(TRUE_POSITION)


def test_api_key_errors(server_factory, job_files: JobFiles) -> None:
    server = server_factory(env={"PERISCOPE_API_KEYS": "sesame"}).start()
    with Client(server.url, api_key="wrong") as client:
        with pytest.raises(AuthenticationError) as info:
            client.list_jobs()
        assert info.value.status == 401 and info.value.code == "unauthorized"
    with Client(server.url, api_key="sesame") as client:
        job = client.submit(job_files.capture, job_files.setup, occluder=OCCLUDER)
        assert job.wait(timeout=120).occluder_position == pytest.approx(TRUE_POSITION)


def test_flat_field_upload_gives_the_command_lines_result(
    shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    """A job with ``flat_field`` = ``periscope reconstruct --flat-field``; a bad flat is a 422."""
    from conftest import run_cli
    from periscope.engine.model.setup import load_setup
    from periscope.engine.sim.mismatch import simulate_flat_field

    flat = tmp_path / "bare-wall.npy"
    np.save(flat, simulate_flat_field(load_setup(job_files.setup), "albedo", photons=1e7, seed=3))
    out = tmp_path / "cli"
    proc = run_cli(
        "reconstruct",
        str(job_files.capture),
        "--setup",
        str(job_files.setup),
        "--occluder",
        OCCLUDER,
        "--flat-field",
        str(flat),
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    with Client(shared_server.url) as client:
        job = client.submit(
            [job_files.capture], job_files.setup, occluder=TRUE_POSITION, flat_field=[flat]
        )
        result = job.wait(timeout=120)
        np.testing.assert_allclose(result.scene, np.load(out / "scene.npy"), rtol=1e-5)
        assert result.raw["capture"]["flat_field"]["sources"] == ["bare-wall.npy"]
        plain = np.load(job_files.reconstruct_out / "scene.npy")
        assert not np.allclose(result.scene, plain, rtol=1e-3)
        black = tmp_path / "black.npy"
        np.save(black, np.zeros_like(np.load(job_files.capture)))
        with pytest.raises(InvalidRequestError) as info:
            client.submit([job_files.capture], job_files.setup, flat_field=[black])
        assert info.value.code == "invalid_capture" and "flat field" in info.value.message
        assert "black.npy" in info.value.message


def test_submit_form_carries_the_options_and_refuses_bad_ones(tmp_path: Path) -> None:
    """The form's fields as the service reads them; a negative λ or scale is refused
    before anything is sent."""
    from periscope.client._http import submit_form

    capture = ("wall.npy", b"\x93NUMPY")
    data, files = submit_form(capture, "nature2019", lam=0.01, difference_scale=0.0)
    assert data == {"preset": "nature2019", "lambda": "0.01", "difference_scale": "0.0"}
    assert [name for name, _ in files] == ["captures"]
    for bad in ({"lam": -1.0}, {"difference_scale": -0.5}, {"difference_scale": float("nan")}):
        with pytest.raises(ClientError) as info:
            submit_form(capture, "nature2019", **bad)
        assert info.value.code == "option"
