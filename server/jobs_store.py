"""Job records in SQLite: the one place a job's state lives.

States and the only moves between them::

    queued ──claim──▶ running ──finish──▶ succeeded | failed
      ▲                  │
      └──requeue─────────┘         queued | running ──cancel──▶ cancelled

A final state (``succeeded``, ``failed``, ``cancelled``) is never left. Each
move is one SQL statement guarded by the state it starts from (and, for a
running job, the attempt number), so a late message from a worker that was
already given up on cannot change a job twice. The database is in WAL mode:
a committed move survives the process being killed.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

FINAL_STATES = ("succeeded", "failed", "cancelled")
STATES = ("queued", "running", *FINAL_STATES)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    state TEXT NOT NULL,
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    stage TEXT,
    fraction REAL NOT NULL DEFAULT 0,
    attempts INTEGER NOT NULL DEFAULT 0,
    failures INTEGER NOT NULL DEFAULT 0,
    spec TEXT NOT NULL,
    summary TEXT,
    error_code TEXT,
    error_message TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
"""


@dataclass(frozen=True)
class JobRecord:
    """One row of the job table.

    Attributes
    ----------
    id : str
        32 hex digits.
    seq : int
        Submission order.
    state : str
        One of :data:`STATES`.
    created, started, finished : float or None
        Unix times.
    stage : str or None
        The pipeline stage last reported.
    fraction : float
        Progress within ``stage``, 0 … 1.
    attempts : int
        How many times the job was handed to a worker.
    failures : int
        How many of those ended with the worker process dying.
    spec : dict
        What to run (see :mod:`periscope.server.uploads`).
    summary : dict or None
        A few fields of ``result.json`` once succeeded.
    error_code, error_message : str or None
        Why it failed.
    """

    id: str
    seq: int
    state: str
    created: float
    started: float | None
    finished: float | None
    stage: str | None
    fraction: float
    attempts: int
    failures: int
    spec: dict[str, Any]
    summary: dict[str, Any] | None
    error_code: str | None
    error_message: str | None

    @property
    def final(self) -> bool:
        """Whether the job has reached a final state."""
        return self.state in FINAL_STATES


_COLUMNS = (
    "id, seq, state, created, started, finished, stage, fraction, attempts, failures, "
    "spec, summary, error_code, error_message"
)


def _record(row: tuple) -> JobRecord:
    values = list(row)
    values[10] = json.loads(values[10])
    values[11] = json.loads(values[11]) if values[11] is not None else None
    return JobRecord(*values)


class JobStore:
    """The job table of one data folder; safe to share between threads."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        """Close the database."""
        with self._lock:
            self._db.close()

    def _one(self, sql: str, args: tuple = ()) -> JobRecord | None:
        with self._lock:
            row = self._db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE {sql}", args).fetchone()
        return _record(row) if row else None

    def _change(self, sql: str, args: tuple) -> bool:
        with self._lock:
            return self._db.execute(sql, args).rowcount > 0

    # ------------------------------------------------------------ reading

    def get(self, job_id: str) -> JobRecord | None:
        """The job, or None."""
        return self._one("id = ?", (job_id,))

    def page(self, *, limit: int, before: int | None = None) -> list[JobRecord]:
        """Up to ``limit`` jobs, newest first, submitted before ``before`` (a ``seq``)."""
        where, args = ("seq < ?", (before, limit)) if before is not None else ("1", (limit,))
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE {where} ORDER BY seq DESC LIMIT ?", args
            ).fetchall()
        return [_record(r) for r in rows]

    def unfinished(self) -> int:
        """How many jobs are queued or running."""
        with self._lock:
            (n,) = self._db.execute(
                "SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running')"
            ).fetchone()
        return int(n)

    def running(self) -> list[JobRecord]:
        """The jobs in state ``running``."""
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE state = 'running' ORDER BY seq"
            ).fetchall()
        return [_record(r) for r in rows]

    def expired(self, before: float) -> list[str]:
        """Ids of the final jobs that finished before ``before``."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') "
                "AND finished < ?",
                (before,),
            ).fetchall()
        return [r[0] for r in rows]

    # ------------------------------------------------------------- moves

    def insert(self, job_id: str, spec: dict[str, Any], *, max_unfinished: int) -> bool:
        """Queue a new job unless ``max_unfinished`` jobs are already queued or running."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                (n,) = self._db.execute(
                    "SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running')"
                ).fetchone()
                if n >= max_unfinished:
                    self._db.execute("ROLLBACK")
                    return False
                self._db.execute(
                    "INSERT INTO jobs (id, state, created, spec) VALUES (?, 'queued', ?, ?)",
                    (job_id, time.time(), json.dumps(spec)),
                )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return True

    def claim(self) -> JobRecord | None:
        """Move the oldest queued job to ``running`` (attempts + 1) and return it."""
        with self._lock:
            row = self._db.execute(
                "UPDATE jobs SET state = 'running', started = ?, attempts = attempts + 1, "
                "stage = NULL, fraction = 0 WHERE seq = (SELECT MIN(seq) FROM jobs "
                f"WHERE state = 'queued') RETURNING {_COLUMNS}",
                (time.time(),),
            ).fetchone()
        return _record(row) if row else None

    def progress(self, job_id: str, attempt: int, stage: str, fraction: float) -> bool:
        """Record progress of a running attempt."""
        return self._change(
            "UPDATE jobs SET stage = ?, fraction = ? "
            "WHERE id = ? AND state = 'running' AND attempts = ?",
            (stage, float(fraction), job_id, attempt),
        )

    def finish(
        self,
        job_id: str,
        attempt: int,
        state: str,
        *,
        summary: dict[str, Any] | None = None,
        error_code: str | None = None,
        error_message: str | None = None,
    ) -> bool:
        """Move a running attempt to ``succeeded`` or ``failed``; False if it had moved on."""
        if state not in ("succeeded", "failed"):
            raise ValueError(f"not a finishing state: {state}")
        return self._change(
            "UPDATE jobs SET state = ?, finished = ?, summary = ?, error_code = ?, "
            "error_message = ?, fraction = CASE WHEN ? = 'succeeded' THEN 1 ELSE fraction END "
            "WHERE id = ? AND state = 'running' AND attempts = ?",
            (
                state,
                time.time(),
                json.dumps(summary) if summary is not None else None,
                error_code,
                error_message,
                state,
                job_id,
                attempt,
            ),
        )

    def requeue(self, job_id: str, attempt: int, *, failure: bool) -> bool:
        """Put a running attempt back in the queue (``failure``: its worker died)."""
        return self._change(
            "UPDATE jobs SET state = 'queued', started = NULL, stage = NULL, fraction = 0, "
            "failures = failures + ? WHERE id = ? AND state = 'running' AND attempts = ?",
            (int(failure), job_id, attempt),
        )

    def recover(self) -> int:
        """At start: every job left ``running`` by a previous server is queued again."""
        with self._lock:
            return self._db.execute(
                "UPDATE jobs SET state = 'queued', started = NULL, stage = NULL, fraction = 0 "
                "WHERE state = 'running'"
            ).rowcount

    def cancel(self, job_id: str) -> bool:
        """Cancel a queued or running job; False if it was not unfinished."""
        return self._change(
            "UPDATE jobs SET state = 'cancelled', finished = ?, error_code = 'cancelled', "
            "error_message = 'cancelled by request' "
            "WHERE id = ? AND state IN ('queued', 'running')",
            (time.time(), job_id),
        )

    def delete(self, job_id: str) -> bool:
        """Remove a job's record."""
        return self._change("DELETE FROM jobs WHERE id = ?", (job_id,))
