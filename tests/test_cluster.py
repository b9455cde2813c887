"""The service and the command line on a real Dask cluster (scheduler, two workers) on loopback.

* a job through the API with ``--scheduler`` equals ``periscope run``'s;
* ten jobs submitted at once to two workers all succeed;
* ``kill -9`` of the worker running a localization: Dask runs it again on
  the other worker and the job succeeds in its first attempt;
* the scheduler stopped mid-job: ``/readyz`` answers 503; once a scheduler
  answers at the address again (and its workers rejoin) the job is
  submitted again and succeeds;
* ``periscope run --ensemble --scheduler`` (its members tasks of their own)
  equals the local run; an address where no scheduler answers is one line
  and exit status 2;
* ``periscope bench throughput`` measures one and two workers.
"""

from __future__ import annotations

import json
import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from cluster_harness import Cluster, api_arguments, cluster  # noqa: F401  (fixture)
from conftest import run_cli
from service_harness import (  # noqa: F401  (fixtures)
    OCCLUDER,
    SLOW_JOB,
    JobFiles,
    Server,
    free_port,
    job_files,
    submit_form,
    wait_final,
    wait_state,
)

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster_server(cluster: Cluster, tmp_path_factory) -> Server:  # noqa: F811
    """``periscope serve --scheduler`` on the module's cluster."""
    folder = tmp_path_factory.mktemp("cluster-service")
    server = Server(
        folder / "data", args=(*api_arguments(cluster.address), "--max-validations", "10")
    )
    server.start(timeout=120)
    yield server
    server.stop()


def _post(http: httpx.Client, files: JobFiles, **fields: str) -> str:
    data, upload = submit_form(files, **fields)
    r = http.post("/v1/jobs", data=data, files=upload)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _same_result(out: Path, http: httpx.Client, job_id: str) -> None:
    """The job's result.json and scene.npy against ``periscope run``'s in ``out``."""
    local = json.loads((out / "result.json").read_text())
    remote = http.get(f"/v1/jobs/{job_id}/result").json()
    error = np.subtract(remote["occluder_position"], local["occluder_position"])
    assert np.abs(error).max() < 5e-4, (remote["occluder_position"], local["occluder_position"])
    path = out.parent / f"{job_id}.npy"
    path.write_bytes(http.get(f"/v1/jobs/{job_id}/scene.npy").content)
    scene, expected = np.load(path), np.load(out / "scene.npy")
    assert scene.dtype == np.float32 and scene.shape == expected.shape
    np.testing.assert_allclose(scene, expected, rtol=1e-5, atol=1e-6 * float(expected.max()))


def test_a_job_on_the_cluster_equals_the_local_run(
    cluster_server: Server,
    cluster: Cluster,
    job_files: JobFiles,  # noqa: F811
) -> None:
    with cluster_server.client() as http:
        ready = http.get("/readyz").json()
        assert ready["scheduler"] == cluster.address and ready["workers"] == 2, ready
        assert ready["limits"]["backend"] == "dask"
        job_id = _post(http, job_files)
        body = wait_final(http, job_id, timeout=120)
        assert body["state"] == "succeeded", body
        assert body["attempts"] == 1
        _same_result(job_files.run_out, http, job_id)
        names = ("result", "scene.png", "report.png", "measurement.png")
        for name in names:
            assert http.get(f"/v1/jobs/{job_id}/{name}").status_code == 200, name


def test_ten_jobs_at_once_on_two_workers_all_succeed(
    cluster_server: Server,
    job_files: JobFiles,  # noqa: F811
) -> None:
    with cluster_server.client() as http, ThreadPoolExecutor(10) as pool:
        ids = list(pool.map(lambda _: _post(http, job_files, occluder=OCCLUDER), range(10)))
        finals = [wait_final(http, job_id, timeout=120) for job_id in ids]
    assert [f["state"] for f in finals] == ["succeeded"] * 10, finals
    assert {f["occluder_position"] == list(map(float, OCCLUDER.split(","))) for f in finals} == {
        True
    }


def _locating_worker(cluster: Cluster) -> str | None:  # noqa: F811
    with cluster.client() as c:
        for address, keys in c.processing().items():
            if any(str(k).startswith("periscope-locate-") for k in keys):
                return address
    return None


def test_kill_9_of_the_worker_mid_localization_the_job_succeeds(
    cluster_server: Server,
    cluster: Cluster,
    job_files: JobFiles,  # noqa: F811
) -> None:
    pids = cluster.worker_pids()
    with cluster_server.client() as http:
        job_id = _post(http, job_files)
        deadline = time.monotonic() + 60
        while (address := _locating_worker(cluster)) is None:
            assert time.monotonic() < deadline, "the localization never ran"
            time.sleep(0.02)
        os.kill(pids[address], signal.SIGKILL)
        body = wait_final(http, job_id, timeout=120)
        assert body["state"] == "succeeded", body
        assert body["attempts"] == 1, body  # Dask ran the task again, not the service
        _same_result(job_files.run_out, http, job_id)
    cluster.wait_for_workers(2)  # the nanny restarted the killed one
    assert address not in cluster.worker_pids() or cluster.worker_pids()[address] != pids[address]


def test_run_with_the_ensemble_on_the_cluster_equals_the_local_run(
    cluster: Cluster,
    job_files: JobFiles,
    tmp_path: Path,  # noqa: F811
) -> None:
    argv = [str(job_files.capture), "--setup", str(job_files.setup), "--ensemble"]
    here, there = tmp_path / "here", tmp_path / "there"
    proc = run_cli("run", *argv, "--out", str(here), timeout=300)
    assert proc.returncode == 0, proc.stderr
    with cluster.client() as c:
        c.get_task_stream()  # the scheduler records tasks from now on
        start = time.time()
        proc = run_cli("run", *argv, "--out", str(there), "--scheduler", cluster.address)
        assert proc.returncode == 0, proc.stderr
        members = [t for t in c.get_task_stream(start=start) if "member_task" in str(t["key"])]
    assert len(members) == 48  # the 7 x 7 shifts but the centre, each a task
    assert len({t["worker"] for t in members}) == 2  # on both workers
    local = json.loads((here / "result.json").read_text())
    remote = json.loads((there / "result.json").read_text())
    error = np.subtract(remote["occluder_position"], local["occluder_position"])
    assert np.abs(error).max() < 5e-4
    assert remote["lambda"] == local["lambda"]
    expected = np.load(here / "scene.npy")
    np.testing.assert_allclose(
        np.load(there / "scene.npy"), expected, rtol=1e-5, atol=1e-6 * float(expected.max())
    )


def test_video_on_the_cluster_equals_the_local_batches(
    cluster: Cluster,
    job_files: JobFiles,
    tmp_path: Path,  # noqa: F811
) -> None:
    base = np.load(job_files.capture)
    frames = []
    for i in range(6):
        path = tmp_path / f"f{i}.npy"
        np.save(path, base * (1 + 0.02 * i))
        frames.append(str(path))
    common = [*frames, "--setup", str(job_files.setup), "--occluder", OCCLUDER]
    common += ["--batch-frames", "2"]
    here = run_cli("video", *common, "--out", str(tmp_path / "here"), timeout=300)
    assert here.returncode == 0, here.stderr
    there = run_cli(
        "video", *common, "--out", str(tmp_path / "there"), "--scheduler", cluster.address
    )
    assert there.returncode == 0, there.stderr
    a, b = np.load(tmp_path / "here" / "scenes.npy"), np.load(tmp_path / "there" / "scenes.npy")
    assert a.shape == b.shape == (6, 6, 7, 3)
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * float(a.max()))
    h, t = (json.loads((tmp_path / d / "video.json").read_text()) for d in ("here", "there"))
    assert h["lambda"] == t["lambda"] and len(t["per_frame"]) == 5


def test_an_unreachable_scheduler_is_one_line_and_exit_2(
    job_files: JobFiles,
    tmp_path: Path,
    capsys,  # noqa: F811
) -> None:
    from periscope.cli import main

    address = f"tcp://127.0.0.1:{free_port()}"
    argv = [str(job_files.capture), "--setup", str(job_files.setup), "--out", str(tmp_path)]
    for extra in (["--scheduler", address], ["--scheduler", "not-an-address"]):
        assert main(["run", *argv, *extra]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and "--scheduler" in lines[0], lines
        assert "Traceback" not in lines[0]
    assert main(["serve", "--scheduler", "tcp://nowhere", "--data-dir", str(tmp_path)]) == 2
    assert "expected tcp://HOST:PORT" in capsys.readouterr().err


def test_bench_throughput_measures_one_and_two_workers(
    cluster: Cluster,
    job_files: JobFiles,
    tmp_path: Path,  # noqa: F811
) -> None:
    out, page = tmp_path / "throughput.json", tmp_path / "performance.md"
    argv = ["--setup", str(job_files.setup), "--wall", "16,20", "--scene", "6,7"]
    argv += ["--jobs", "1", "--workers", "1", "2", "--known-position"]
    proc = run_cli("bench", "throughput", "--scheduler", cluster.address, *argv, "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert [p["workers"] for p in data["points"]] == [1, 2]
    assert all(p["jobs_per_minute"] > 0 and p["job_s"] > 0 for p in data["points"])
    assert data["points"][0]["speedup"] == 1.0
    assert {"locate", "complete", "render"} <= set(data["task_s"])
    assert min(data["bytes_inputs"], data["bytes_result"], data["bytes_files"]) > 0
    assert data["error_mm"] < 5.0
    proc = run_cli("bench", "markdown", str(out), "--out", str(page), "--part", "performance")
    assert proc.returncode == 0, proc.stderr
    text = page.read_text()
    assert "throughput past one machine" in text and "| 2 | 1 |" in text


def _localizing(body: dict) -> bool:
    return body["state"] == "running" and (body["progress"]["stage"] or "").startswith("localize")


def test_a_stopped_scheduler_has_its_running_job_resubmitted(
    cluster_server: Server,
    cluster: Cluster,
    job_files: JobFiles,  # noqa: F811
) -> None:
    with cluster_server.client() as http:
        job_id = _post(http, job_files, **SLOW_JOB)  # the ensemble follows localization
        wait_state(http, job_id, _localizing)
        cluster.stop_scheduler()
        deadline = time.monotonic() + 30
        while http.get("/readyz").status_code != 503:
            assert time.monotonic() < deadline, "/readyz never reported the lost scheduler"
            time.sleep(0.1)
        assert http.get("/readyz").json()["code"] == "not_ready"
        assert http.get(f"/v1/jobs/{job_id}").json()["state"] in ("queued", "running")
        for proc in cluster.workers:  # the workers close with their scheduler
            proc.wait(timeout=30)
        cluster.start_scheduler()
        cluster.start_workers()
        cluster.wait_for_workers(2)
        body = wait_final(http, job_id, timeout=120)
        assert body["state"] == "succeeded", body
        assert body["attempts"] == 2, body
        local = json.loads((job_files.run_out / "result.json").read_text())
        error = np.subtract(body["occluder_position"], local["occluder_position"])
        assert np.abs(error).max() < 5e-4
        cluster_server.wait_until(ready=True, timeout=30)
