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
    error_message TEXT,
    owner TEXT,
    idem TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
"""

#: Columns added after the first release: name → declaration.
_ADDED = {"owner": "TEXT", "idem": "TEXT"}

_INDEXES = """
CREATE INDEX IF NOT EXISTS jobs_owner ON jobs (owner, seq);
CREATE UNIQUE INDEX IF NOT EXISTS jobs_idem ON jobs (COALESCE(owner, ''), idem)
    WHERE idem IS NOT NULL;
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
    owner : str or None
        SHA-256 of the API key that submitted it (None without keys).
    idem : str or None
        The submission's ``Idempotency-Key``.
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
    owner: str | None = None
    idem: str | None = None

    @property
    def final(self) -> bool:
        """Whether the job has reached a final state."""
        return self.state in FINAL_STATES


_COLUMNS = (
    "id, seq, state, created, started, finished, stage, fraction, attempts, failures, "
    "spec, summary, error_code, error_message, owner, idem"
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
        have = {row[1] for row in self._db.execute("PRAGMA table_info(jobs)")}
        for name, kind in _ADDED.items():
            if name not in have:
                self._db.execute(f"ALTER TABLE jobs ADD COLUMN {name} {kind}")
        self._db.executescript(_INDEXES)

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

    def page(
        self, *, limit: int, before: int | None = None, owner: str | None = None, every: bool = True
    ) -> list[JobRecord]:
        """Up to ``limit`` jobs, newest first, submitted before ``before`` (a ``seq``).

        Only those of ``owner`` unless ``every``.
        """
        clauses: list[str] = ["1"]
        args: list[int | str | None] = []
        if before is not None:
            clauses.append("seq < ?")
            args.append(before)
        if not every:
            clauses.append("owner IS ?")
            args.append(owner)
        where = " AND ".join(clauses)
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE {where} ORDER BY seq DESC LIMIT ?",
                (*args, limit),
            ).fetchall()
        return [_record(r) for r in rows]

    def by_idempotency_key(self, owner: str | None, idem: str) -> JobRecord | None:
        """The job ``owner`` submitted with ``Idempotency-Key: idem``, if it is still kept."""
        return self._one("COALESCE(owner, '') = ? AND idem = ?", (owner or "", idem))

    def final_ids(self) -> list[str]:
        """Ids of every job in a final state."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled')"
            ).fetchall()
        return [r[0] for r in rows]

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

    def insert(
        self,
        job_id: str,
        spec: dict[str, Any],
        *,
        max_unfinished: int,
        owner: str | None = None,
        idem: str | None = None,
    ) -> str:
        """Queue a new job unless ``max_unfinished`` jobs are already queued or running.

        Returns ``"queued"``; ``"full"`` when the queue is full; ``"duplicate"``
        when ``owner`` already has a job of the ``Idempotency-Key`` ``idem``.
        """
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                (n,) = self._db.execute(
                    "SELECT COUNT(*) FROM jobs WHERE state IN ('queued', 'running')"
                ).fetchone()
                if idem is not None:
                    dup = self._db.execute(
                        "SELECT 1 FROM jobs WHERE COALESCE(owner, '') = ? AND idem = ?",
                        (owner or "", idem),
                    ).fetchone()
                    if dup:
                        self._db.execute("ROLLBACK")
                        return "duplicate"
                if n >= max_unfinished:
                    self._db.execute("ROLLBACK")
                    return "full"
                self._db.execute(
                    "INSERT INTO jobs (id, state, created, spec, owner, idem) "
                    "VALUES (?, 'queued', ?, ?, ?, ?)",
                    (job_id, time.time(), json.dumps(spec), owner, idem),
                )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return "queued"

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

    def recover(self, *, max_retries: int) -> tuple[int, int]:
        """At start: the jobs a previous server left ``running`` (it died while they ran).

        Each counts as an attempt that died (``failures + 1``): one with
        ``failures`` already at ``max_retries`` fails with code
        ``worker_died``, the others are queued again. Returns (queued, failed).
        """
        now = time.time()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                failed = self._db.execute(
                    "UPDATE jobs SET state = 'failed', finished = ?, failures = failures + 1, "
                    "error_code = 'worker_died', error_message = 'the server stopped while the "
                    "job ran, on ' || (failures + 1) || ' attempts' "
                    "WHERE state = 'running' AND failures >= ?",
                    (now, max_retries),
                ).rowcount
                queued = self._db.execute(
                    "UPDATE jobs SET state = 'queued', started = NULL, stage = NULL, fraction = 0, "
                    "failures = failures + 1 WHERE state = 'running'"
                ).rowcount
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return queued, failed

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
