"""What the synchronous and asynchronous clients share: requests, retries, errors, progress."""

from __future__ import annotations

import math
import os
import sys
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from periscope.client._models import JobStatus
from periscope.client.errors import ClientError, ConnectionFailedError, error_for_status

#: A capture or mesh: a path, or (file name, bytes).
FileLike = str | os.PathLike | tuple[str, bytes]
#: ``wait``'s progress: True prints to standard error, a callable gets each status.
ProgressArg = bool | Callable[[JobStatus], None] | None

RETRY_STATUSES = frozenset({429, 503})
_TRANSIENT = (httpx.ConnectError, httpx.ConnectTimeout)  # the request never left
#: Failures after the request may have reached the server: retried only for
#: requests the server deduplicates (``Idempotency-Key``).
_MAYBE_SENT = (httpx.ReadTimeout, httpx.WriteTimeout, httpx.ReadError, httpx.RemoteProtocolError)
#: Seconds a submission's answer may take: the server validates every file first.
SUBMIT_TIMEOUT = 600.0


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of transient failures: connection refused, ``429``, ``503``.

    The n-th retry waits ``backoff · 2ⁿ`` seconds (at most ``max_delay``), or
    the server's ``Retry-After`` when it gives one.
    """

    retries: int = 5
    backoff: float = 0.5
    max_delay: float = 10.0

    def delay(self, attempt: int, retry_after: str | None = None) -> float:
        """Seconds before retry number ``attempt`` (0-based)."""
        if retry_after is not None:
            try:
                return min(max(float(retry_after), 0.0), self.max_delay)
            except ValueError:
                pass
        return min(self.backoff * 2**attempt, self.max_delay)


def headers(api_key: str | None) -> dict[str, str]:
    """Default request headers."""
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def should_retry(
    response: httpx.Response | None, exc: Exception | None, *, idempotent: bool = False
) -> bool:
    """Whether an outcome is transient (worth another try).

    A request that carries an ``Idempotency-Key`` (``idempotent``) is also
    retried after a timeout or a broken connection once it was sent: the
    server answers a repeat with the job the first one made.
    """
    if exc is not None:
        return isinstance(exc, _TRANSIENT) or (idempotent and isinstance(exc, _MAYBE_SENT))
    return response is not None and response.status_code in RETRY_STATUSES


def is_idempotent(kwargs: dict[str, Any]) -> bool:
    """Whether a request's keyword arguments carry an ``Idempotency-Key``."""
    return any(k.lower() == "idempotency-key" for k in (kwargs.get("headers") or {}))


def submit_options(timeout: float, submit_timeout: float) -> dict[str, Any]:
    """``headers`` and ``timeout`` of one submission: a fresh ``Idempotency-Key``
    (the same on every retry of it) and ``submit_timeout`` to read the answer."""
    return {
        "headers": {"Idempotency-Key": uuid.uuid4().hex},
        "timeout": httpx.Timeout(timeout, read=max(timeout, submit_timeout)),
    }


def raise_for_error(response: httpx.Response) -> httpx.Response:
    """The response if it is a success, else the matching :class:`ApiError`."""
    if response.status_code < 400:
        return response
    try:
        body = response.json()
        code, message = str(body["code"]), str(body["message"])
    except (ValueError, KeyError, TypeError):
        code = f"http_{response.status_code}"
        message = response.text.strip().splitlines()[0][:200] if response.text.strip() else code
    raise error_for_status(response.status_code, code, message)


def connection_error(url: str, exc: Exception) -> ClientError:
    """The exception after the last failed try to connect."""
    return ConnectionFailedError("connection", f"cannot reach {url} ({type(exc).__name__})")


def _file(item: FileLike) -> tuple[str, bytes]:
    if isinstance(item, tuple):
        return item[0], item[1]
    path = Path(item)
    try:
        return path.name, path.read_bytes()
    except OSError as exc:
        raise ClientError("file", f"{path}: cannot read ({exc.strerror or exc})") from None


def is_setup_file(setup: str | os.PathLike) -> bool:
    """Whether ``setup`` names a TOML file (else it is a preset name)."""
    text = os.fspath(setup)
    return Path(text).is_file() or text.endswith(".toml") or os.sep in text


def submit_form(
    captures: Sequence[FileLike] | FileLike,
    setup: str | os.PathLike,
    *,
    occluder: Sequence[float] | str | None = None,
    ensemble: bool = False,
    lam: float | None = None,
    difference_scale: float | None = None,
    meshes: Sequence[FileLike] = (),
    flat_field: Sequence[FileLike] | FileLike | None = None,
) -> tuple[dict[str, str], list[tuple[str, tuple[str, bytes, str]]]]:
    """The multipart fields and files of ``POST /v1/jobs`` (read into memory, so retries resend)."""
    items = [captures] if isinstance(captures, (str, os.PathLike, tuple)) else list(captures)
    if not items:
        raise ClientError("file", "no capture files given")
    files = [("captures", (*_file(c), "application/octet-stream")) for c in items]
    if flat_field is None:
        flats: list[FileLike] = []
    elif isinstance(flat_field, (str, os.PathLike, tuple)):
        flats = [flat_field]
    else:
        flats = list(flat_field)
    files += [("flat_field", (*_file(f), "application/octet-stream")) for f in flats]
    data: dict[str, str] = {}
    if is_setup_file(setup):
        files.append(("setup", (*_file(setup), "application/toml")))
    else:
        data["preset"] = os.fspath(setup)
    files += [("meshes", (*_file(m), "text/plain")) for m in meshes]
    if occluder is not None:
        data["occluder"] = (
            occluder if isinstance(occluder, str) else ",".join(repr(float(v)) for v in occluder)
        )
    if ensemble:
        data["ensemble"] = "true"
    if lam is not None:
        if not (math.isfinite(lam) and lam >= 0):
            raise ClientError("option", f"lam must be a non-negative number, got {lam}")
        data["lambda"] = repr(float(lam))
    if difference_scale is not None:
        if not (math.isfinite(difference_scale) and difference_scale >= 0):
            raise ClientError(
                "option",
                f"difference_scale must be a non-negative number, got {difference_scale}",
            )
        data["difference_scale"] = repr(float(difference_scale))
    return data, files


class ProgressPrinter:
    """``wait(progress=True)``: one self-overwriting line on standard error."""

    def __init__(self) -> None:
        self._last = ""

    def __call__(self, status: JobStatus) -> None:
        line = f"job {status.id[:8]} {status.state}"
        if status.stage:
            line += f" [{status.stage}]"
        line += f" {status.percent:5.1f}%"
        if line != self._last:
            sys.stderr.write("\r" + line.ljust(len(self._last)))
            sys.stderr.flush()
            self._last = line

    def close(self) -> None:
        """End the line."""
        if self._last:
            sys.stderr.write("\n")
            sys.stderr.flush()


def progress_callback(
    progress: ProgressArg,
) -> tuple[Callable[[JobStatus], None], Callable[[], None]]:
    """(callback, close) for ``wait``'s ``progress`` argument."""
    if progress is True:
        printer = ProgressPrinter()
        return printer, printer.close
    if callable(progress):
        return progress, lambda: None
    return (lambda status: None), lambda: None


RESULT_FILES = ("result", "scene.npy", "scene.png", "report.png")


def result_kwargs(contents: dict[str, bytes]) -> dict[str, Any]:
    """Map the downloaded files onto :meth:`Result.from_files`'s arguments."""
    return {
        "result_json": contents["result"],
        "scene_npy": contents["scene.npy"],
        "scene_png": contents["scene.png"],
        "report_png": contents["report.png"],
    }


def final_outcome(status: JobStatus) -> bool:
    """True once succeeded; raises for failed or cancelled; False while unfinished."""
    from periscope.client.errors import JobCancelledError, JobFailedError

    if status.state == "succeeded":
        return True
    if status.state == "failed":
        raise JobFailedError(
            status.error_code or "failed", status.error_message or "the job failed"
        )
    if status.state == "cancelled":
        raise JobCancelledError("cancelled", f"job {status.id} was cancelled")
    return False


def wait_timeout(job_id: str, timeout: float) -> ClientError:
    """The exception when ``wait`` runs out of time."""
    from periscope.client.errors import WaitTimeoutError

    return WaitTimeoutError("wait_timeout", f"job {job_id} not finished after {timeout:g} s")
