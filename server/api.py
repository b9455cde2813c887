"""The ``/v1`` routes: submit, inspect, list, download and cancel jobs.

A submission is validated completely before it is accepted: the form's
fields, the limits, the setup (parsed, meshes resolved) and every capture
file (read by :func:`~periscope.engine.capture.ingest.load_capture`, exactly as the
worker will read it: camera raw, TIFF, PNG and MAT files in ingestion's
isolated, resource-limited decoder process, with the service's pixel cap).
Only then is the job recorded and ``202`` answered; from that moment it
reaches exactly one final state.

Validation runs on its own threads (``max_validations`` of them, apart from
the threads that serve downloads); a submission that finds them all busy is
answered ``429 busy``. Each validation has one deadline
(``validation_timeout``, then ``422 validation_timeout``) and is stopped,
its decoder process killed, when the deadline passes or the client goes
away. A repeated ``Idempotency-Key`` of the same key holder returns the
job it made, and with API keys each key sees only its own jobs (an admin key
sees all). A submission that would take the data folder past
``max_data_bytes`` is answered ``507 insufficient_storage``.
"""

from __future__ import annotations

import logging
import re
import shutil
import uuid
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from periscope.engine.model.setup import list_presets, load_setup
from periscope.server.auth import Caller, caller_of, require_key
from periscope.server.config import ServiceConfig
from periscope.server.errors import ApiError
from periscope.server.jobs_store import JobRecord, JobStore
from periscope.server.limits import data_usage
from periscope.server.models import ErrorBody, Job, JobList, Preset, Presets
from periscope.server.submission import (
    busy_error,
    drain,
    idempotency_key,
    read_form,
    storage_full_error,
    validate,
)
from periscope.server.uploads import (
    check_preset,
)
from periscope.server.views import RESULT_FILES, job_view
from periscope.server.workers import WorkerPool
from starlette.concurrency import run_in_threadpool

log = logging.getLogger("periscope.server")

router = APIRouter(prefix="/v1", dependencies=[Depends(require_key)])

#: Seconds a client is asked to wait after ``429``.
RETRY_AFTER = 5
_ID = re.compile(r"[0-9a-f]{32}")

_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": text}
    for status, text in {
        401: "missing or wrong API key",
        404: "no such job",
        409: "the job has no files (yet)",
        403: "a state change from a foreign Origin",
        413: "over a limit: body bytes, pixels, frames, files, form fields, mesh size",
        415: "not multipart/form-data",
        422: "a bad setup, capture or option, or a validation past its deadline",
        429: "the queue is full, or every validation slot busy (see Retry-After)",
        507: "the data folder is full",
    }.items()
}

_SUBMIT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["captures"],
                    "properties": {
                        "captures": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "capture file(s): one photo or a burst",
                        },
                        "flat_field": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "optional flat field: capture(s) of the bare, "
                            "evenly lit wall from the same camera position; the capture is "
                            "divided by it (wall albedo, vignetting)",
                        },
                        "setup": {
                            "type": "string",
                            "format": "binary",
                            "description": "setup TOML file (or give preset)",
                        },
                        "preset": {"type": "string", "description": "built-in setup name"},
                        "meshes": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "OBJ files the setup refers to by name",
                        },
                        "occluder": {
                            "type": "string",
                            "description": "known anchor position x,y,z (m); skips localization",
                        },
                        "ensemble": {"type": "string", "enum": ["true", "false"]},
                        "lambda": {"type": "string", "description": "TV weight, >= 0"},
                        "difference_scale": {
                            "type": "string",
                            "description": "smoothing of the vertical difference, wall "
                            "rows, >= 0 (0: the paper's difference; default: from the "
                            "setup's patch shadow)",
                        },
                    },
                }
            }
        },
    }
}


def _config(request: Request) -> ServiceConfig:
    return request.app.state.config


def _store(request: Request) -> JobStore:
    return request.app.state.store


def _pool(request: Request) -> WorkerPool:
    return request.app.state.pool


def _queue_full(config: ServiceConfig) -> ApiError:
    return ApiError(
        429,
        "queue_full",
        f"{config.max_queued} jobs are queued or running; try again later",
        headers={"Retry-After": str(RETRY_AFTER)},
    )


def _record(request: Request, job_id: str) -> JobRecord:
    """The job, if it exists and the caller may see it (else ``404``, alike)."""
    record = _store(request).get(job_id) if _ID.fullmatch(job_id) else None
    if record is None or not caller_of(request).may_see(record.owner):
        raise ApiError(404, "not_found", f"no job {job_id[:40]}")
    return record


# ------------------------------------------------------------------ submit


def _accepted(record: JobRecord) -> JSONResponse:
    body = job_view(record).model_dump(mode="json")
    return JSONResponse(body, status_code=202, headers={"Location": f"/v1/jobs/{record.id}"})


@router.post(
    "/jobs",
    status_code=202,
    response_model=Job,
    responses=_ERRORS,
    openapi_extra=_SUBMIT_BODY,
    summary="Submit a job",
)
async def submit_job(request: Request) -> Response:
    """Upload capture file(s) and a setup; answers ``202`` once the job is queued.

    With an ``Idempotency-Key`` header, a repeated submission (same key, same
    API key) returns the job the first one made, as long as it is kept.
    """
    config, store = _config(request), _store(request)
    caller: Caller = caller_of(request)
    content_type = request.headers.get("content-type", "")
    if not content_type.lower().startswith("multipart/form-data"):
        raise ApiError(
            415, "unsupported_media_type", "send the job as multipart/form-data (see /docs)"
        )
    idem = idempotency_key(request)
    if idem is not None:
        earlier = store.by_idempotency_key(caller.owner, idem)
        if earlier is not None:
            await drain(request)
            return _accepted(earlier)
    if store.unfinished() >= config.max_queued:
        await drain(request)
        raise _queue_full(config)
    declared = int(request.headers.get("content-length") or 0)
    used = await run_in_threadpool(data_usage, config.data_dir)
    if used + declared > config.max_data_bytes:
        await drain(request)
        raise storage_full_error(config)
    state = request.app.state
    if state.validations >= config.max_validations:
        await drain(request)
        raise busy_error(config)
    job_id = uuid.uuid4().hex
    job_dir = config.jobs_dir / job_id
    validating = state.validating
    validating.add(job_id)
    try:
        form = await read_form(request, config)
        try:
            if state.validations >= config.max_validations:
                raise busy_error(config)
            state.validations += 1
            try:
                spec = await validate(request, form, config, job_dir)
            finally:
                state.validations -= 1
        except BaseException:
            shutil.rmtree(job_dir, ignore_errors=True)
            raise
        finally:
            await form.close()
        outcome = store.insert(
            job_id, spec, max_unfinished=config.max_queued, owner=caller.owner, idem=idem
        )
    finally:
        validating.discard(job_id)
    if outcome != "queued":
        shutil.rmtree(job_dir, ignore_errors=True)
        earlier = store.by_idempotency_key(caller.owner, idem) if idem is not None else None
        if outcome == "duplicate" and earlier is not None:
            return _accepted(earlier)
        raise _queue_full(config)
    record = store.get(job_id)
    assert record is not None
    return _accepted(record)


# ------------------------------------------------------------------- read


@router.get("/jobs", response_model=JobList, responses=_ERRORS, summary="List jobs")
async def list_jobs(
    request: Request,
    limit: int = Query(20, ge=1, le=100, description="jobs per page"),
    before: str | None = Query(None, description="the previous page's 'next'"),
) -> JobList:
    """Jobs, newest first, a page at a time."""
    cursor: int | None = None
    if before is not None:
        if not before.isdigit() or len(before) > 18:
            raise ApiError(422, "invalid_request", "before: expected a cursor from 'next'")
        cursor = int(before)
    caller = caller_of(request)
    records = _store(request).page(
        limit=limit + 1, before=cursor, owner=caller.owner, every=caller.admin
    )
    page = records[:limit]
    more = len(records) > limit
    return JobList(
        jobs=[job_view(r) for r in page], next=str(page[-1].seq) if more and page else None
    )


@router.get("/jobs/{job_id}", response_model=Job, responses=_ERRORS, summary="A job's state")
async def get_job(request: Request, job_id: str) -> Job:
    """State, progress, timings and, for a failure, its code and message."""
    return job_view(_record(request, job_id))


def _result_file(request: Request, job_id: str, name: str, media_type: str) -> FileResponse:
    record = _record(request, job_id)
    if record.state != "succeeded":
        raise ApiError(409, "not_ready", f"job {job_id} is {record.state}, it has no files")
    path = _config(request).jobs_dir / job_id / "out" / name
    if not path.is_file():
        raise ApiError(404, "not_found", f"job {job_id} has no {name}")
    return FileResponse(path, media_type=media_type)


_FILE_RESPONSES: dict[int | str, dict[str, Any]] = {
    k: v for k, v in _ERRORS.items() if k in (401, 404, 409)
}


@router.get("/jobs/{job_id}/result", responses=_FILE_RESPONSES, summary="result.json")
async def get_result(request: Request, job_id: str) -> FileResponse:
    """The job's ``result.json`` (as ``periscope run`` writes it)."""
    return _result_file(request, job_id, RESULT_FILES["result"], "application/json")


@router.get("/jobs/{job_id}/scene.png", responses=_FILE_RESPONSES, summary="scene.png")
async def get_scene_png(request: Request, job_id: str) -> FileResponse:
    """The reconstruction as an 8-bit image."""
    return _result_file(request, job_id, "scene.png", "image/png")


@router.get("/jobs/{job_id}/scene.npy", responses=_FILE_RESPONSES, summary="scene.npy")
async def get_scene_npy(request: Request, job_id: str) -> FileResponse:
    """The reconstruction, float32 (rows, cols, 3), linear."""
    return _result_file(request, job_id, "scene.npy", "application/octet-stream")


@router.get("/jobs/{job_id}/report.png", responses=_FILE_RESPONSES, summary="report.png")
async def get_report_png(request: Request, job_id: str) -> FileResponse:
    """The report figure."""
    return _result_file(request, job_id, "report.png", "image/png")


@router.get("/jobs/{job_id}/measurement.png", responses=_FILE_RESPONSES, summary="measurement.png")
async def get_measurement_png(request: Request, job_id: str) -> FileResponse:
    """The measurement on the wall grid, as an image."""
    return _result_file(request, job_id, "measurement.png", "image/png")


# ----------------------------------------------------------------- delete


@router.delete(
    "/jobs/{job_id}",
    response_model=Job,
    responses={**_ERRORS, 204: {"description": "deleted"}},
    summary="Cancel or delete a job",
)
async def delete_job(request: Request, job_id: str) -> Response:
    """Cancel a queued or running job (``200``); delete a finished one with its files (``204``)."""
    record = _record(request, job_id)
    store = _store(request)
    if not record.final:
        if store.cancel(job_id):
            _pool(request).cancel(job_id)
        now = _record(request, job_id)  # cancelled, or it finished just before
        return JSONResponse(job_view(now).model_dump(mode="json"))
    shutil.rmtree(_config(request).jobs_dir / job_id, ignore_errors=True)
    store.delete(job_id)
    return Response(status_code=204)


@router.get("/presets", response_model=Presets, responses=_ERRORS, summary="Built-in setups")
async def presets(request: Request) -> Presets:
    """The preset names accepted in the field ``preset``."""
    out = []
    for name in list_presets():
        s = load_setup(check_preset(name))
        out.append(
            Preset(name=name, wall_shape=list(s.wall.shape), scene_shape=list(s.scene.shape))
        )
    return Presets(presets=out)
