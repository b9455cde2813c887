"""The asynchronous client: :class:`AsyncClient` and :class:`AsyncJob`.

The same methods as :class:`~periscope.client.Client` and
:class:`~periscope.client.Job`, awaited; see those for the parameters.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Sequence
from typing import Any

import httpx
from periscope.client._http import (
    RESULT_FILES,
    SUBMIT_TIMEOUT,
    FileLike,
    ProgressArg,
    RetryPolicy,
    connection_error,
    final_outcome,
    headers,
    is_idempotent,
    progress_callback,
    raise_for_error,
    result_kwargs,
    should_retry,
    submit_form,
    submit_options,
    wait_timeout,
)
from periscope.client._models import JobStatus, Result


class AsyncClient:
    """A periscope service at ``base_url``, for asyncio code."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = 60.0,
        submit_timeout: float = SUBMIT_TIMEOUT,
        retry: RetryPolicy | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.retry = retry or RetryPolicy()
        self.timeout = timeout
        self.submit_timeout = submit_timeout
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=headers(api_key), timeout=timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the connection pool."""
        await self._http.aclose()

    async def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One API call with retries; raises the typed error of an error answer.

        A request with an ``Idempotency-Key`` header is retried after a
        timeout or a broken connection too (the server deduplicates it).
        """
        idempotent = is_idempotent(kwargs)
        for attempt in range(self.retry.retries + 1):
            last = attempt >= self.retry.retries
            try:
                response = await self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                if last or not should_retry(None, exc, idempotent=idempotent):
                    raise connection_error(self.base_url, exc) from None
                await asyncio.sleep(self.retry.delay(attempt))
                continue
            if last or not should_retry(response, None):
                return raise_for_error(response)
            await asyncio.sleep(self.retry.delay(attempt, response.headers.get("retry-after")))
        raise AssertionError("unreachable")

    async def submit(
        self,
        captures: Sequence[FileLike] | FileLike,
        setup: str | os.PathLike,
        *,
        occluder: Sequence[float] | str | None = None,
        ensemble: bool = False,
        lam: float | None = None,
        difference_scale: float | None = None,
        meshes: Sequence[FileLike] = (),
        flat_field: Sequence[FileLike] | FileLike | None = None,
    ) -> AsyncJob:
        """Submit a job (see :meth:`periscope.client.Client.submit`)."""
        options = submit_options(self.timeout, self.submit_timeout)
        data, files = submit_form(
            captures,
            setup,
            occluder=occluder,
            ensemble=ensemble,
            lam=lam,
            difference_scale=difference_scale,
            meshes=meshes,
            flat_field=flat_field,
        )
        response = await self.request("POST", "/v1/jobs", data=data, files=files, **options)
        return AsyncJob(self, response.json()["id"])

    def job(self, job_id: str) -> AsyncJob:
        """A handle on an existing job."""
        return AsyncJob(self, job_id)

    async def list_jobs(self, *, limit: int = 20, before: str | None = None) -> list[JobStatus]:
        """Jobs, newest first (one page)."""
        params: dict[str, Any] = {"limit": limit}
        if before is not None:
            params["before"] = before
        response = await self.request("GET", "/v1/jobs", params=params)
        return [JobStatus.from_json(j) for j in response.json()["jobs"]]

    async def health(self) -> bool:
        """Whether ``/healthz`` answers 200."""
        return (await self.request("GET", "/healthz")).status_code == 200


class AsyncJob:
    """One job on the service, for asyncio code."""

    def __init__(self, client: AsyncClient, job_id: str) -> None:
        self.client = client
        self.id = job_id

    def __repr__(self) -> str:
        return f"AsyncJob({self.id!r})"

    async def status(self) -> JobStatus:
        """The job's current state and progress."""
        response = await self.client.request("GET", f"/v1/jobs/{self.id}")
        return JobStatus.from_json(response.json())

    async def cancel(self) -> JobStatus | None:
        """Cancel if unfinished (the new status); delete if finished (None)."""
        response = await self.client.request("DELETE", f"/v1/jobs/{self.id}")
        return JobStatus.from_json(response.json()) if response.status_code == 200 else None

    async def result(self) -> Result:
        """Download a succeeded job's outputs."""
        contents = {}
        for name in RESULT_FILES:
            response = await self.client.request("GET", f"/v1/jobs/{self.id}/{name}")
            contents[name] = response.content
        return Result.from_files(self.id, **result_kwargs(contents))

    async def wait(
        self, *, progress: ProgressArg = False, timeout: float | None = None, poll: float = 0.5
    ) -> Result:
        """Poll until the job finishes (see :meth:`periscope.client.Job.wait`)."""
        callback, close = progress_callback(progress)
        start = time.monotonic()
        try:
            while True:
                status = await self.status()
                callback(status)
                if final_outcome(status):
                    return await self.result()
                elapsed = time.monotonic() - start
                if timeout is not None and elapsed >= timeout:
                    raise wait_timeout(self.id, timeout)
                await asyncio.sleep(poll if timeout is None else min(poll, timeout - elapsed))
        finally:
            close()
