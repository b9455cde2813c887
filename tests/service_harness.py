"""A real ``periscope serve`` on a loopback port, for the service tests.

No mocks: the server is the installed console command in its own process,
with real worker processes; tests talk to it over HTTP on 127.0.0.1 only.
Also the files the service tests share: a small setup, a simulated capture
of it (``.npy``, and a DNG burst of a camera whose sensor holds the wall
inside a ``[camera] crop``), and what ``periscope run`` / ``reconstruct``
make of them.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import SMALL_TOML, TRUE_POSITION, run_cli

#: The known occluder position as the form field takes it.
OCCLUDER = ",".join(str(v) for v in TRUE_POSITION)

#: Form fields that keep a job of the small setup running for seconds, for
#: tests that kill, cancel or time out a running job: localization and the
#: 49-position ensemble, about 3.8 s (localization alone is under 1 s).
SLOW_JOB = {"ensemble": "true"}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``periscope serve`` in a subprocess (its own session, so it can be killed cleanly)."""

    def __init__(
        self,
        data_dir: Path,
        *,
        workers: int = 1,
        args: tuple[str, ...] = (),
        env: dict[str, str] | None = None,
        port: int | None = None,
    ) -> None:
        self.data_dir = data_dir
        self.workers = workers
        self.args = args
        self.env = {**os.environ, **(env or {})}
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.log = data_dir.parent / f"{data_dir.name}-server.log"

    def start(self, *, ready: bool = True, timeout: float = 90.0) -> Server:
        """Start the server; wait until ``/readyz`` answers 200 (or only ``/healthz``)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "periscope", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--data-dir", str(self.data_dir)]
        cmd += ["--workers", str(self.workers), "--log-level", "warning", *self.args]
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
            )
        self.wait_until(ready=ready, timeout=timeout)
        return self

    def wait_until(self, *, ready: bool = True, timeout: float = 90.0) -> None:
        """Poll ``/readyz`` (or ``/healthz``) until it answers 200."""
        path = "/readyz" if ready else "/healthz"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc is not None and self.proc.poll() is None, self.log_text()
            try:
                if httpx.get(self.url + path, timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"server not {path} after {timeout} s:\n{self.log_text()}")

    def log_text(self) -> str:
        """The server's output so far."""
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def worker_pids(self) -> list[int]:
        """Pids of the worker processes (the server's ``spawn`` children)."""
        assert self.proc is not None
        return worker_pids_of(self.proc.pid)

    def kill9(self) -> None:
        """``kill -9`` the server process (not its workers: they must end by themselves)."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        """SIGTERM (a clean shutdown), SIGKILL if it lingers."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def client(self, **kwargs) -> httpx.Client:
        """An httpx client on the server."""
        return httpx.Client(base_url=self.url, timeout=60, **kwargs)


def worker_pids_of(server_pid: int) -> list[int]:
    """Children of ``server_pid`` started by multiprocessing's ``spawn`` (not its tracker)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == server_pid and b"spawn_main" in cmdline:
            out.append(int(entry.name))
    return sorted(out)


def pid_alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator:
    """Make servers in ``tmp_path``; every one is stopped at the end of the test."""
    made: list[Server] = []

    def make(name: str = "data", **kwargs) -> Server:
        server = Server(tmp_path / name, **kwargs)
        made.append(server)
        return server

    yield make
    for server in made:
        server.stop()


# ------------------------------------------------------------------ files


@dataclass(frozen=True)
class JobFiles:
    """A small setup, a capture of it, and the command line's outputs on them."""

    folder: Path
    setup: Path
    capture: Path
    run_out: Path  # periscope run
    reconstruct_out: Path  # periscope reconstruct --occluder TRUE_POSITION


@pytest.fixture(scope="session")
def job_files(tmp_path_factory) -> JobFiles:
    """Made once per test session (``periscope run`` costs a few seconds)."""
    from periscope.engine.model.setup import load_setup
    from periscope.engine.sim.scenes import builtin_scene
    from periscope.engine.sim.simulate import CaptureModel, simulate_capture

    folder = tmp_path_factory.mktemp("service-files")
    setup = folder / "small.toml"
    setup.write_text(SMALL_TOML)
    s = load_setup(setup)
    truth = builtin_scene("letters", s.scene.shape)
    y = simulate_capture(
        s, truth, TRUE_POSITION, model=CaptureModel(photons=1e6, ambient=0.2), seed=0
    )
    capture = folder / "wall.npy"
    np.save(capture, y)
    run_out, rec_out = folder / "run", folder / "reconstruct"
    proc = run_cli("run", str(capture), "--setup", str(setup), "--out", str(run_out), timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli(
        "reconstruct",
        str(capture),
        "--setup",
        str(setup),
        "--occluder",
        OCCLUDER,
        "--out",
        str(rec_out),
    )
    assert proc.returncode == 0, proc.stderr
    return JobFiles(folder, setup, capture, run_out, rec_out)


#: Margin of the raw burst's sensor around the wall, in colour pixels (2 × 2 sites).
RAW_MARGIN = 3


@dataclass(frozen=True)
class RawFiles:
    """A DNG burst of the small setup (a ``[camera] crop``) and ``periscope run`` on it."""

    folder: Path
    setup: Path
    frames: tuple[Path, ...]
    crop: tuple[int, int, int, int]
    run_out: Path  # periscope run on the burst


def raw_setup_text() -> tuple[str, tuple[int, int, int, int]]:
    """The small setup with a search box of ± 4 cm (as test_ingest_e2e) and a crop.

    Each wall cell is 2 × 2 colour pixels (4 × 4 sensor sites); the sensor
    has :data:`RAW_MARGIN` colour pixels of margin around the wall, which
    the crop ``(u0, v0, u1, v1)`` cuts off.
    """
    from periscope.engine.model.setup import load_setup_text

    text = (
        SMALL_TOML.replace("x = [0.1, 0.6]", "x = [0.43, 0.51]")
        .replace("y = [0.1, 0.6]", "y = [0.53, 0.61]")
        .replace("z = [0.0, 0.3]", "z = [0.17, 0.24]")
    )
    rows, cols = load_setup_text(text).wall.shape
    m = 2 * RAW_MARGIN
    crop = (m, m, m + 4 * cols, m + 4 * rows)
    return text + f"\n[camera]\ncrop = {list(crop)}\n", crop


def write_raw_burst(
    folder: Path, text: str, *, exposures=(0.1, 0.2, 0.3), seed: int = 1, **dng
) -> list[Path]:
    """DNGs of the simulated small setup: black level 512, Poisson and read noise."""
    from periscope.engine.model.setup import load_setup_text
    from periscope.engine.sim.scenes import builtin_scene
    from periscope.engine.sim.simulate import CaptureModel, simulate_capture
    from rawfiles import mosaic_from_planes, write_dng

    s = load_setup_text(text)
    truth = builtin_scene("letters", s.scene.shape)
    wall = simulate_capture(
        s, truth, TRUE_POSITION, model=CaptureModel(photons=np.inf, ambient=0.2)
    ).astype(np.float64)
    planes = np.repeat(np.repeat(wall, 2, axis=0), 2, axis=1)
    margin = ((RAW_MARGIN, RAW_MARGIN), (RAW_MARGIN, RAW_MARGIN), (0, 0))
    planes = np.pad(planes, margin, mode="edge")
    rate = 9000.0 / planes.max() / max(exposures)  # data numbers per second, brightest site
    rng = np.random.default_rng(seed)
    paths = []
    for i, exposure in enumerate(exposures):
        signal = mosaic_from_planes(planes * rate * exposure, "RGGB")
        dn = 512 + rng.poisson(signal) + rng.normal(0.0, 2.0, signal.shape)
        mosaic = np.clip(np.round(dn), 0, 16383).astype(np.uint16)
        path = folder / f"frame{i}.dng"
        write_dng(path, mosaic, black=(512,) * 4, exposure=exposure, **dng)
        paths.append(path)
    return paths


@pytest.fixture(scope="session")
def raw_files(tmp_path_factory) -> RawFiles:
    """A three-frame DNG burst and ``periscope run`` on it (made once per session)."""
    folder = tmp_path_factory.mktemp("service-raw")
    text, crop = raw_setup_text()
    setup = folder / "raw.toml"
    setup.write_text(text)
    frames = write_raw_burst(folder, text)
    run_out = folder / "run"
    argv = [*(str(f) for f in frames), "--setup", str(setup), "--out", str(run_out)]
    proc = run_cli("run", *argv, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return RawFiles(folder, setup, tuple(frames), crop, run_out)


def raw_upload(raw: RawFiles) -> list:
    """The ``files`` of a POST /v1/jobs with the DNG burst and its setup."""
    upload = [("captures", (f.name, f.read_bytes(), "image/x-adobe-dng")) for f in raw.frames]
    upload.append(("setup", (raw.setup.name, raw.setup.read_bytes(), "application/toml")))
    return upload


def submit_form(files: JobFiles, **fields: str) -> tuple[dict, list]:
    """(data, files) of a POST /v1/jobs with the small setup and capture."""
    upload = [
        ("captures", ("wall.npy", files.capture.read_bytes(), "application/octet-stream")),
        ("setup", ("small.toml", files.setup.read_bytes(), "application/toml")),
    ]
    return dict(fields), upload


def wait_final(http: httpx.Client, job_id: str, *, timeout: float = 120.0) -> dict:
    """Poll a job until it is final; its JSON."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        body = http.get(f"/v1/jobs/{job_id}").json()
        if body["state"] in ("succeeded", "failed", "cancelled"):
            return body
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} not final after {timeout} s: {body}")


def wait_state(http: httpx.Client, job_id: str, predicate, *, timeout: float = 60.0) -> dict:
    """Poll a job until ``predicate(json)``; its JSON."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        body = http.get(f"/v1/jobs/{job_id}").json()
        if predicate(body):
            return body
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} never reached the state wanted: {body}")


def wait_idle(http: httpx.Client, *, timeout: float = 120.0) -> None:
    """Wait until no job is queued or running."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        jobs = http.get("/v1/jobs", params={"limit": 100}).json()["jobs"]
        if all(j["state"] in ("succeeded", "failed", "cancelled") for j in jobs):
            return
        time.sleep(0.2)
    raise AssertionError("jobs still unfinished")


#: Limits of the shared server (small, so the limit tests stay small; as many
#: validation slots as queue places, so that eight submissions at once all
#: reach the queue).
SHARED_LIMITS = {
    "max_upload_bytes": 8 * 1024 * 1024,
    "max_pixels": 500_000,
    "max_frames": 4,
    "max_queued": 8,
    "max_validations": 8,
}


@pytest.fixture(scope="session")
def shared_server(tmp_path_factory) -> Iterator[Server]:
    """One server for the tests that need no special configuration: 2 workers."""
    args: list[str] = []
    for name, value in SHARED_LIMITS.items():
        args += ["--" + name.replace("_", "-"), str(value)]
    server = Server(tmp_path_factory.mktemp("shared") / "data", workers=2, args=tuple(args))
    server.start()
    yield server
    server.stop()
