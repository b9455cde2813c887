"""A real Dask cluster on loopback for the cluster tests: ``dask scheduler`` and workers.

The scheduler and each worker are the installed ``dask`` console command in
processes of their own sessions, on 127.0.0.1 and free ports, without
dashboards. :data:`SCHEDULER_COMMAND`, :func:`worker_command` and
:func:`api_arguments` are the invocations docker-compose.yml runs (its test
compares them), less the loopback address and port the tests add.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_harness import free_port

#: ``dask scheduler`` as the compose file runs it (the tests add --host and --port).
SCHEDULER_COMMAND = ("dask", "scheduler", "--no-dashboard")


def api_arguments(address: str) -> tuple[str, ...]:
    """What ``periscope serve`` adds to run on the cluster of ``address``."""
    return ("--scheduler", address)


def worker_command(address: str) -> tuple[str, ...]:
    """``dask worker`` as the compose file runs it (the tests add --host)."""
    return ("dask", "worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard")


def _console(name: str) -> str:
    """The console command ``name`` of this interpreter's environment."""
    return str(Path(sys.executable).parent / name)


class Cluster:
    """A scheduler and ``workers`` workers; :meth:`stop` ends them all."""

    def __init__(self, folder: Path, *, workers: int = 2) -> None:
        self.folder = folder
        self.n_workers = workers
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.scheduler: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        folder.mkdir(parents=True, exist_ok=True)

    def _spawn(self, argv: tuple[str, ...], log_name: str) -> subprocess.Popen:
        with (self.folder / log_name).open("ab") as log:
            return subprocess.Popen(
                [_console(argv[0]), *argv[1:]],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=self.folder,
                start_new_session=True,
            )

    def start_scheduler(self) -> None:
        """Start ``dask scheduler`` on the cluster's port."""
        argv = (*SCHEDULER_COMMAND, "--host", "127.0.0.1", "--port", str(self.port))
        self.scheduler = self._spawn(argv, "scheduler.log")

    def start_workers(self) -> None:
        """Start the workers (each a nanny and its worker process)."""
        self.workers = [
            self._spawn((*worker_command(self.address), "--host", "127.0.0.1"), f"worker{i}.log")
            for i in range(self.n_workers)
        ]

    def start(self, *, timeout: float = 60.0) -> Cluster:
        """Scheduler, then workers; waits until every worker has joined."""
        self.start_scheduler()
        self.start_workers()
        self.wait_for_workers(self.n_workers, timeout=timeout)
        return self

    def client(self):  # noqa: ANN201 (distributed.Client)
        """A client of the scheduler (close it after use)."""
        from distributed import Client

        return Client(self.address, timeout=10, set_as_default=False)

    def wait_for_workers(self, n: int, *, timeout: float = 60.0) -> None:
        """Until ``n`` workers are connected."""
        deadline = time.monotonic() + timeout
        while True:
            assert self.scheduler is not None and self.scheduler.poll() is None, self.logs()
            try:
                with self.client() as c:
                    c.wait_for_workers(n, timeout=max(1.0, deadline - time.monotonic()))
                return
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise AssertionError(f"{n} workers not up:\n{self.logs()}") from None
                time.sleep(0.5)

    def worker_pids(self) -> dict[str, int]:
        """Worker address → pid of its worker process (the nanny's child)."""
        with self.client() as c:
            return c.run(os.getpid)

    def stop_scheduler(self) -> None:
        """SIGTERM the scheduler and wait (its workers close themselves)."""
        assert self.scheduler is not None
        _end(self.scheduler)

    def stop(self) -> None:
        """End the workers and the scheduler."""
        for proc in self.workers:
            _end(proc)
        if self.scheduler is not None:
            _end(self.scheduler)

    def logs(self) -> str:
        """The processes' output so far."""
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
            for p in sorted(self.folder.glob("*.log"))
        )


def _end(proc: subprocess.Popen) -> None:
    """SIGTERM the process's session, SIGKILL if it lingers."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the session's leftovers, if any
    except ProcessLookupError:
        pass


@pytest.fixture(scope="module")
def cluster(tmp_path_factory) -> Iterator[Cluster]:
    """A scheduler and two workers, shared by a module's tests."""
    made = Cluster(tmp_path_factory.mktemp("cluster"), workers=2)
    try:
        made.start()
        yield made
    finally:
        made.stop()
