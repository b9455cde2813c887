"""The Python client of the periscope service (httpx + numpy only).

::

    from periscope.client import Client

    with Client("http://127.0.0.1:8000", api_key=None) as client:
        job = client.submit(["wall.dng"], "nature2019")
        result = job.wait(progress=True, timeout=600)
        print(result.occluder_position, result.scene.shape)
        result.save("job/")        # result.json, scene.npy, scene.png, report.png

:class:`AsyncClient` has the same methods for asyncio. Errors answered by
the server are raised as subclasses of :class:`~periscope.client.errors.ClientError`
carrying the server's ``code`` and ``message``; connection failures, ``429``
and ``503`` are retried with backoff first (:class:`RetryPolicy`).

This package imports nothing of periscope's engine (no OpenCL), so it works
where only ``httpx`` and ``numpy`` are installed.
"""

from periscope.client._async import AsyncClient, AsyncJob
from periscope.client._http import RetryPolicy
from periscope.client._models import JobStatus, Result
from periscope.client._sync import Client, Job
from periscope.client.errors import (
    ApiError,
    AuthenticationError,
    ClientError,
    ConnectionFailedError,
    InvalidRequestError,
    JobCancelledError,
    JobFailedError,
    NotFoundError,
    NotReadyError,
    QueueFullError,
    ServiceUnavailableError,
    TooLargeError,
    WaitTimeoutError,
)

__all__ = [
    "ApiError",
    "AsyncClient",
    "AsyncJob",
    "AuthenticationError",
    "Client",
    "ClientError",
    "ConnectionFailedError",
    "InvalidRequestError",
    "Job",
    "JobCancelledError",
    "JobFailedError",
    "JobStatus",
    "NotFoundError",
    "NotReadyError",
    "QueueFullError",
    "Result",
    "RetryPolicy",
    "ServiceUnavailableError",
    "TooLargeError",
    "WaitTimeoutError",
]
