"""Request limits: the upload size (counted while the body streams) and image sizes.

Image sizes: ``.npy`` headers are checked here; every other format is
checked by ingestion's isolated decoder, from its header, against the same
``max_pixels`` (:func:`decode_limits`). Both are answered ``413`` with code
``too_many_pixels``.

Neither Starlette nor uvicorn limits the size of a request body, so
:class:`BodyLimitMiddleware` counts the bytes of ``POST`` bodies as they
arrive: a declared ``Content-Length`` over the limit is refused before any
byte is read, a body that grows past it is cut off, read to its end (up to a
bound, so that the client sees the answer rather than a reset connection)
and answered ``413``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from periscope.engine.capture.isolate import DecodeLimits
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

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _BodyTooLarge
            return message

        try:
            await self.app(scope, counting_receive, send)
        except _BodyTooLarge:
            await self._refuse(scope, receive, send, drain=True)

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
    """Refuse capture files whose image is larger than ``max_pixels`` (``413``).

    Only headers are read. ``.npy`` headers are checked here; the formats
    ingestion decodes in its isolated process (camera raw, TIFF, PNG, MAT)
    are checked there, from their headers, against the same limit passed
    as :func:`decode_limits` (a :class:`~periscope.engine.errors.LimitError`,
    which the service also answers ``413``).
    """
    for path, name in zip(paths, names, strict=True):
        if path.suffix != ".npy":
            continue
        shape = _npy_shape(path)
        if shape is None or len(shape) < 2:
            continue
        pixels = int(shape[0]) * int(shape[1])
        if pixels > max_pixels:
            raise ApiError(
                413,
                "too_many_pixels",
                f"{name}: {shape[0]}x{shape[1]} pixels, more than the limit of {max_pixels}",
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
