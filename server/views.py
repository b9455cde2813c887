"""Job records as the API shows them (:class:`~periscope.server.models.Job`)."""

from __future__ import annotations

from datetime import UTC, datetime

from periscope.engine.stages import STAGE_SHARES
from periscope.server.jobs_store import JobRecord
from periscope.server.models import Job, JobError, Progress, Timings

#: Overall progress (percent) covered by each stage of a job that localizes:
#: ingestion takes the first 1 %, the job's stages share the rest as the
#: command line's progress bar does (:data:`periscope.engine.stages.STAGE_SHARES`).
STAGE_SPANS = {
    "ingest": (0.0, 1.0),
    **{stage: (1.0 + 99.0 * lo, 1.0 + 99.0 * hi) for stage, (lo, hi) in STAGE_SHARES.items()},
}

#: The files of a succeeded job: link name → file in its ``out`` folder.
RESULT_FILES = {
    "result": "result.json",
    "scene_png": "scene.png",
    "scene_npy": "scene.npy",
    "report_png": "report.png",
    "measurement_png": "measurement.png",
}


def _iso(t: float | None) -> str | None:
    return None if t is None else datetime.fromtimestamp(t, UTC).isoformat()


def percent(record: JobRecord) -> float:
    """Overall progress 0-100 from the stage and the fraction within it."""
    if record.state == "succeeded":
        return 100.0
    if record.stage is None:
        return 0.0
    localizes = record.spec["options"].get("occluder") is None
    lo, hi = STAGE_SPANS.get(record.stage, (0.0, 100.0))
    if not localizes and record.stage == "reconstruct":
        lo, hi = 1.0, 100.0
    fraction = min(max(record.fraction, 0.0), 1.0)
    return round(lo + (hi - lo) * fraction, 1)


def job_view(record: JobRecord, *, base: str = "/v1/jobs") -> Job:
    """The public view of one job."""
    path = f"{base}/{record.id}"
    setup = record.spec["setup"]
    timings = Timings(
        queued=None if record.started is None else record.started - record.created,
        running=None
        if record.started is None or record.finished is None
        else record.finished - record.started,
        stages=(record.summary or {}).get("timings", {}),
    )
    error = (
        JobError(code=record.error_code, message=record.error_message or "")
        if record.error_code and record.state in ("failed", "cancelled")
        else None
    )
    links = {"self": path}
    if record.state == "succeeded":
        links |= {name: f"{path}/{file}" for name, file in RESULT_FILES.items()}
        links["result"] = f"{path}/result"
    return Job(
        id=record.id,
        state=record.state,
        created_at=_iso(record.created) or "",
        started_at=_iso(record.started),
        finished_at=_iso(record.finished),
        progress=Progress(stage=record.stage, fraction=record.fraction, percent=percent(record)),
        attempts=record.attempts,
        timings=timings,
        error=error,
        setup=setup.get("preset") or setup.get("name", "setup.toml"),
        captures=[c["name"] for c in record.spec["captures"]],
        options=record.spec["options"],
        occluder_position=(record.summary or {}).get("occluder_position"),
        links=links,
    )
