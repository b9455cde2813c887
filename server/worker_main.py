"""The body of one worker process (started with ``spawn`` by :mod:`.workers`).

A worker builds its own OpenCL context, says ``ready``, then runs the jobs
it is handed over its pipe, one at a time, through the same calls as
``periscope run``: :func:`~periscope.engine.capture.ingest.load_capture`,
:func:`~periscope.engine.pipeline.run_job`,
:func:`~periscope.engine.report.write_result`. It writes only into the
job's ``attempt-<n>`` folder and never touches the job table: the server
moves the job's state on the messages it sends.

Messages to the server: ``("ready", info)``, ``("broken", message)``,
``("progress", id, attempt, stage, fraction)``, ``("done", id, attempt,
summary)``, ``("error", id, attempt, code, message)``.

The worker ends itself when its parent goes away (``kill -9`` of the
server included), so a restarted server never races an orphan.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

#: Least time between two progress messages of one job, seconds.
PROGRESS_INTERVAL = 0.25


def _die_with_parent(parent_pid: int) -> None:
    try:  # Linux: the kernel sends SIGKILL when the parent dies
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.5)

    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _warm_up() -> None:
    """Import what every job needs (the report's matplotlib included) before ``ready``.

    A job's time limit is then for its work, not for the first job's
    imports, which take most of a second on a busy machine.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot
    import periscope.engine.capture.ingest
    import periscope.engine.pipeline
    import periscope.engine.report
    import periscope.server.limits
    import periscope.server.uploads  # noqa: F401


def main(conn: Connection, parent_pid: int, device: str | None) -> None:
    """Entry point of the worker process."""
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops workers itself
    try:
        from periscope.engine.model.opencl import get_state, select_device

        if device:
            select_device(device)
        state = get_state()
        state.queue.finish()
        _warm_up()

        conn.send(("ready", {"pid": os.getpid(), "device": state.describe()}))
    except Exception as exc:  # no usable OpenCL device: say so and stop
        conn.send(("broken", f"{type(exc).__name__}: {exc}"))
        return
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(run_task(task, conn))


def run_task(task: dict[str, Any], conn: Connection) -> tuple:
    """Run one job attempt; returns the final message for the server."""
    from periscope.engine.errors import InputError
    from periscope.engine.model.geometry import MeshLimits
    from periscope.engine.pipeline import run_job
    from periscope.engine.report import write_measurement_png, write_result
    from periscope.server.limits import decode_limits
    from periscope.server.uploads import (
        job_options,
        load_job_measurement,
        load_job_setup,
        public_text,
        with_user_names,
    )

    job_id, attempt, spec = task["id"], task["attempt"], task["spec"]
    job_dir = Path(task["dir"])
    work = job_dir / f"attempt-{attempt}"
    shutil.rmtree(work, ignore_errors=True)
    last_time, last_stage = 0.0, ""

    def progress(stage: str, fraction: float) -> None:
        nonlocal last_time, last_stage
        now = time.monotonic()
        if stage != last_stage or now - last_time >= PROGRESS_INTERVAL or fraction >= 1.0:
            last_time, last_stage = now, stage
            conn.send(("progress", job_id, attempt, stage, float(fraction)))

    try:
        inputs = job_dir / "inputs"
        meshes = MeshLimits(
            max_bytes=task.get("max_mesh_bytes", MeshLimits.max_bytes),
            max_triangles=task.get("max_triangles", MeshLimits.max_triangles),
        )
        setup = load_job_setup(spec, inputs, mesh_limits=meshes)
        progress("ingest", 0.0)
        limits = decode_limits(task["max_pixels"])
        captured = load_job_measurement(spec, inputs, setup, limits=limits)
        measurement = with_user_names(captured, spec)
        result = run_job(setup, measurement, job_options(spec), progress=progress)
        summary = write_result(result, work)
        write_measurement_png(measurement, work / "measurement.png")
    except InputError as exc:
        shutil.rmtree(work, ignore_errors=True)
        return ("error", job_id, attempt, "invalid_input", public_text(str(exc), spec))
    except Exception:
        # the details (paths, the exception's text) are for the server's log only
        print(f"periscope worker: job {job_id} attempt {attempt} failed:", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        shutil.rmtree(work, ignore_errors=True)
        message = "internal error while running the job (the server's log has the details)"
        return ("error", job_id, attempt, "internal_error", message)
    return ("done", job_id, attempt, brief_summary(summary))


def brief_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The fields of ``result.json`` the job record keeps, as plain JSON values."""
    brief = {
        k: summary[k] for k in ("occluder_position", "occluder_localized", "lambda", "timings")
    }
    uncertainty = summary.get("uncertainty") or {}
    brief["uncertainty"] = {k: uncertainty.get(k) for k in ("sigma_cm", "trusted")}
    brief["warnings"] = list(summary.get("warnings", []))
    return json.loads(json.dumps(brief, default=_plain))


def _plain(obj: Any) -> Any:
    return obj.item() if hasattr(obj, "item") else str(obj)
