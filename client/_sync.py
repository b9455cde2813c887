"""The synchronous client: :class:`Client` and its :class:`Job` handles."""

from __future__ import annotations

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


class Client:
    """A periscope service at ``base_url``.

    Parameters
    ----------
    base_url : str
        E.g. ``http://127.0.0.1:8000``.
    api_key : str, optional
        Sent as ``Authorization: Bearer``.
    timeout : float
        Seconds for each HTTP request (not for a job; see :meth:`Job.wait`).
    submit_timeout : float
        Seconds to wait for the answer to a submission (the server validates
        every file before it answers); default 600.
    retry : RetryPolicy, optional
        Retries of connection failures, ``429`` and ``503``; a submission
        (sent with an ``Idempotency-Key``) also after a timeout or a broken
        connection.
    transport : httpx.BaseTransport, optional
        For tests or custom networking.
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = 60.0,
        submit_timeout: float = SUBMIT_TIMEOUT,
        retry: RetryPolicy | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.retry = retry or RetryPolicy()
        self.timeout = timeout
        self.submit_timeout = submit_timeout
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers(api_key), timeout=timeout, transport=transport
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One API call with retries; raises the typed error of an error answer.

        A request with an ``Idempotency-Key`` header is retried after a
        timeout or a broken connection too (the server deduplicates it).
        """
        idempotent = is_idempotent(kwargs)
        attempt = 0
        while True:
            response: httpx.Response | None = None
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                retry = should_retry(None, exc, idempotent=idempotent)
                if not retry or attempt >= self.retry.retries:
                    raise connection_error(self.base_url, exc) from None
            else:
                if not should_retry(response, None) or attempt >= self.retry.retries:
                    return raise_for_error(response)
            retry_after = response.headers.get("retry-after") if response is not None else None
            time.sleep(self.retry.delay(attempt, retry_after))
            attempt += 1

    def submit(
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
    ) -> Job:
        """Submit a job: capture file(s), and a setup TOML file or a preset name.

        The request carries a fresh ``Idempotency-Key`` (the same on its
        retries), so a retry after a lost answer returns the same job.

        Parameters
        ----------
        captures : path, (name, bytes), or a sequence of them
            One photo or a burst.
        setup : str or path
            A TOML file, or a preset name such as ``"nature2019"``.
        occluder : (x, y, z) or "x,y,z", optional
            A known anchor position (skips localization).
        ensemble : bool
            The paper's 49-position ensemble.
        lam : float, optional
            TV weight; automatic when omitted.
        difference_scale : float, optional
            Smoothing of the reconstruction's vertical difference, in wall
            rows (0: the paper's difference); from the setup's patch shadow
            when omitted.
        meshes : sequence of paths
            OBJ files the setup refers to.
        flat_field : path, (name, bytes), or a sequence of them
            Capture(s) of the bare, evenly lit wall from the same camera
            position; the capture is divided by it (wall albedo, vignetting).
        """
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
        body = self.request("POST", "/v1/jobs", data=data, files=files, **options).json()
        return Job(self, body["id"])

    def job(self, job_id: str) -> Job:
        """A handle on an existing job."""
        return Job(self, job_id)

    def list_jobs(self, *, limit: int = 20, before: str | None = None) -> list[JobStatus]:
        """Jobs, newest first (one page; ``before`` is the previous page's last seq)."""
        params: dict[str, Any] = {"limit": limit}
        if before is not None:
            params["before"] = before
        body = self.request("GET", "/v1/jobs", params=params).json()
        return [JobStatus.from_json(j) for j in body["jobs"]]

    def health(self) -> bool:
        """Whether ``/healthz`` answers 200."""
        return self.request("GET", "/healthz").status_code == 200


class Job:
    """One job on the service."""

    def __init__(self, client: Client, job_id: str) -> None:
        self.client = client
        self.id = job_id

    def __repr__(self) -> str:
        return f"Job({self.id!r})"

    def status(self) -> JobStatus:
        """The job's current state and progress."""
        return JobStatus.from_json(self.client.request("GET", f"/v1/jobs/{self.id}").json())

    def cancel(self) -> JobStatus | None:
        """Cancel if unfinished (returns the new status); delete if finished (returns None)."""
        response = self.client.request("DELETE", f"/v1/jobs/{self.id}")
        return JobStatus.from_json(response.json()) if response.status_code == 200 else None

    def result(self) -> Result:
        """Download a succeeded job's outputs."""
        contents = {
            name: self.client.request("GET", f"/v1/jobs/{self.id}/{name}").content
            for name in RESULT_FILES
        }
        return Result.from_files(self.id, **result_kwargs(contents))

    def wait(
        self, *, progress: ProgressArg = False, timeout: float | None = None, poll: float = 0.5
    ) -> Result:
        """Poll until the job finishes; its :class:`Result`.

        Raises
        ------
        JobFailedError, JobCancelledError
            With the job's code and message.
        WaitTimeoutError
            After ``timeout`` seconds (the job goes on).
        """
        callback, close = progress_callback(progress)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                status = self.status()
                callback(status)
                if final_outcome(status):
                    return self.result()
                if deadline is not None and time.monotonic() >= deadline:
                    raise wait_timeout(self.id, timeout or 0.0)
                left = poll if deadline is None else min(poll, deadline - time.monotonic())
                time.sleep(max(left, 0.0))
        finally:
            close()
