"""Validating a submission before it is accepted: the form, the limits, every file.

:func:`validate` runs :func:`build_job` on the validation threads
(``max_validations`` of them, apart from the threads that serve downloads)
within one deadline (``validation_timeout``), watching the client's
connection; the deadline or a disconnect stops it and kills its decoder
process. :func:`build_job` saves the uploads under safe names and reads
them exactly as the worker will (setup and meshes, then every capture
file, in ingestion's isolated decoder process).
"""

from __future__ import annotations

import asyncio
import logging
import re
import shutil
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi import Request
from periscope.engine.errors import InputError, LimitError, SetupError, StoppedError
from periscope.engine.model.geometry import MeshLimits
from periscope.engine.model.setup import check_occluder_position
from periscope.server.config import ServiceConfig
from periscope.server.errors import ApiError
from periscope.server.limits import check_frames, check_pixels, data_usage, decode_limits
from periscope.server.uploads import (
    capture_file_name,
    capture_paths,
    display_name,
    flat_field_file_name,
    flat_field_paths,
    load_job_measurement,
    load_job_setup,
    mesh_file_name,
    parse_options,
    public_text,
)
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("periscope.server")


FIELDS = (
    "captures",
    "flat_field",
    "setup",
    "preset",
    "meshes",
    "occluder",
    "ensemble",
    "lambda",
    "difference_scale",
)


MAX_MESHES = 16


#: Largest non-file form field, bytes.
MAX_FIELD_BYTES = 64 * 1024


#: How often a validation's deadline and the client's connection are looked at, seconds.
WATCH_INTERVAL = 0.1


#: How long a stopped validation is waited for before its answer, seconds.
STOP_GRACE = 30.0


#: An ``Idempotency-Key``: 1 to 200 printable ASCII characters.
_IDEM = re.compile(r"[\x21-\x7e]{1,200}")


def busy_error(config: ServiceConfig) -> ApiError:
    return ApiError(
        429,
        "busy",
        f"{config.max_validations} submissions are being validated; try again shortly",
        headers={"Retry-After": "1"},
    )


def storage_full_error(config: ServiceConfig) -> ApiError:
    return ApiError(
        507,
        "insufficient_storage",
        f"the data folder is at its limit of {config.max_data_bytes} bytes; "
        "try again once finished jobs are deleted",
    )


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


def build_job(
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
            difference_scale=_text_field(form, "difference_scale"),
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
        raise storage_full_error(config)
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


async def read_form(request: Request, config: ServiceConfig) -> FormData:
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


async def drain(request: Request) -> None:
    """Read the rest of the body, so that the client sees the answer."""
    async for _chunk in request.stream():
        pass


def idempotency_key(request: Request) -> str | None:
    value = request.headers.get("idempotency-key")
    if value is None:
        return None
    if not _IDEM.fullmatch(value):
        raise ApiError(
            422, "invalid_request", "Idempotency-Key: expected 1 to 200 printable characters"
        )
    return value


class Stopper:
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


async def validate(
    request: Request, form: FormData, config: ServiceConfig, job_dir: Path
) -> dict[str, Any]:
    """Run :func:`build_job` on the validation threads, within the deadline.

    The client's connection is watched meanwhile; the deadline or a
    disconnect stops the validation (its decoder process is killed). A
    validation that ends after its deadline is refused like one stopped by it.
    """
    loop = asyncio.get_running_loop()
    executor = request.app.state.validation_executor
    stopper = Stopper()
    future = loop.run_in_executor(executor, build_job, form, config, job_dir / "inputs", stopper)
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
    if stopper() is None and loop.time() > deadline:
        # finished, but after its deadline (the loop may wake late on a busy
        # machine): the limit is on the time taken, not on when it was noticed
        stopper.stop("deadline")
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
