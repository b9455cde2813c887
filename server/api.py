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

import asyncio
import logging
import re
import shutil
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from periscope.engine.errors import InputError, LimitError, SetupError, StoppedError
from periscope.engine.model.geometry import MeshLimits
from periscope.engine.model.setup import check_occluder_position, list_presets, load_setup
from periscope.server.auth import Caller, caller_of, require_key
from periscope.server.config import ServiceConfig
from periscope.server.errors import ApiError
from periscope.server.jobs_store import JobRecord, JobStore
from periscope.server.limits import check_frames, check_pixels, data_usage, decode_limits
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
    public_text,
)
from periscope.server.views import RESULT_FILES, job_view
from periscope.server.workers import WorkerPool
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("periscope.server")

router = APIRouter(prefix="/v1", dependencies=[Depends(require_key)])

FIELDS = ("captures", "flat_field", "setup", "preset", "meshes", "occluder", "ensemble", "lambda")
MAX_MESHES = 16
#: Largest non-file form field, bytes.
MAX_FIELD_BYTES = 64 * 1024
#: Seconds a client is asked to wait after ``429``.
RETRY_AFTER = 5
#: How often a validation's deadline and the client's connection are looked at, seconds.
WATCH_INTERVAL = 0.1
#: How long a stopped validation is waited for before its answer, seconds.
STOP_GRACE = 30.0
_ID = re.compile(r"[0-9a-f]{32}")
#: An ``Idempotency-Key``: 1 to 200 printable ASCII characters.
_IDEM = re.compile(r"[\x21-\x7e]{1,200}")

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


def _busy(config: ServiceConfig) -> ApiError:
    return ApiError(
        429,
        "busy",
        f"{config.max_validations} submissions are being validated; try again shortly",
        headers={"Retry-After": "1"},
    )


def _storage_full(config: ServiceConfig) -> ApiError:
    return ApiError(
        507,
        "insufficient_storage",
        f"the data folder is at its limit of {config.max_data_bytes} bytes; "
        "try again once finished jobs are deleted",
    )


def _record(request: Request, job_id: str) -> JobRecord:
    """The job, if it exists and the caller may see it (else ``404``, alike)."""
    record = _store(request).get(job_id) if _ID.fullmatch(job_id) else None
    if record is None or not caller_of(request).may_see(record.owner):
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


def _build_job(
    form: FormData, config: ServiceConfig, inputs: Path, stop: Callable[[], str | None]
) -> dict[str, Any]:
    """Save the uploads under safe names and validate everything; returns the spec.

    ``stop`` is asked between the steps and by the decoder's watch; a reason
    ends the validation with :class:`StoppedError`.
    """

    def check_stop() -> None:
        why = stop()
        if why:
            raise StoppedError(why)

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
    check_stop()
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

    if data_usage(config.data_dir) > config.max_data_bytes:
        raise _storage_full(config)
    check_stop()
    try:
        setup = load_job_setup(spec, inputs, mesh_limits=mesh_limits(config))
    except LimitError as exc:
        code = "too_many_triangles" if exc.limit == "triangles" else "too_large"
        raise ApiError(413, code, public_text(str(exc), spec)) from None
    except SetupError as exc:
        code = "unknown_preset" if preset is not None else "invalid_setup"
        raise ApiError(422, code, public_text(str(exc), spec)) from None
    check_stop()
    paths = capture_paths(spec, inputs) + flat_field_paths(spec, inputs)
    check_pixels(
        [Path(p) for p in paths],
        [c["name"] for c in [*spec["captures"], *spec.get("flat_field", [])]],
        max_pixels=config.max_pixels,
    )
    check_stop()
    try:
        load_job_measurement(
            spec, inputs, setup, limits=decode_limits(config.max_pixels), stop=stop
        )
    except LimitError as exc:
        raise ApiError(413, "too_many_pixels", public_text(str(exc), spec)) from None
    except InputError as exc:
        raise ApiError(422, "invalid_capture", public_text(str(exc), spec)) from None
    if options["occluder"] is not None:
        try:
            check_occluder_position(setup, tuple(options["occluder"]))
        except InputError as exc:
            raise ApiError(422, "invalid_option", f"occluder: {exc}") from None
    return spec


def mesh_limits(config: ServiceConfig) -> MeshLimits:
    """The mesh limits of the service (``--max-mesh-bytes``, ``--max-triangles``)."""
    return MeshLimits(max_bytes=config.max_mesh_bytes, max_triangles=config.max_triangles)


def max_files(config: ServiceConfig) -> int:
    """Most file parts of one submission: captures and flat field (each up to
    ``max_frames``), the meshes and the setup."""
    return 2 * config.max_frames + MAX_MESHES + 1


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
            max_files=max_files(config),
            max_fields=config.max_fields,
            max_part_size=MAX_FIELD_BYTES,
        )
    except StarletteHTTPException as exc:
        detail = str(exc.detail)
        for start, code in _FORM_LIMITS.items():
            if detail.startswith(start):
                raise ApiError(413, code, detail) from None
        raise ApiError(422, "invalid_request", f"malformed multipart body: {detail}") from None


async def _drain(request: Request) -> None:
    """Read the rest of the body, so that the client sees the answer."""
    async for _chunk in request.stream():
        pass


def _idempotency_key(request: Request) -> str | None:
    value = request.headers.get("idempotency-key")
    if value is None:
        return None
    if not _IDEM.fullmatch(value):
        raise ApiError(
            422, "invalid_request", "Idempotency-Key: expected 1 to 200 printable characters"
        )
    return value


def _accepted(record: JobRecord) -> JSONResponse:
    body = job_view(record).model_dump(mode="json")
    return JSONResponse(body, status_code=202, headers={"Location": f"/v1/jobs/{record.id}"})


class _Stopper:
    """Why a validation should stop (None while it should go on); shared with its thread."""

    def __init__(self) -> None:
        self._why: str | None = None
        self._lock = threading.Lock()

    def stop(self, why: str) -> None:
        with self._lock:
            self._why = self._why or why

    def __call__(self) -> str | None:
        with self._lock:
            return self._why


async def _validate(
    request: Request, form: FormData, config: ServiceConfig, job_dir: Path
) -> dict[str, Any]:
    """Run :func:`_build_job` on the validation threads, within the deadline.

    The client's connection is watched meanwhile; the deadline or a
    disconnect stops the validation (its decoder process is killed).
    """
    loop = asyncio.get_running_loop()
    executor = request.app.state.validation_executor
    stopper = _Stopper()
    future = loop.run_in_executor(executor, _build_job, form, config, job_dir / "inputs", stopper)
    deadline = loop.time() + config.validation_timeout
    while not future.done():
        await asyncio.wait({future}, timeout=WATCH_INTERVAL)
        if future.done():
            break
        if loop.time() > deadline:
            stopper.stop("deadline")
        elif await request.is_disconnected():
            stopper.stop("disconnect")
        if stopper() is not None:
            await asyncio.wait({future}, timeout=STOP_GRACE)
            break
    future.add_done_callback(lambda f: f.cancelled() or f.exception())
    why = stopper()
    if why == "deadline":
        raise ApiError(
            422,
            "validation_timeout",
            f"validating the submission took longer than the limit of "
            f"{config.validation_timeout:g} s (validation_timeout)",
        )
    if why == "disconnect":
        log.warning("submission %s: the client went away; validation stopped", job_dir.name)
        raise ApiError(400, "client_gone", "the client closed the connection")
    return future.result()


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
    idem = _idempotency_key(request)
    if idem is not None:
        earlier = store.by_idempotency_key(caller.owner, idem)
        if earlier is not None:
            await _drain(request)
            return _accepted(earlier)
    if store.unfinished() >= config.max_queued:
        await _drain(request)
        raise _queue_full(config)
    declared = int(request.headers.get("content-length") or 0)
    used = await run_in_threadpool(data_usage, config.data_dir)
    if used + declared > config.max_data_bytes:
        await _drain(request)
        raise _storage_full(config)
    state = request.app.state
    if state.validations >= config.max_validations:
        await _drain(request)
        raise _busy(config)
    job_id = uuid.uuid4().hex
    job_dir = config.jobs_dir / job_id
    validating = state.validating
    validating.add(job_id)
    try:
        form = await _read_form(request, config)
        try:
            if state.validations >= config.max_validations:
                raise _busy(config)
            state.validations += 1
            try:
                spec = await _validate(request, form, config, job_dir)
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
