"""The JSON bodies of the API (pydantic models, which also make the OpenAPI schema)."""

from __future__ import annotations

from pydantic import BaseModel, Field


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer."""

    code: str = Field(description="stable machine-readable code, e.g. invalid_capture")
    message: str = Field(description="one line for a person")


class Progress(BaseModel):
    """Where a job is."""

    stage: str | None = Field(None, description="ingest, localize:coarse, … , reconstruct")
    fraction: float = Field(0.0, description="progress within the stage, 0-1")
    percent: float = Field(0.0, description="overall progress, 0-100")


class Timings(BaseModel):
    """Seconds spent."""

    queued: float | None = Field(None, description="from submission to the start of the run")
    running: float | None = Field(None, description="the last attempt, start to end")
    stages: dict[str, float] = Field(default_factory=dict, description="per pipeline stage")


class JobError(BaseModel):
    """Why a job failed."""

    code: str = Field(
        description="invalid_input, timeout, worker_died, internal_error or cancelled"
    )
    message: str


class Job(BaseModel):
    """A job's record."""

    id: str
    state: str = Field(description="queued, running, succeeded, failed or cancelled")
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    progress: Progress
    attempts: int = Field(description="how many times the job was handed to a worker")
    timings: Timings
    error: JobError | None = None
    setup: str = Field(description="the preset's name or the uploaded setup file's name")
    captures: list[str] = Field(description="the capture files' names as uploaded")
    options: dict[str, object]
    occluder_position: list[float] | None = Field(None, description="[x, y, z] in metres")
    occluder_sigma_cm: list[float] | None = Field(
        None, description="the position's standard deviation [x, y, z] in cm, when estimated"
    )
    occluder_trusted: bool | None = Field(
        None,
        description="whether every sigma is within the scene patch's shadow "
        "(null when the position was given or its uncertainty is unknown)",
    )
    warnings: list[str] = Field(
        default_factory=list,
        description="one line each: the capture's (e.g. saturation) and the position's "
        "(its uncertainty exceeds the scene patch's shadow)",
    )
    links: dict[str, str] = Field(default_factory=dict)


class JobList(BaseModel):
    """One page of jobs, newest first."""

    jobs: list[Job]
    next: str | None = Field(None, description="pass as ?before= for the next page")


class Preset(BaseModel):
    """A built-in setup."""

    name: str
    wall_shape: list[int]
    scene_shape: list[int]


class Presets(BaseModel):
    """The built-in setups."""

    presets: list[Preset]


class Health(BaseModel):
    """``/healthz``."""

    status: str


class Ready(BaseModel):
    """``/readyz`` when ready."""

    status: str
    device: str | None
    free_workers: int
    limits: dict[str, object]
    scheduler: str | None = None
    workers: int | None = None
