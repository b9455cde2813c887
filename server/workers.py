"""The pool of worker processes and the dispatcher thread that drives it.

One thread in the server owns the workers: it hands queued jobs to idle
workers, turns their messages into state moves in the job table, and
watches for the three ways an attempt ends early —

* the worker process dies (killed, crashed, out of memory): the worker is
  replaced and the job queued again, once (``max_retries``); the next death
  fails it with code ``worker_died``;
* the job runs past ``job_timeout``: its worker is killed and replaced and
  the job fails with code ``timeout``;
* the job is cancelled: its worker is killed and replaced.

A job whose results cannot be published (moving its files, or recording the
move, raises) is failed with code ``internal_error``, and any job left
``running`` with no worker attempting it is failed the same way: every
attempt ends. Once a job is final its ``inputs`` folder is deleted (its
result files stay until the retention time).

It also deletes finished jobs older than ``retention`` with their folders,
and folders with no job record, unless a submission is being validated in
them (:class:`Validating`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

from periscope.server.config import ServiceConfig
from periscope.server.jobs_store import JobStore
from periscope.server.worker_main import main as worker_main

log = logging.getLogger("periscope.server")

#: How long the dispatcher sleeps waiting for messages, seconds.
TICK = 0.1
#: Pause before replacing a worker that died before it was ready, seconds.
RESTART_BACKOFF = 2.0


class Validating:
    """The job ids whose submission is being validated now (their folders are not orphans).

    An id is added before its folder is made and removed after its record is
    inserted (or its folder deleted), so the janitor, which looks here before
    it looks for the record, never deletes a folder that is in use.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ids: set[str] = set()

    def add(self, job_id: str) -> None:
        """Mark ``job_id``'s folder as in use."""
        with self._lock:
            self._ids.add(job_id)

    def discard(self, job_id: str) -> None:
        """Unmark it."""
        with self._lock:
            self._ids.discard(job_id)

    def __contains__(self, job_id: object) -> bool:
        with self._lock:
            return job_id in self._ids


@dataclass
class _Worker:
    process: BaseProcess
    conn: Connection
    ready: bool = False
    device: str | None = None
    job: tuple[str, int] | None = None  # (id, attempt)
    job_started: float = 0.0
    restart_at: float | None = None  # set once the process is found dead


class WorkerPool:
    """``config.workers`` worker processes fed from ``store``."""

    def __init__(
        self, config: ServiceConfig, store: JobStore, validating: Validating | None = None
    ) -> None:
        self.config = config
        self.store = store
        self.validating = validating if validating is not None else Validating()
        self._ctx = multiprocessing.get_context("spawn")
        self._workers: list[_Worker] = []
        self._lock = threading.Lock()
        self._cancels: set[str] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_janitor = 0.0
        self.last_error: str | None = None

    # --------------------------------------------------------- public

    def start(self) -> None:
        """Start the workers and the dispatcher thread."""
        for _ in range(self.config.workers):
            self._workers.append(self._spawn())
        self._thread = threading.Thread(target=self._run, name="dispatcher", daemon=True)
        self._thread.start()

    def stop(self, *, grace: float = 3.0) -> None:
        """Stop dispatching and end every worker (running attempts are re-run at next start)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            workers, self._workers = self._workers, []
        for w in workers:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + grace
        for w in workers:
            w.process.join(timeout=max(0.0, deadline - time.monotonic()))
            if w.process.is_alive():
                w.process.kill()
                w.process.join(timeout=2)
        for w in workers:
            if w.job is not None:
                self.store.requeue(w.job[0], w.job[1], failure=False)

    def cancel(self, job_id: str) -> None:
        """Stop the attempt running ``job_id``, if any (its state is already cancelled)."""
        with self._lock:
            self._cancels.add(job_id)

    def status(self) -> dict[str, Any]:
        """Workers, how many are ready and idle, the device, the last start error."""
        with self._lock:
            workers = [
                {
                    "pid": w.process.pid,
                    "ready": w.ready,
                    "busy": w.job is not None,
                }
                for w in self._workers
            ]
            device = next((w.device for w in self._workers if w.device), None)
        free = sum(1 for w in workers if w["ready"] and not w["busy"])
        return {"workers": workers, "free": free, "device": device, "error": self.last_error}

    # ------------------------------------------------------- internals

    def _spawn(self) -> _Worker:
        ours, theirs = self._ctx.Pipe(duplex=True)
        process = self._ctx.Process(
            target=worker_main,
            args=(theirs, os.getpid(), self.config.device),
            name="periscope-worker",
            # not daemonic: a worker starts a child of its own (ingestion's
            # isolated decoder), which daemonic processes may not. It still
            # ends with the server (PR_SET_PDEATHSIG, a parent watcher) and
            # stop() ends it on shutdown.
            daemon=False,
        )
        process.start()
        theirs.close()
        return _Worker(process, ours)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # the dispatcher must outlive any one bad job
                log.exception("dispatcher error")
                time.sleep(TICK)

    def _tick(self) -> None:
        self._handle_cancels()
        self._enforce_timeouts()
        self._replace_dead()
        self._fail_unattended()
        self._dispatch()
        self._janitor()
        with self._lock:
            alive = [w for w in self._workers if w.restart_at is None]
        waitables: list[Any] = [w.conn for w in alive] + [w.process.sentinel for w in alive]
        if not waitables:
            time.sleep(TICK)
            return
        for ready in wait(waitables, timeout=TICK):
            if isinstance(ready, Connection):
                self._receive(ready)

    def _worker_of(self, conn: Connection) -> _Worker | None:
        with self._lock:
            return next((w for w in self._workers if w.conn is conn), None)

    def _receive(self, conn: Connection) -> None:
        worker = self._worker_of(conn)
        if worker is None:
            return
        while True:
            try:
                if not conn.poll():
                    return
                message = conn.recv()
            except (EOFError, OSError):
                return  # the process is gone; _replace_dead handles it
            self._handle(worker, message)

    def _handle(self, worker: _Worker, message: tuple) -> None:
        kind = message[0]
        if kind == "ready":
            worker.ready = True
            worker.device = message[1].get("device")
            self.last_error = None
        elif kind == "broken":
            self.last_error = f"worker could not start: {message[1]}"
            log.error(self.last_error)
        elif kind == "progress":
            _, job_id, attempt, stage, fraction = message
            self.store.progress(job_id, attempt, stage, fraction)
        elif kind == "done":
            _, job_id, attempt, summary = message
            worker.job = None
            try:
                self._publish(job_id, attempt)
                if not self.store.finish(job_id, attempt, "succeeded", summary=summary):
                    shutil.rmtree(self._job_dir(job_id) / "out", ignore_errors=True)
            except Exception:
                log.exception("job %s: could not publish its results", job_id)
                self._fail_attempt(job_id, attempt, "could not store the job's results")
            self._drop_inputs(job_id)
        elif kind == "error":
            _, job_id, attempt, code, text = message
            worker.job = None
            self._fail_attempt(job_id, attempt, text, code=code)
            self._drop_inputs(job_id)

    def _fail_attempt(
        self, job_id: str, attempt: int, message: str, *, code: str = "internal_error"
    ) -> None:
        """Fail a running attempt; an error here is left to :meth:`_fail_unattended`."""
        try:
            self.store.finish(job_id, attempt, "failed", error_code=code, error_message=message)
            shutil.rmtree(self._job_dir(job_id) / f"attempt-{attempt}", ignore_errors=True)
        except Exception:
            log.exception("job %s: could not record its failure", job_id)

    def _fail_unattended(self) -> None:
        """Fail every ``running`` job no worker is attempting (its end was lost)."""
        held = {w.job for w in self._workers if w.job is not None}
        for record in self.store.running():
            if (record.id, record.attempts) in held:
                continue
            log.error("job %s: running with no worker; failing it", record.id)
            self._fail_attempt(record.id, record.attempts, "the job's attempt ended unrecorded")
            self._drop_inputs(record.id)

    def _drop_inputs(self, job_id: str) -> None:
        drop_inputs(self.config, self.store, job_id)

    def _job_dir(self, job_id: str) -> Path:
        return self.config.jobs_dir / job_id

    def _publish(self, job_id: str, attempt: int) -> None:
        publish(self.config, job_id, attempt)

    def _kill(self, worker: _Worker) -> None:
        worker.process.kill()
        worker.process.join(timeout=5)

    def _handle_cancels(self) -> None:
        with self._lock:
            cancels, self._cancels = self._cancels, set()
        if not cancels:
            return
        for w in list(self._workers):
            if w.job is not None and w.job[0] in cancels:
                w.job = None
                self._kill(w)
        for job_id in cancels:
            self._drop_inputs(job_id)

    def _enforce_timeouts(self) -> None:
        now = time.monotonic()
        for w in list(self._workers):
            if w.job is None or now - w.job_started <= self.config.job_timeout:
                continue
            job_id, attempt = w.job
            w.job = None
            self._kill(w)
            self.store.finish(
                job_id,
                attempt,
                "failed",
                error_code="timeout",
                error_message=f"the job ran past the time limit of {self.config.job_timeout:g} s",
            )
            shutil.rmtree(self._job_dir(job_id) / f"attempt-{attempt}", ignore_errors=True)
            self._drop_inputs(job_id)

    def _replace_dead(self) -> None:
        now = time.monotonic()
        for i, w in enumerate(list(self._workers)):
            if w.restart_at is None:
                if w.process.is_alive():
                    continue
                w.process.join(timeout=1)
                self._receive(w.conn)  # a result sent just before dying still counts
                if w.job is not None:
                    self._retry_or_fail(w)
                # a worker that died before it was ready is replaced after a pause
                w.restart_at = now + (0.0 if w.ready else RESTART_BACKOFF)
            if now >= w.restart_at:
                w.conn.close()
                with self._lock:
                    self._workers[i] = self._spawn()

    def _retry_or_fail(self, worker: _Worker) -> None:
        assert worker.job is not None
        job_id, attempt = worker.job
        worker.job = None
        shutil.rmtree(self._job_dir(job_id) / f"attempt-{attempt}", ignore_errors=True)
        record = self.store.get(job_id)
        if record is None or record.state != "running" or record.attempts != attempt:
            return
        exit_code = worker.process.exitcode
        if record.failures < self.config.max_retries:
            log.warning("worker died (exit %s) on job %s; retrying", exit_code, job_id)
            self.store.requeue(job_id, attempt, failure=True)
        else:
            self.store.finish(
                job_id,
                attempt,
                "failed",
                error_code="worker_died",
                error_message=f"the worker process died (exit code {exit_code}) on "
                f"{record.failures + 1} attempts",
            )
            self._drop_inputs(job_id)

    def _dispatch(self) -> None:
        for w in list(self._workers):
            if not w.ready or w.job is not None or not w.process.is_alive():
                continue
            record = self.store.claim()
            if record is None:
                return
            task = {
                "id": record.id,
                "attempt": record.attempts,
                "spec": record.spec,
                "dir": str(self._job_dir(record.id)),
                "max_pixels": self.config.max_pixels,
                "max_mesh_bytes": self.config.max_mesh_bytes,
                "max_triangles": self.config.max_triangles,
            }
            try:
                w.conn.send(task)
            except (OSError, ValueError):
                self.store.requeue(record.id, record.attempts, failure=False)
                continue
            w.job = (record.id, record.attempts)
            w.job_started = time.monotonic()

    def _janitor(self) -> None:
        now = time.monotonic()
        if now < self._next_janitor:
            return
        self._next_janitor = now + janitor_interval(self.config)
        clean_up(self.config, self.store, self.validating)


def janitor_interval(config: ServiceConfig) -> float:
    """Seconds between two runs of :func:`clean_up`."""
    return min(60.0, max(0.5, config.retention / 4))


def drop_inputs(config: ServiceConfig, store: JobStore, job_id: str) -> None:
    """Delete a final job's uploads (its results stay)."""
    record = store.get(job_id)
    if record is None or record.final:
        shutil.rmtree(config.jobs_dir / job_id / "inputs", ignore_errors=True)


def publish(config: ServiceConfig, job_id: str, attempt: int) -> None:
    """Move an attempt's files to ``out`` (replacing any earlier attempt's)."""
    job_dir = config.jobs_dir / job_id
    out = job_dir / "out"
    shutil.rmtree(out, ignore_errors=True)
    os.replace(job_dir / f"attempt-{attempt}", out)


def clean_up(config: ServiceConfig, store: JobStore, validating: Validating) -> None:
    """Delete expired jobs with their folders, orphan folders, and final jobs' uploads."""
    for job_id in store.expired(time.time() - config.retention):
        shutil.rmtree(config.jobs_dir / job_id, ignore_errors=True)
        store.delete(job_id)
    remove_orphans(config.jobs_dir, store, validating)
    for job_id in store.final_ids():
        if (config.jobs_dir / job_id / "inputs").exists():
            drop_inputs(config, store, job_id)


def remove_orphans(jobs_dir: Path, store: JobStore, validating: Validating) -> None:
    """Delete job folders that have no record (a submission cut short, a deleted job).

    A folder whose submission is being validated is in ``validating`` (looked
    at first: an id leaves it only after its record exists), whatever its age.
    """
    if not jobs_dir.is_dir():
        return
    for folder in jobs_dir.iterdir():
        if folder.name in validating:
            continue
        if store.get(folder.name) is None:
            shutil.rmtree(folder, ignore_errors=True)
