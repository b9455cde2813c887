"""Request limits: the upload size (counted while the body streams) and image sizes.

Image sizes: ``.npy`` headers, and the header of every member of an
``.npz`` (capture, ground truth or anything else in it), are checked here,
in the server process, before any array is read; every format is checked
again by ingestion's isolated decoder, from its header, against the same
``max_pixels`` (:func:`decode_limits`), and ``.npz`` archives are inflated
only there. Both are answered ``413`` with code ``too_many_pixels``.

Neither Starlette nor uvicorn limits the size of a request body, so
:class:`BodyLimitMiddleware` counts the bytes of ``POST`` bodies as they
arrive: a declared ``Content-Length`` over the limit is refused before any
byte is read, a body that grows past it is cut off, read to its end (up to a
bound, so that the client sees the answer rather than a reset connection)
and answered ``413``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from periscope.engine.capture.isolate import DecodeLimits
from periscope.engine.capture.npy import array_pixels, npz_headers
from periscope.engine.errors import InputError, LimitError
from periscope.server.errors import ApiError, error_response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: How much of an over-limit body is read and discarded before answering.
DRAIN_BYTES = 64 * 1024 * 1024


class _BodyTooLarge(Exception):
    pass


class BodyLimitMiddleware:
    """Answer ``413`` to any ``POST``/``PUT`` body longer than ``limit`` bytes."""

    def __init__(self, app: ASGIApp, *, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.limit:
            await self._refuse(scope, receive, send, drain=declared <= self.limit + DRAIN_BYTES)
            return
        seen = 0
        more = True  # whether the body goes on after what was received

        async def counting_receive() -> Message:
            nonlocal seen, more
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                more = bool(message.get("more_body", False))
                if seen > self.limit:
                    raise _BodyTooLarge
            return message

        try:
            await self.app(scope, counting_receive, send)
        except _BodyTooLarge:
            # drain only what is still to come: once the last part has been
            # received, another receive() would wait for the client to leave
            await self._refuse(scope, receive, send, drain=more)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, *, drain: bool) -> None:
        if drain:
            drained = 0
            while drained < DRAIN_BYTES:
                message = await receive()
                if message["type"] != "http.request":
                    break
                drained += len(message.get("body", b""))
                if not message.get("more_body", False):
                    break
        response = error_response(
            413, "too_large", f"request body over the limit of {self.limit} bytes"
        )
        await response(scope, receive, send)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def data_usage(folder: Path) -> int:
    """Bytes of the files under ``folder`` (what ``max_data_bytes`` counts)."""
    total = 0
    stack = [folder]
    while stack:
        try:
            entries = list(os.scandir(stack.pop()))
        except OSError:
            continue
        for entry in entries:
            try:
                if entry.is_dir(follow_symlinks=False):
                    stack.append(Path(entry.path))
                elif entry.is_file(follow_symlinks=False):
                    total += entry.stat(follow_symlinks=False).st_size
            except OSError:
                continue
    return total


def check_frames(count: int, *, max_frames: int) -> None:
    """Refuse a capture of more than ``max_frames`` files (``413``)."""
    if count > max_frames:
        raise ApiError(
            413, "too_many_frames", f"{count} capture files, more than the limit of {max_frames}"
        )


def decode_limits(max_pixels: int) -> DecodeLimits:
    """Ingestion's decoder limits with the service's pixel cap (``--max-pixels``).

    The time and memory limits of the decoder process stay ingestion's own.
    """
    return DecodeLimits(max_megapixels=max_pixels / 1e6)


def check_pixels(paths: Sequence[Path], names: Sequence[str], *, max_pixels: int) -> None:
    """Refuse capture files whose arrays are larger than ``max_pixels`` (``413``).

    Only headers are read: a ``.npy`` file's, and for an ``.npz`` the zip
    directory and the ``.npy`` header of every member (a few kilobytes of
    each inflated, never a whole member), ground truth included. The
    formats ingestion decodes in its isolated process (camera raw, TIFF,
    PNG, MAT) are checked there, from their headers, against the same
    limit passed as :func:`decode_limits` (a
    :class:`~periscope.engine.errors.LimitError`, which the service also
    answers ``413``).
    """
    for path, name in zip(paths, names, strict=True):
        if path.suffix == ".npz":
            try:
                npz_headers(path, name=name, max_pixels=max_pixels)
            except LimitError as exc:
                raise ApiError(413, "too_many_pixels", str(exc)) from None
            except InputError:
                continue  # ingestion names the problem
            continue
        if path.suffix != ".npy":
            continue
        shape = _npy_shape(path)
        if shape is None or len(shape) < 2:
            continue
        if array_pixels(shape) > max_pixels:
            raise ApiError(
                413,
                "too_many_pixels",
                f"{name}: {'x'.join(map(str, shape))} array, more than the limit of "
                f"{max_pixels} pixels",
            )


def _npy_shape(path: Path) -> tuple[int, ...] | None:
    try:
        with path.open("rb") as fh:
            major, _minor = np.lib.format.read_magic(fh)
            if major == 1:
                shape, _, _ = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, _, _ = np.lib.format.read_array_header_2_0(fh)
    except (ValueError, OSError, SyntaxError):
        return None  # ingestion names the problem
    return tuple(int(s) for s in shape)
