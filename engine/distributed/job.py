"""One job as Dask tasks: localize, reconstruct, render the files.

The setup and the measurement are scattered once; three tasks follow, each
waiting on the one before (the stages are sequential)::

    scatter(setup, measurement) ─▶ locate ─▶ complete_job ─▶ render

``locate`` and ``complete_job`` are :func:`periscope.engine.pipeline.locate`
and :func:`~periscope.engine.pipeline.complete_job`, the two halves of
:func:`~periscope.engine.pipeline.run_job`, so a job on the cluster computes
exactly what a local run computes; with the ensemble, ``complete_job`` runs
its 48 shifted members as tasks of their own, in parallel. ``render`` writes the result files on the
worker and returns their bytes, so the caller needs no shared folder. A
worker that dies mid-task has the task run again on another one (Dask's
``allowed-failures``, then :class:`distributed.KilledWorker`).

Tasks report progress as events on the topic :data:`PROGRESS_TOPIC`
(``[tag, stage, fraction]``); :class:`ProgressRouter` hands them to the
caller's callback of that tag.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from numpy.typing import NDArray
from periscope.engine.capture.measurement import Measurement
from periscope.engine.inverse.ensemble import Mapper
from periscope.engine.model.setup import Setup
from periscope.engine.pipeline import JobOptions, JobResult, Located, ProgressFn

#: The event topic of progress messages.
PROGRESS_TOPIC = "periscope-progress"
#: Least time between two progress events of one task, seconds.
PROGRESS_INTERVAL = 0.25
#: The files :func:`render` returns, as ``periscope run`` writes them.
FILES = ("result.json", "scene.npy", "scene.png", "report.png", "measurement.png")


@dataclass(frozen=True)
class Rendered:
    """A job's files, made on a worker.

    Attributes
    ----------
    summary : dict
        ``result.json`` as plain JSON values.
    files : dict of str to bytes
        File name → contents (:data:`FILES`).
    """

    summary: dict[str, Any]
    files: dict[str, bytes]

    def write(self, folder: Path) -> None:
        """Write the files into ``folder`` (created)."""
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in self.files.items():
            (folder / name).write_bytes(data)


def _reporter(tag: str | None) -> ProgressFn | None:
    """A progress callback that sends rate-limited events from this worker."""
    if tag is None:
        return None
    from distributed import get_worker

    worker = get_worker()
    last_time, last_stage = 0.0, ""

    def report(stage: str, fraction: float) -> None:
        nonlocal last_time, last_stage
        now = time.monotonic()
        if stage != last_stage or now - last_time >= PROGRESS_INTERVAL or fraction >= 1:
            last_time, last_stage = now, stage
            worker.log_event(PROGRESS_TOPIC, [tag, stage, float(fraction)])

    return report


def locate_task(
    setup: Setup, measurement: Measurement, options: JobOptions, tag: str | None
) -> Located:
    """Task: :func:`periscope.engine.pipeline.locate`."""
    from periscope.engine.pipeline import locate

    return locate(setup, measurement, options, progress=_reporter(tag))


def complete_task(
    setup: Setup, measurement: Measurement, located: Located, options: JobOptions, tag: str | None
) -> JobResult:
    """Task: :func:`periscope.engine.pipeline.complete_job`.

    With the ensemble, its 48 shifted members run as tasks of their own
    (:func:`member_task`) on any worker while this one waits outside the
    worker's thread pool.
    """
    from periscope.engine.pipeline import complete_job

    report = _reporter(tag)
    mapper = _member_mapper(
        setup, measurement, located.position, report, scale=options.difference_scale
    )
    return complete_job(setup, measurement, located, options, progress=report, mapper=mapper)


def member_task(
    setup: Setup,
    measurement: Measurement,
    position: tuple[float, float, float],
    shift: tuple[int, int],
    lam: list[float],
    scale: float | None = None,
) -> NDArray:
    """Task: one member of the ensemble.

    :func:`~periscope.engine.inverse.ensemble.ensemble_member` on a worker.
    """
    from periscope.engine.inverse.ensemble import ensemble_member

    return ensemble_member(setup, measurement.data, position, shift, lam, scale=scale)


def _member_mapper(
    setup: Setup,
    measurement: Measurement,
    position: tuple[float, float, float],
    report: ProgressFn | None,
    *,
    scale: float | None = None,
) -> Mapper:
    """Run the ensemble's members as tasks from inside a task."""

    def mapper(shifts: list[tuple[int, int]], lam: list[float]) -> list[NDArray]:
        from distributed import wait, worker_client

        with worker_client() as client:
            setup_f, measurement_f = client.scatter([setup, measurement], hash=False)
            futures = [
                client.submit(
                    member_task, setup_f, measurement_f, position, s, lam, scale, pure=False
                )
                for s in shifts
            ]
            done = 0
            pending = set(futures)
            while pending:
                finished, pending = wait(list(pending), return_when="FIRST_COMPLETED")
                done += len(finished)
                if report is not None:
                    report("reconstruct", done / (len(shifts) + 1))
            return client.gather(futures)

    return mapper


def render_task(result: JobResult) -> Rendered:
    """Task: the job's files (``periscope run``'s four and ``measurement.png``)."""
    from periscope.engine.report import write_measurement_png, write_result

    with tempfile.TemporaryDirectory(prefix="periscope-render-") as tmp:
        folder = Path(tmp)
        write_result(result, folder)
        write_measurement_png(result.measurement, folder / "measurement.png")
        files = {name: (folder / name).read_bytes() for name in FILES}
    return Rendered(json.loads(files["result.json"]), files)


@dataclass
class SubmittedJob:
    """The futures of one job on the cluster.

    Attributes
    ----------
    tag : str
        Names the job's tasks and progress events.
    result : Future
        Of the :class:`~periscope.engine.pipeline.JobResult`.
    rendered : Future or None
        Of its :class:`Rendered` files (when asked for).
    futures : list of Future
        Every future of the job (to cancel or release it).
    """

    tag: str
    result: Any
    rendered: Any
    futures: list[Any]

    def cancel(self, client: Any) -> None:
        """Cancel every task of the job that has not run yet."""
        try:
            client.cancel(self.futures)
        except Exception:
            pass  # the client is closing or lost: nothing runs for it any more


def submit_job(
    client: Any,
    setup: Setup,
    measurement: Measurement,
    options: JobOptions | None = None,
    *,
    tag: str | None = None,
    render: bool = False,
    workers: list[str] | None = None,
) -> SubmittedJob:
    """Scatter the job's inputs and submit its tasks; returns at once.

    Parameters
    ----------
    client : distributed.Client
    setup, measurement, options :
        As :func:`periscope.engine.pipeline.run_job` takes them.
    tag : str, optional
        A name unique to this job (and attempt); made up when None.
    render : bool
        Also make the result files on a worker (:func:`render_task`).
    workers : list of str, optional
        Run only on these workers (addresses); any worker when None.
    """
    options = options or JobOptions()
    tag = tag or uuid.uuid4().hex
    where: dict[str, Any] = {}
    if workers is not None:
        where = {"workers": list(workers), "allow_other_workers": False}
    scatter_to = {"workers": list(workers)} if workers is not None else {}
    setup_f, measurement_f = client.scatter([setup, measurement], hash=False, **scatter_to)
    located = client.submit(
        locate_task, setup_f, measurement_f, options, tag, key=f"periscope-locate-{tag}", **where
    )
    result = client.submit(
        complete_task,
        setup_f,
        measurement_f,
        located,
        options,
        tag,
        key=f"periscope-complete-{tag}",
        **where,
    )
    futures = [setup_f, measurement_f, located, result]
    rendered = None
    if render:
        rendered = client.submit(render_task, result, key=f"periscope-render-{tag}", **where)
        futures.append(rendered)
    return SubmittedJob(tag, result, rendered, futures)


class ProgressRouter:
    """Hands the progress events of :data:`PROGRESS_TOPIC` to a callback per job tag.

    One subscription per client; callbacks run on the client's event-loop
    thread and must be quick.
    """

    def __init__(self, client: Any) -> None:
        self._lock = threading.Lock()
        self._callbacks: dict[str, ProgressFn] = {}
        client.subscribe_topic(PROGRESS_TOPIC, self._handle)

    def add(self, tag: str, callback: ProgressFn) -> None:
        """Send the events of ``tag`` to ``callback(stage, fraction)``."""
        with self._lock:
            self._callbacks[tag] = callback

    def remove(self, tag: str) -> None:
        """Stop sending the events of ``tag``."""
        with self._lock:
            self._callbacks.pop(tag, None)

    def _handle(self, event: tuple[float, Any]) -> None:
        _, message = event
        try:
            tag, stage, fraction = message
        except (TypeError, ValueError):
            return
        with self._lock:
            callback = self._callbacks.get(tag)
        if callback is not None:
            callback(str(stage), float(fraction))


def run_on_cluster(
    client: Any,
    setup: Setup,
    measurement: Measurement,
    options: JobOptions | None = None,
    *,
    progress: Callable[[str, float], None] | None = None,
) -> JobResult:
    """:func:`periscope.engine.pipeline.run_job` on the cluster of ``client``; waits."""
    router = ProgressRouter(client) if progress is not None else None
    job = submit_job(client, setup, measurement, options)
    if router is not None and progress is not None:
        router.add(job.tag, progress)
    try:
        return job.result.result()
    finally:
        if router is not None:
            router.remove(job.tag)
        job.cancel(client)
