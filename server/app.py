"""The FastAPI application: routes, error handlers, limits, the page, the workers' lifetime.

:func:`create_app` builds one application for one data folder. Starting it
(uvicorn's lifespan) takes the folder's lock, queues again any job a killed
predecessor left running (counting the attempt as one that died), and
starts the worker pool (or, with ``scheduler``, the client of a Dask
cluster) and the validation threads; stopping it ends them.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import IO

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from periscope.engine.errors import InputError
from periscope.server.api import router
from periscope.server.cluster_pool import ClusterPool
from periscope.server.config import ServiceConfig
from periscope.server.errors import error_response, install_error_handlers
from periscope.server.guard import GuardMiddleware
from periscope.server.jobs_store import JobStore
from periscope.server.limits import BodyLimitMiddleware
from periscope.server.models import ErrorBody, Health, Ready
from periscope.server.workers import Validating, WorkerPool

from periscope import __version__

STATIC = Path(__file__).parent / "static"


def lock_data_dir(data_dir: Path) -> IO[str]:
    """Hold an exclusive lock on ``data_dir`` (one server per folder); keep the handle open."""
    data_dir.mkdir(parents=True, exist_ok=True)
    handle = (data_dir / "server.lock").open("a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise InputError(f"{data_dir}: another periscope server uses this data folder") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


def create_app(config: ServiceConfig) -> FastAPI:
    """The service for ``config``; workers start when the application starts."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        lock = lock_data_dir(config.data_dir)
        config.jobs_dir.mkdir(parents=True, exist_ok=True)
        store = JobStore(config.db_path)
        store.recover(max_retries=config.max_retries)
        validating = Validating()
        pool: WorkerPool | ClusterPool = (
            ClusterPool(config, store, validating)
            if config.scheduler
            else WorkerPool(config, store, validating)
        )
        executor = ThreadPoolExecutor(config.max_validations, thread_name_prefix="validate")
        app.state.store, app.state.pool = store, pool
        app.state.validating, app.state.validation_executor = validating, executor
        app.state.validations = 0
        pool.start()
        try:
            yield
        finally:
            executor.shutdown(wait=False, cancel_futures=True)
            pool.stop()
            store.close()
            lock.close()

    app = FastAPI(
        title="periscope",
        version=__version__,
        summary="Computational periscopy as a service: post photos of a wall's penumbra, "
        "get the occluder's position and the hidden scene.",
        lifespan=lifespan,
    )
    app.state.config = config
    install_error_handlers(app)
    app.include_router(router)
    # the last added is the outermost: the guard, then CORS (so that every
    # answer inside it, the body limit's 413 included, carries its headers)
    app.add_middleware(BodyLimitMiddleware, limit=config.max_upload_bytes)
    if config.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(config.cors_origins),
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key"],
            expose_headers=["Location", "Retry-After"],
        )
    app.add_middleware(
        GuardMiddleware, hosts=config.trusted_hosts, cors_origins=config.cors_origins
    )

    @app.get("/healthz", response_model=Health, tags=["health"])
    async def healthz() -> Health:
        """The process answers."""
        return Health(status="ok")

    @app.get(
        "/readyz",
        response_model=Ready,
        responses={503: {"model": ErrorBody, "description": "no worker free, or no cluster"}},
        tags=["health"],
    )
    async def readyz(request: Request) -> Ready | JSONResponse:
        """The OpenCL device answered in the workers, and one of them is free.

        With a Dask scheduler: the scheduler answers and has workers.
        """
        status = request.app.state.pool.status()
        if config.scheduler:
            if not status["reachable"] or status["workers"] < 1:
                why = status["error"] or "the cluster has no workers"
                return error_response(503, "not_ready", why, {"Retry-After": "1"})
            return Ready(
                status="ready",
                device=status["device"],
                free_workers=status["free"],
                limits=config.public(),
                scheduler=status["scheduler"],
                workers=status["workers"],
            )
        if status["free"] < 1:
            why = status["error"] or (
                "all workers are busy" if status["device"] else "the workers are starting"
            )
            return error_response(503, "not_ready", why, {"Retry-After": "1"})
        return Ready(
            status="ready",
            device=status["device"],
            free_workers=status["free"],
            limits=config.public(),
        )

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
