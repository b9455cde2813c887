"""The ``/v1`` routes: submit, inspect, list, download and cancel jobs.

A submission is validated completely before it is accepted: the form's
fields, the limits, the setup (parsed, meshes resolved) and every capture
file (read by :func:`~periscope.engine.capture.ingest.load_capture`, exactly as the
worker will read it: camera raw, TIFF, PNG and MAT files in ingestion's
isolated, resource-limited decoder process, with the service's pixel cap).
Only then is the job recorded and ``202`` answered; from that moment it
reaches exactly one final state.
"""

from __future__ import annotations

import re
import shutil
import uuid
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from periscope.engine.errors import InputError, LimitError, SetupError
from periscope.engine.model.setup import check_occluder_position, list_presets, load_setup
from periscope.server.auth import require_key
from periscope.server.config import ServiceConfig
from periscope.server.errors import ApiError
from periscope.server.jobs_store import JobStore
from periscope.server.limits import check_frames, check_pixels, decode_limits
from periscope.server.models import ErrorBody, Job, JobList, Preset, Presets
from periscope.server.uploads import (
    capture_file_name,
    capture_paths,
    check_preset,
    display_name,
    flat_field_file_name,
    flat_field_paths,
    load_job_measurement,
    load_job_setup,
    mesh_file_name,
    parse_options,
    user_names,
)
from periscope.server.views import RESULT_FILES, job_view
from periscope.server.workers import WorkerPool
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

router = APIRouter(prefix="/v1", dependencies=[Depends(require_key)])

FIELDS = ("captures", "flat_field", "setup", "preset", "meshes", "occluder", "ensemble", "lambda")
MAX_MESHES = 16
#: Largest non-file form field, bytes.
MAX_FIELD_BYTES = 64 * 1024
#: Seconds a client is asked to wait after ``429``.
RETRY_AFTER = 5
_ID = re.compile(r"[0-9a-f]{32}")

_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": text}
    for status, text in {
        401: "missing or wrong API key",
        404: "no such job",
        409: "the job has no files (yet)",
        413: "over a limit: body bytes, pixels, frames, files or form fields",
        415: "not multipart/form-data",
        422: "a bad setup, capture or option",
        429: "the queue is full (see Retry-After)",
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


def _record(request: Request, job_id: str):
    record = _store(request).get(job_id) if _ID.fullmatch(job_id) else None
    if record is None:
        raise ApiError(404, "not_found", f"no job {job_id[:40]}")
    return record


# ------------------------------------------------------------------ submit


def _text_field(form: FormData, name: str) -> str | None:
    values = form.getlist(name)
    if not values:
        return None
    if len(values) > 1 or not isinstance(values[0], str):
        raise ApiError(422, "invalid_option", f"{name}: expected one text value")
    return values[0]


def _files(form: FormData, name: str) -> list[UploadFile]:
    values = form.getlist(name)
    if any(not isinstance(v, UploadFile) for v in values):
        raise ApiError(422, "invalid_request", f"{name}: expected file uploads")
    return [v for v in values if isinstance(v, UploadFile)]


def _save(upload: UploadFile, path: Path) -> None:
    upload.file.seek(0)
    with path.open("wb") as fh:
        shutil.copyfileobj(upload.file, fh, length=1024 * 1024)


def _build_job(form: FormData, config: ServiceConfig, inputs: Path) -> dict[str, Any]:
    """Save the uploads under safe names and validate everything; returns the spec."""
    unknown = sorted(set(form.keys()) - set(FIELDS))
    if unknown:
        raise ApiError(422, "invalid_request", f"unknown field '{unknown[0][:40]}'")
    captures = _files(form, "captures")
    if not captures:
        raise ApiError(422, "invalid_request", "no capture: send one or more files in 'captures'")
    check_frames(len(captures), max_frames=config.max_frames)
    flats = _files(form, "flat_field")
    if flats:
        check_frames(len(flats), max_frames=config.max_frames)
    setup_files = _files(form, "setup")
    preset = _text_field(form, "preset")
    meshes = _files(form, "meshes")
    if len(meshes) > MAX_MESHES:
        raise ApiError(413, "too_many_files", f"more than {MAX_MESHES} meshes")
    if bool(setup_files) == (preset is not None):
        raise ApiError(
            422, "invalid_setup", "give the setup as a TOML file in 'setup' or a name in 'preset'"
        )
    if len(setup_files) > 1:
        raise ApiError(422, "invalid_setup", "setup: give one TOML file")
    try:
        options = parse_options(
            occluder=_text_field(form, "occluder"),
            ensemble=_text_field(form, "ensemble"),
            lam=_text_field(form, "lambda"),
        )
    except InputError as exc:
        raise ApiError(422, "invalid_option", str(exc)) from None

    inputs.mkdir(parents=True)
    spec: dict[str, Any] = {"captures": [], "options": options}
    for i, upload in enumerate(captures):
        name = capture_file_name(i, upload.filename)
        _save(upload, inputs / name)
        spec["captures"].append({"file": name, "name": display_name(upload.filename, name)})
    if flats:
        spec["flat_field"] = []
        for i, upload in enumerate(flats):
            name = flat_field_file_name(i, upload.filename)
            _save(upload, inputs / name)
            spec["flat_field"].append({"file": name, "name": display_name(upload.filename, name)})
    if preset is not None:
        spec["setup"] = {"preset": preset}
    else:
        mesh_map: dict[str, str] = {}
        for i, upload in enumerate(meshes):
            stored = mesh_file_name(i)
            _save(upload, inputs / stored)
            mesh_map[display_name(upload.filename, stored)] = stored
        _save(setup_files[0], inputs / "setup.toml")
        spec["setup"] = {
            "file": "setup.toml",
            "name": display_name(setup_files[0].filename, "setup.toml"),
            "meshes": mesh_map,
        }

    try:
        setup = load_job_setup(spec, inputs)
    except SetupError as exc:
        code = "unknown_preset" if preset is not None else "invalid_setup"
        raise ApiError(422, code, str(exc)) from None
    paths = capture_paths(spec, inputs) + flat_field_paths(spec, inputs)
    check_pixels(
        [Path(p) for p in paths],
        [c["name"] for c in [*spec["captures"], *spec.get("flat_field", [])]],
        max_pixels=config.max_pixels,
    )
    try:
        load_job_measurement(spec, inputs, setup, limits=decode_limits(config.max_pixels))
    except LimitError as exc:
        raise ApiError(413, "too_many_pixels", user_names(str(exc), spec)) from None
    except InputError as exc:
        raise ApiError(422, "invalid_capture", user_names(str(exc), spec)) from None
    if options["occluder"] is not None:
        try:
            check_occluder_position(setup, tuple(options["occluder"]))
        except InputError as exc:
            raise ApiError(422, "invalid_option", f"occluder: {exc}") from None
    return spec


#: The multipart parser's refusals (its message's start) → our status and code.
_FORM_LIMITS = {
    "Too many files": "too_many_files",
    "Too many fields": "too_many_fields",
    "Part exceeded": "too_large",
    "Field exceeded": "too_large",
}


async def _read_form(request: Request, config: ServiceConfig) -> FormData:
    """The submission's form, parsed within the limits.

    Starlette's parser answers every refusal ``400``; a limit is ``413``
    here, like the others, and a malformed body ``422``.
    """
    try:
        return await request.form(
            max_files=config.max_frames + MAX_MESHES + 1,
            max_fields=config.max_fields,
            max_part_size=MAX_FIELD_BYTES,
        )
    except StarletteHTTPException as exc:
        detail = str(exc.detail)
        for start, code in _FORM_LIMITS.items():
            if detail.startswith(start):
                raise ApiError(413, code, detail) from None
        raise ApiError(422, "invalid_request", f"malformed multipart body: {detail}") from None


@router.post(
    "/jobs",
    status_code=202,
    response_model=Job,
    responses=_ERRORS,
    openapi_extra=_SUBMIT_BODY,
    summary="Submit a job",
)
async def submit_job(request: Request) -> Response:
    """Upload capture file(s) and a setup; answers ``202`` once the job is queued."""
    config, store = _config(request), _store(request)
    content_type = request.headers.get("content-type", "")
    if not content_type.lower().startswith("multipart/form-data"):
        raise ApiError(
            415, "unsupported_media_type", "send the job as multipart/form-data (see /docs)"
        )
    if store.unfinished() >= config.max_queued:
        async for _chunk in request.stream():  # read it, so the client sees the answer
            pass
        raise _queue_full(config)
    job_id = uuid.uuid4().hex
    job_dir = config.jobs_dir / job_id
    form = await _read_form(request, config)
    try:
        spec = await run_in_threadpool(_build_job, form, config, job_dir / "inputs")
    except BaseException:
        shutil.rmtree(job_dir, ignore_errors=True)
        raise
    finally:
        await form.close()
    if not store.insert(job_id, spec, max_unfinished=config.max_queued):
        shutil.rmtree(job_dir, ignore_errors=True)
        raise _queue_full(config)
    record = store.get(job_id)
    assert record is not None
    body = job_view(record).model_dump(mode="json")
    return JSONResponse(body, status_code=202, headers={"Location": f"/v1/jobs/{job_id}"})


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
    records = _store(request).page(limit=limit + 1, before=cursor)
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
