"""``periscope bench throughput``: jobs per minute on a Dask cluster with 1, 2, … workers.

Simulated captures of one setup (small grids by default, so a run takes
about a minute) go through :func:`periscope.engine.distributed.job.submit_job`
as the service sends them, result files included. For each count of
workers k, the jobs are pinned to the first k workers of the cluster: one
job alone gives a job's wall time, then ``jobs`` jobs submitted at once give
jobs per minute. The baseline is one job run in this process
(:func:`periscope.engine.pipeline.run_job` and the same result files). Dask's task stream gives each
task's compute time; the scheduler's overhead per task is timed on empty
tasks, and the bytes a job moves are its pickled inputs, result and files.
From those the table states where one scheduler and a network link would
stop the jobs per minute growing with more workers on more machines.
"""

from __future__ import annotations

import os
import pickle
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from periscope.engine.bench.pipeline import default_schedule
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.model.setup import Setup
from periscope.engine.pipeline import JobOptions, run_job

#: Grids of the benchmark's job unless given: a job of a few seconds.
DEFAULT_WALL: tuple[int, int] = (32, 32)
DEFAULT_SCENE: tuple[int, int] = (10, 12)
#: Empty tasks timed for the scheduler's overhead per task.
OVERHEAD_TASKS = 200
#: A 1 Gbit/s link in bytes per second (the network ceiling's assumption).
LINK_BYTES_PER_S = 125e6


@dataclass
class ThroughputPoint:
    """The cluster's figures with ``workers`` workers."""

    workers: int
    jobs: int
    wall_s: float
    jobs_per_minute: float
    job_s: float
    speedup: float = 1.0
    vs_baseline: float = 1.0


@dataclass
class ThroughputResult:
    """What ``periscope bench throughput`` measured (its JSON)."""

    setup: str
    wall_shape: list[int]
    scene_shape: list[int]
    device: str
    jobs: int
    baseline_job_s: float
    error_mm: float
    points: list[ThroughputPoint] = field(default_factory=list)
    task_s: dict[str, float] = field(default_factory=dict)
    task_overhead_s: float = 0.0
    tasks_per_job: int = 3
    bytes_inputs: int = 0
    bytes_result: int = 0
    bytes_files: int = 0
    peak_rss_bytes: int = 0
    load_average: list[float] = field(default_factory=list)
    localize: bool = True

    @property
    def bytes_per_job(self) -> int:
        """Inputs scattered, the result handed to the rendering task, the files returned."""
        return self.bytes_inputs + self.bytes_result + self.bytes_files

    def to_dict(self) -> dict[str, Any]:
        """The JSON of ``--json``."""
        out = asdict(self)
        out["bytes_per_job"] = self.bytes_per_job
        out["link_bytes_per_s"] = LINK_BYTES_PER_S
        out["benchmark"] = "throughput"
        return out


def _noop(i: int) -> int:
    return i


def _wait_all(jobs: list[Any]) -> list[Any]:
    return [job.rendered.result() for job in jobs]


def bench_throughput(
    client: Any,
    setup: Setup,
    measurement: Measurement,
    *,
    jobs: int,
    worker_counts: list[int],
    truth: tuple[float, float, float],
    localize: bool = True,
    progress: Callable[[str, float], None] | None = None,
) -> ThroughputResult:
    """Measure jobs per minute and a job's wall time on 1, 2, … workers of ``client``'s cluster.

    Parameters
    ----------
    client : distributed.Client
    setup, measurement :
        The job (the same capture every time).
    jobs : int
        Jobs submitted at once per count of workers.
    worker_counts : list of int
        Counts of workers to measure (each at most the cluster's).
    truth : (x, y, z)
        The occluder's true position (the cluster job's error is reported).
    localize : bool
        Localize (else reconstruct at ``truth``).
    progress : callable, optional
        ``progress(label, fraction)``.
    """
    from distributed import get_task_stream
    from periscope.engine.distributed.job import render_task, submit_job
    from periscope.engine.distributed.plugin import device_description

    report = progress or (lambda label, fraction: None)
    addresses = sorted(client.nthreads())
    if not addresses or max(worker_counts) > len(addresses):
        raise InputError(
            f"the cluster has {len(addresses)} worker(s); --workers asks for {max(worker_counts)}"
        )
    options = JobOptions(schedule=default_schedule(True), occluder=None if localize else truth)
    load_before = os.getloadavg()[0]
    report("baseline", 0.0)
    render_task(run_job(setup, measurement, options))  # warm-up: kernels built, imports done
    t0 = time.perf_counter()
    render_task(run_job(setup, measurement, options))
    baseline_s = time.perf_counter() - t0
    report("warm-up", 0.0)
    warm = [
        submit_job(client, setup, measurement, options, render=True, workers=[a]) for a in addresses
    ]
    _wait_all(warm)
    probe = warm[0].result.result()
    error_mm = 1e3 * float(np.abs(np.subtract(probe.position, truth)).max())
    result = ThroughputResult(
        setup=setup.name,
        wall_shape=list(setup.wall.shape),
        scene_shape=list(setup.scene.shape),
        device=next(iter(client.run(device_description).values())),
        jobs=jobs,
        baseline_job_s=baseline_s,
        error_mm=error_mm,
        bytes_inputs=len(pickle.dumps(setup)) + len(pickle.dumps(measurement)),
        bytes_result=len(pickle.dumps(probe)),
        bytes_files=sum(len(v) for v in warm[0].rendered.result().files.values()),
        localize=localize,
    )
    stream: list[dict[str, Any]] = []
    for i, k in enumerate(worker_counts):
        pinned = addresses[:k]
        report(f"{k} worker(s)", i / len(worker_counts))
        t0 = time.perf_counter()
        _wait_all([submit_job(client, setup, measurement, options, render=True, workers=pinned)])
        job_s = time.perf_counter() - t0
        with get_task_stream(client=client) as ts:
            t0 = time.perf_counter()
            batch = [
                submit_job(client, setup, measurement, options, render=True, workers=pinned)
                for _ in range(jobs)
            ]
            _wait_all(batch)
            wall_s = time.perf_counter() - t0
        stream.extend(ts.data)
        result.points.append(ThroughputPoint(k, jobs, wall_s, 60.0 * jobs / wall_s, job_s))
    base = result.points[0].jobs_per_minute
    for point in result.points:
        point.speedup = point.jobs_per_minute / base
        point.vs_baseline = point.jobs_per_minute / (60.0 / baseline_s)
    result.task_s = _task_seconds(stream)
    report("overhead", 1.0)
    t0 = time.perf_counter()
    client.gather([client.submit(_noop, i, pure=False) for i in range(OVERHEAD_TASKS)])
    result.task_overhead_s = (time.perf_counter() - t0) / OVERHEAD_TASKS
    result.peak_rss_bytes = peak_rss_bytes()
    result.load_average = [load_before, os.getloadavg()[0]]
    return result


def _task_seconds(stream: list[dict[str, Any]]) -> dict[str, float]:
    """Median compute seconds of each kind of task (locate, complete, render)."""
    seconds: dict[str, list[float]] = {}
    for record in stream:
        key = str(record.get("key", ""))
        if not key.startswith("periscope-"):
            continue
        kind = key.split("-")[1]
        compute = [
            s["stop"] - s["start"]
            for s in record.get("startstops", ())
            if s.get("action") == "compute"
        ]
        if compute:
            seconds.setdefault(kind, []).append(sum(compute))
    return {k: statistics.median(v) for k, v in sorted(seconds.items())}
