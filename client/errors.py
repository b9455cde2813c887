"""The client's exceptions: every server error carries its ``code`` and ``message``."""

from __future__ import annotations


class ClientError(Exception):
    """Base class of everything :mod:`periscope.client` raises on purpose.

    Attributes
    ----------
    code : str
        The server's stable error code (or the client's own, e.g. ``connection``).
    message : str
        One line for a person.
    status : int or None
        The HTTP status, when there was an answer.
    """

    def __init__(self, code: str, message: str, *, status: int | None = None) -> None:
        super().__init__(f"{message} [{code}]")
        self.code = code
        self.message = message
        self.status = status


class ApiError(ClientError):
    """The server answered with an error status."""


class InvalidRequestError(ApiError):
    """400, 415 or 422: a bad setup, capture, option or form."""


class AuthenticationError(ApiError):
    """401: no API key, or a wrong one."""


class NotFoundError(ApiError):
    """404: no such job (deleted, expired or never there)."""


class NotReadyError(ApiError):
    """409: the job has no result files (yet)."""


class TooLargeError(ApiError):
    """413: over a limit of the server (body bytes, pixels, frames)."""


class QueueFullError(ApiError):
    """429: the server's queue is full (retried before this is raised)."""


class ServiceUnavailableError(ApiError):
    """503: the server cannot take work now (retried before this is raised)."""


class ConnectionFailedError(ClientError):
    """The server could not be reached (retried before this is raised)."""


class JobFailedError(ClientError):
    """The job ended in ``failed``; ``code`` and ``message`` are the job's."""


class JobCancelledError(ClientError):
    """The job was cancelled."""


class WaitTimeoutError(ClientError, TimeoutError):
    """:meth:`Job.wait` ran out of time; the job goes on on the server."""


_BY_STATUS: dict[int, type[ApiError]] = {
    400: InvalidRequestError,
    401: AuthenticationError,
    404: NotFoundError,
    409: NotReadyError,
    413: TooLargeError,
    415: InvalidRequestError,
    422: InvalidRequestError,
    429: QueueFullError,
    503: ServiceUnavailableError,
}


def error_for_status(status: int, code: str, message: str) -> ApiError:
    """The exception for an error answer."""
    return _BY_STATUS.get(status, ApiError)(code, message, status=status)
