"""Job records as the API shows them (:class:`~periscope.server.models.Job`)."""

from __future__ import annotations

from datetime import UTC, datetime

from periscope.engine.progress import job_fraction
from periscope.server.jobs_store import JobRecord
from periscope.server.models import Job, JobError, Progress, Timings

#: Percent of a job's progress taken by ingesting its capture; the job's own
#: stages share the rest as the command line's progress bar does
#: (:func:`periscope.engine.progress.job_fraction`).
INGEST_PERCENT = 1.0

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
    fraction = min(max(record.fraction, 0.0), 1.0)
    if record.stage == "ingest":
        return round(INGEST_PERCENT * fraction, 1)
    localizes = record.spec["options"].get("occluder") is None
    # with the occluder given, reconstruction is the whole job after ingestion
    overall = job_fraction(record.stage, fraction) if localizes else fraction
    return round(INGEST_PERCENT + (100.0 - INGEST_PERCENT) * overall, 1)


def job_view(record: JobRecord, *, base: str = "/v1/jobs") -> Job:
    """The public view of one job."""
    path = f"{base}/{record.id}"
    summary = record.summary or {}
    uncertainty = summary.get("uncertainty") or {}
    setup = record.spec["setup"]
    timings = Timings(
        queued=None if record.started is None else record.started - record.created,
        running=None
        if record.started is None or record.finished is None
        else record.finished - record.started,
        stages=summary.get("timings", {}),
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
        occluder_position=summary.get("occluder_position"),
        occluder_sigma_cm=uncertainty.get("sigma_cm"),
        occluder_trusted=uncertainty.get("trusted"),
        warnings=[str(w) for w in summary.get("warnings", [])],
        links=links,
    )
