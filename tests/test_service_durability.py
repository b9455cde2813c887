"""Durability and limits of the service's job machinery, each on its own real server.

* ``kill -9`` of the server with jobs queued and running: after a restart
  every accepted job finishes (the running one is run again);
* ``kill -9`` of a worker mid-job: the worker is replaced and the job run
  again, once; a second death fails it with code ``worker_died``;
* a job past the time limit fails with code ``timeout``; finished jobs
  (failed or succeeded) are deleted with their files after the retention time.
"""

from __future__ import annotations

import os
import signal
import time

import pytest
from service_harness import (  # noqa: F401  (fixtures)
    OCCLUDER,
    SLOW_JOB,
    JobFiles,
    job_files,
    pid_alive,
    server_factory,
    submit_form,
    wait_final,
    wait_state,
)


def _running_in_stage(body: dict) -> bool:
    return body["state"] == "running" and bool(body["progress"]["stage"])


def _post(http, files: JobFiles, **fields: str) -> str:
    data, upload = submit_form(files, **fields)
    r = http.post("/v1/jobs", data=data, files=upload)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_kill_9_of_the_server_loses_no_accepted_job(server_factory, job_files: JobFiles) -> None:
    server = server_factory(workers=1).start()
    with server.client() as http:
        ids = [_post(http, job_files, **SLOW_JOB)]
        ids += [_post(http, job_files, occluder=OCCLUDER) for _ in range(2)]
        wait_state(http, ids[0], _running_in_stage)
        assert http.get(f"/v1/jobs/{ids[1]}").json()["state"] == "queued"
    workers = server.worker_pids()
    assert len(workers) == 1
    server.kill9()
    deadline = time.monotonic() + 10
    while any(pid_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(pid_alive(p) for p in workers), "a worker outlived its server"
    server.start()
    with server.client() as http:
        finals = [wait_final(http, job_id, timeout=180) for job_id in ids]
    assert [f["state"] for f in finals] == ["succeeded"] * 3, finals
    assert finals[0]["attempts"] == 2  # it was running when the server died
    assert finals[1]["attempts"] == finals[2]["attempts"] == 1


def test_a_killed_worker_is_replaced_and_its_job_retried_once(
    server_factory, job_files: JobFiles
) -> None:
    server = server_factory(workers=1).start()
    with server.client() as http:
        job_id = _post(http, job_files, **SLOW_JOB)
        wait_state(http, job_id, _running_in_stage)
        (first,) = server.worker_pids()
        os.kill(first, signal.SIGKILL)
        body = wait_final(http, job_id, timeout=180)
        assert body["state"] == "succeeded" and body["attempts"] == 2, body
        (second,) = server.worker_pids()
        assert second != first

        # a job whose worker dies on both attempts fails with a clear code
        job_id = _post(http, job_files, **SLOW_JOB)
        for attempt in (1, 2):
            wait_state(
                http,
                job_id,
                lambda b, n=attempt: _running_in_stage(b) and b["attempts"] == n,
                timeout=90,
            )
            (pid,) = server.worker_pids()
            os.kill(pid, signal.SIGKILL)
            while pid in server.worker_pids():  # until the dispatcher has seen it die
                time.sleep(0.1)
        body = wait_final(http, job_id, timeout=60)
        assert body["state"] == "failed", body
        assert body["error"]["code"] == "worker_died", body
        assert "died" in body["error"]["message"]
        server.wait_until(ready=True, timeout=60)
        assert http.get("/healthz").status_code == 200


def test_a_job_past_its_time_limit_fails_and_expires(server_factory, job_files: JobFiles) -> None:
    # 0.5 s: the slow job (localization and the ensemble) runs about 3.8 s here
    # and about 2 s on a faster machine; localization alone is above 0.5 s
    server = server_factory(workers=1, args=("--job-timeout", "0.5", "--retention", "4")).start()
    with server.client() as http:
        slow = _post(http, job_files, **SLOW_JOB)
        body = wait_final(http, slow, timeout=60)
        assert body["state"] == "failed" and body["error"]["code"] == "timeout", body
        assert "time limit of 0.5 s" in body["error"]["message"]
        server.wait_until(ready=True, timeout=60)  # the worker was replaced
        _wait_deleted(http, server, slow)


def test_a_finished_job_is_deleted_after_the_retention_time(
    server_factory, job_files: JobFiles
) -> None:
    server = server_factory(workers=1, args=("--retention", "4")).start()
    with server.client() as http:
        fast = _post(http, job_files, occluder=OCCLUDER)
        body = wait_final(http, fast, timeout=60)
        assert body["state"] == "succeeded", (body["error"], body["timings"])
        assert (server.data_dir / "jobs" / fast).is_dir()
        _wait_deleted(http, server, fast)


def _wait_deleted(http, server, job_id: str) -> None:
    """Until the job answers 404 (within 20 s), then check its folder is gone."""
    deadline = time.monotonic() + 20
    while http.get(f"/v1/jobs/{job_id}").status_code != 404:
        assert time.monotonic() < deadline, "the finished job was never deleted"
        time.sleep(0.3)
    assert not (server.data_dir / "jobs" / job_id).exists()


@pytest.mark.parametrize("source", ["env", "file"])
def test_api_keys(server_factory, job_files: JobFiles, tmp_path, source: str) -> None:
    if source == "env":
        server = server_factory(env={"PERISCOPE_API_KEYS": "k-one, k-two"})
    else:
        keys = tmp_path / "keys"
        keys.write_text("# keys\nk-one\nk-two\n")
        server = server_factory(args=("--api-key-file", str(keys)))
    server.start()
    data, upload = submit_form(job_files, occluder=OCCLUDER)
    with server.client() as http:
        for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "k-one"}):
            for method, path in (("GET", "/v1/jobs"), ("POST", "/v1/jobs")):
                kw = {"data": data, "files": upload} if method == "POST" else {}
                r = http.request(method, path, headers=headers, **kw)
                assert r.status_code == 401, (headers, r.text)
                assert r.json()["code"] == "unauthorized"
                assert r.headers["www-authenticate"] == "Bearer"
        assert http.get("/healthz").status_code == 200
        good = {"Authorization": "Bearer k-two"}
        r = http.post("/v1/jobs", data=data, files=upload, headers=good)
        assert r.status_code == 202, r.text
        r = http.get(f"/v1/jobs/{r.json()['id']}", headers=good)
        assert r.status_code == 200
