"""Jobs on a Dask cluster (``periscope serve --scheduler tcp://HOST:PORT``).

The job table stays the record: the scheduler keeps nothing durable. One
monitor thread keeps a client of the scheduler (it connects again whenever
the scheduler stops answering), claims queued jobs while the cluster has
threads free and gives each to a driver thread, which ingests the job's
uploads here, scatters the setup and measurement, submits the job's tasks
(:mod:`periscope.engine.distributed.job`), waits, writes the files the
workers rendered into ``attempt-<n>`` and moves the job's state. An attempt
ends in one of these ways —

* the files arrive: the job succeeds;
* a worker dies mid-task: Dask runs the task again on another worker (and
  the driver scatters the inputs again when that worker held their only
  copy); a task that keeps killing workers (:class:`distributed.KilledWorker`)
  fails the job with ``worker_died``;
* the scheduler stops answering: ``/readyz`` answers ``503`` and the job
  goes back to the queue (not counted as a failure); it is submitted again
  once a scheduler answers at the address, so a job that got ``202`` is
  never lost;
* the job runs past ``job_timeout`` (``timeout``), is cancelled, or its
  input or the engine raises (``invalid_input``, ``internal_error``).

Every move is guarded by the attempt it starts from (:mod:`.jobs_store`),
so each job reaches exactly one final state.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from concurrent.futures import CancelledError
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from periscope.engine.errors import InputError
from periscope.server.config import ServiceConfig
from periscope.server.jobs_store import JobRecord, JobStore
from periscope.server.worker_main import brief_summary
from periscope.server.workers import (
    Validating,
    clean_up,
    drop_inputs,
    janitor_interval,
    publish,
)

log = logging.getLogger("periscope.server")

#: How often the monitor looks at the cluster and the queue, seconds.
TICK = 0.25
#: Seconds between two attempts to reach a scheduler that does not answer.
RECONNECT_EVERY = 1.0
#: Seconds a connection attempt (and a question to the scheduler) may take.
ASK_TIMEOUT = 3.0
#: Times a job is submitted again in one attempt when a dying worker took its inputs.
LOST_INPUT_RESUBMITS = 3


@dataclass
class _Driver:
    record: JobRecord
    epoch: int
    cancelled: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None


class ClusterPool:
    """Runs the jobs of ``store`` on the Dask cluster of ``config.scheduler``."""

    def __init__(
        self, config: ServiceConfig, store: JobStore, validating: Validating | None = None
    ) -> None:
        if config.scheduler is None:
            raise ValueError("ClusterPool needs config.scheduler")
        self.config = config
        self.store = store
        self.validating = validating if validating is not None else Validating()
        self._lock = threading.Lock()
        self._client: Any = None
        self._router: Any = None
        self._epoch = 0
        self._drivers: dict[str, _Driver] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reachable = False
        self._workers = 0
        self._threads = 0
        self._device: str | None = None
        self._next_connect = 0.0
        self._next_janitor = 0.0
        self.last_error: str | None = None

    # --------------------------------------------------------- public

    def start(self) -> None:
        """Start the monitor thread (it connects to the scheduler)."""
        from periscope.engine.distributed.cluster import quiet_dask_logs

        quiet_dask_logs()
        self._thread = threading.Thread(target=self._run, name="cluster-monitor", daemon=True)
        self._thread.start()

    def stop(self, *, grace: float = 3.0) -> None:
        """Stop; running attempts go back to the queue (run again at the next start)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            drivers = list(self._drivers.values())
        deadline = time.monotonic() + grace
        for d in drivers:
            if d.thread is not None:
                d.thread.join(timeout=max(0.0, deadline - time.monotonic()))
        for d in drivers:
            self.store.requeue(d.record.id, d.record.attempts, failure=False)
        self._drop_client()

    def cancel(self, job_id: str) -> None:
        """Stop the attempt running ``job_id``, if any (its state is already cancelled)."""
        with self._lock:
            driver = self._drivers.get(job_id)
        if driver is not None:
            driver.cancelled.set()

    def status(self) -> dict[str, Any]:
        """The cluster as ``/readyz`` reports it."""
        with self._lock:
            running = len(self._drivers)
            return {
                "scheduler": self.config.scheduler,
                "reachable": self._reachable,
                "workers": self._workers,
                "threads": self._threads,
                "running": running,
                "free": max(0, self._threads - running),
                "device": self._device,
                "error": self.last_error,
            }

    # ------------------------------------------------------- monitor

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # the monitor must outlive any one bad moment
                log.exception("cluster monitor error")
            self._stop.wait(TICK)

    def _tick(self) -> None:
        from periscope.engine.distributed.cluster import cluster_state

        now = time.monotonic()
        if now >= self._next_janitor:  # expiry runs whether or not a scheduler answers
            self._next_janitor = now + janitor_interval(self.config)
            clean_up(self.config, self.store, self.validating)
        if self._client is None and not self._connect():
            return
        state = cluster_state(self._client, timeout=ASK_TIMEOUT)
        if not state.reachable:
            self._lost()
            return
        with self._lock:
            self._reachable, self._workers, self._threads = True, state.workers, state.threads
            self.last_error = None if state.workers else "no Dask worker is connected"
        if state.workers and self._device is None:
            self._ask_device()
        self._dispatch()

    def _connect(self) -> bool:
        from periscope.engine.distributed.cluster import connect
        from periscope.engine.distributed.job import ProgressRouter

        now = time.monotonic()
        if now < self._next_connect:
            return False
        self._next_connect = now + RECONNECT_EVERY
        assert self.config.scheduler is not None
        try:
            client = connect(self.config.scheduler, device=self.config.device, timeout=ASK_TIMEOUT)
            router = ProgressRouter(client)
        except Exception as exc:
            with self._lock:
                self._reachable, self._workers, self._threads = False, 0, 0
                self.last_error = f"the Dask scheduler does not answer: {exc}"
            return False
        with self._lock:
            self._client, self._router = client, router
            self._epoch += 1
            held = set(self._drivers)
        # jobs left running by a lost scheduler (or a stopped service) are submitted again
        for record in self.store.running():
            if record.id not in held:
                log.warning("job %s: resubmitted to the cluster", record.id)
                self.store.requeue(record.id, record.attempts, failure=False)
        log.info("connected to the Dask scheduler at %s", self.config.scheduler)
        return True

    def _lost(self) -> None:
        log.warning("the Dask scheduler at %s stopped answering", self.config.scheduler)
        with self._lock:
            self._epoch += 1  # every driver of the old client gives its job back
            self._reachable, self._workers, self._threads = False, 0, 0
            self.last_error = f"the Dask scheduler at {self.config.scheduler} does not answer"
        self._drop_client()

    def _drop_client(self) -> None:
        with self._lock:
            client, self._client, self._router = self._client, None, None
            self._device = None
        if client is not None:
            try:
                client.close(timeout=ASK_TIMEOUT)
            except Exception:
                pass

    def _ask_device(self) -> None:
        from periscope.engine.distributed.plugin import device_description

        try:
            answers = self._client.run(device_description, callback_timeout=ASK_TIMEOUT)
        except Exception:
            return
        with self._lock:
            self._device = next(iter(answers.values()), None)

    def _dispatch(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                if len(self._drivers) >= self._threads:
                    return
                epoch, client, router = self._epoch, self._client, self._router
            record = self.store.claim()
            if record is None:
                return
            driver = _Driver(record, epoch)
            driver.thread = threading.Thread(
                target=self._drive,
                args=(driver, client, router),
                name=f"job-{record.id[:8]}",
                daemon=True,
            )
            with self._lock:
                self._drivers[record.id] = driver
            driver.thread.start()

    # -------------------------------------------------------- drivers

    def _job_dir(self, job_id: str) -> Path:
        return self.config.jobs_dir / job_id

    def _drive(self, driver: _Driver, client: Any, router: Any) -> None:
        record = driver.record
        try:
            self._attempt(driver, client, router)
        except Exception:
            if driver.epoch != self._epoch or client.status != "running":
                self._give_back(record)  # the scheduler went away while talking to it
            else:
                log.exception("job %s: driver error", record.id)
                self._fail(record, "internal_error", "internal error while running the job")
        finally:
            with self._lock:
                self._drivers.pop(record.id, None)
            drop_inputs(self.config, self.store, record.id)

    def _attempt(self, driver: _Driver, client: Any, router: Any) -> None:
        from periscope.engine.distributed.job import submit_job

        record = driver.record
        job_id, attempt, spec = record.id, record.attempts, record.spec
        started = time.monotonic()
        self.store.progress(job_id, attempt, "ingest", 0.0)
        try:
            setup, measurement, options = self._inputs(record)
        except InputError as exc:
            self._fail(record, "invalid_input", _public(str(exc), spec))
            return
        for round_ in range(1 + LOST_INPUT_RESUBMITS):
            tag = f"{job_id}-{attempt}-{round_}"
            router.add(tag, lambda stage, f: self.store.progress(job_id, attempt, stage, f))
            job = submit_job(client, setup, measurement, options, tag=tag, render=True)
            try:
                outcome = self._wait(driver, job, started)
            finally:
                router.remove(tag)
                job.cancel(client)
            if outcome != "inputs lost":
                return
            # the only worker holding the scattered inputs died: scatter them again
            log.warning("job %s: its inputs were lost with a worker; submitted again", job_id)
        self._fail(record, "worker_died", "Dask workers holding the job's inputs kept dying")

    def _wait(self, driver: _Driver, job: Any, started: float) -> str:
        """Wait for one submission of the job and record its end; what happened."""
        from distributed import KilledWorker

        record = driver.record
        job_id, attempt, spec = record.id, record.attempts, record.spec
        while not job.rendered.done():
            if driver.cancelled.is_set():
                return "cancelled"
            if self._stop.is_set():
                return "stopped"  # stop() puts it back in the queue
            if driver.epoch != self._epoch:
                self._give_back(record)
                return "cluster lost"
            if time.monotonic() - started > self.config.job_timeout:
                limit = f"{self.config.job_timeout:g} s"
                self._fail(record, "timeout", f"the job ran past the time limit of {limit}")
                return "timeout"
            time.sleep(0.05)
        try:
            rendered = job.rendered.result()
        except CancelledError:
            if driver.epoch == self._epoch and self._client is not None:
                return "inputs lost"
            self._give_back(record)  # the scheduler went away under it
            return "cluster lost"
        except KilledWorker as exc:
            self._fail(record, "worker_died", f"Dask workers died running the job ({exc})")
            return "failed"
        except InputError as exc:
            self._fail(record, "invalid_input", _public(str(exc), spec))
            return "failed"
        work = self._job_dir(job_id) / f"attempt-{attempt}"
        shutil.rmtree(work, ignore_errors=True)
        rendered.write(work)
        publish(self.config, job_id, attempt)
        if not self.store.finish(
            job_id, attempt, "succeeded", summary=brief_summary(rendered.summary)
        ):
            shutil.rmtree(self._job_dir(job_id) / "out", ignore_errors=True)
        return "succeeded"

    def _inputs(self, record: JobRecord) -> tuple[Any, Any, Any]:
        """The job's setup, measurement and options, read from its uploads."""
        from periscope.engine.model.geometry import MeshLimits
        from periscope.server.limits import decode_limits
        from periscope.server.uploads import (
            job_options,
            load_job_measurement,
            load_job_setup,
            with_user_names,
        )

        inputs = self._job_dir(record.id) / "inputs"
        limits = MeshLimits(
            max_bytes=self.config.max_mesh_bytes, max_triangles=self.config.max_triangles
        )
        setup = load_job_setup(record.spec, inputs, mesh_limits=limits)
        captured = load_job_measurement(
            record.spec, inputs, setup, limits=decode_limits(self.config.max_pixels)
        )
        return setup, with_user_names(captured, record.spec), job_options(record.spec)

    def _give_back(self, record: JobRecord) -> None:
        if self.store.requeue(record.id, record.attempts, failure=False):
            log.warning("job %s: the cluster was lost; queued again", record.id)

    def _fail(self, record: JobRecord, code: str, message: str) -> None:
        try:
            self.store.finish(
                record.id, record.attempts, "failed", error_code=code, error_message=message
            )
        except Exception:
            log.exception("job %s: could not record its failure", record.id)
        shutil.rmtree(self._job_dir(record.id) / f"attempt-{record.attempts}", ignore_errors=True)


def _public(text: str, spec: dict[str, Any]) -> str:
    from periscope.server.uploads import public_text

    return public_text(text, spec)
