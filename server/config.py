"""The service's settings: defaults, ``PERISCOPE_*`` environment variables, flags.

Precedence, highest first: an explicit keyword (the command line's flags),
the environment, the defaults below. Every limit is a plain number so that
it reads the same in a flag, a variable and the JSON of ``/readyz``.

======================== ============================ =================
setting                  environment variable         default
======================== ============================ =================
data_dir                 ``PERISCOPE_DATA_DIR``       ``./periscope-data``
workers                  ``PERISCOPE_WORKERS``        1
max_upload_bytes         ``PERISCOPE_MAX_UPLOAD_BYTES`` 512 MiB
max_pixels               ``PERISCOPE_MAX_PIXELS``     100,000,000 per file
max_frames               ``PERISCOPE_MAX_FRAMES``     64 files per capture
max_queued               ``PERISCOPE_MAX_QUEUED``     32 unfinished jobs
job_timeout              ``PERISCOPE_JOB_TIMEOUT``    3600 s
retention                ``PERISCOPE_RETENTION``      7 days, in seconds
api_keys                 ``PERISCOPE_API_KEYS``       none (comma-separated)
api_key_file             ``PERISCOPE_API_KEY_FILE``   none (one key a line)
cors_origins             ``PERISCOPE_CORS_ORIGINS``   none (comma-separated)
device                   ``PERISCOPE_DEVICE``         PoCL's CPU device
======================== ============================ =================
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from periscope.engine.errors import InputError

MiB = 1024 * 1024


@dataclass(frozen=True)
class ServiceConfig:
    """Everything the service needs to know at start.

    Attributes
    ----------
    data_dir : Path
        Job records (``jobs.sqlite3``) and job folders (``jobs/<id>/``).
    workers : int
        Worker processes (each with its own OpenCL context).
    max_upload_bytes : int
        Largest request body of ``POST /v1/jobs``, counted while it streams.
    max_pixels : int
        Largest image per capture file (rows × cols), checked before decoding.
    max_frames : int
        Most capture files (burst frames) per job.
    max_queued : int
        Most unfinished (queued or running) jobs; one more gets ``429``.
    job_timeout : float
        Seconds a job may run before it is failed with code ``timeout``.
    retention : float
        Seconds a finished job is kept before it is deleted with its files.
    api_keys : frozenset of str
        Accepted bearer tokens; empty means no authentication.
    cors_origins : tuple of str
        Origins allowed by CORS; empty means CORS is closed.
    device : str or None
        OpenCL device spec for the workers (see ``periscope devices``).
    max_fields : int
        Most form fields (files included) in one request.
    max_retries : int
        How many times a job whose worker died is run again.
    """

    data_dir: Path = Path("periscope-data")
    workers: int = 1
    max_upload_bytes: int = 512 * MiB
    max_pixels: int = 100_000_000
    max_frames: int = 64
    max_queued: int = 32
    job_timeout: float = 3600.0
    retention: float = 7 * 24 * 3600.0
    api_keys: frozenset[str] = field(default_factory=frozenset)
    cors_origins: tuple[str, ...] = ()
    device: str | None = None
    max_fields: int = 200
    max_retries: int = 1

    def __post_init__(self) -> None:
        positive = ("workers", "max_upload_bytes", "max_pixels", "max_frames", "max_queued")
        for name in positive:
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("job_timeout", "retention"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be a positive number of seconds")

    @property
    def db_path(self) -> Path:
        """The SQLite file of job records."""
        return self.data_dir / "jobs.sqlite3"

    @property
    def jobs_dir(self) -> Path:
        """The folder holding one sub-folder per job."""
        return self.data_dir / "jobs"

    def public(self) -> dict[str, Any]:
        """The limits as JSON (no keys), for ``/readyz`` and the web page."""
        return {
            "workers": self.workers,
            "max_upload_bytes": self.max_upload_bytes,
            "max_pixels": self.max_pixels,
            "max_frames": self.max_frames,
            "max_queued": self.max_queued,
            "job_timeout": self.job_timeout,
            "retention": self.retention,
            "auth": bool(self.api_keys),
        }


#: setting → (environment variable, parser)
_ENV: dict[str, tuple[str, type]] = {
    "data_dir": ("PERISCOPE_DATA_DIR", Path),
    "workers": ("PERISCOPE_WORKERS", int),
    "max_upload_bytes": ("PERISCOPE_MAX_UPLOAD_BYTES", int),
    "max_pixels": ("PERISCOPE_MAX_PIXELS", int),
    "max_frames": ("PERISCOPE_MAX_FRAMES", int),
    "max_queued": ("PERISCOPE_MAX_QUEUED", int),
    "job_timeout": ("PERISCOPE_JOB_TIMEOUT", float),
    "retention": ("PERISCOPE_RETENTION", float),
    "device": ("PERISCOPE_DEVICE", str),
}


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def read_key_file(path: Path) -> list[str]:
    """API keys from a file: one a line; blank lines and ``#`` comments ignored."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"API key file {path}: cannot read ({exc.__class__.__name__})") from None
    keys = [line.strip() for line in lines if line.strip() and not line.startswith("#")]
    if not keys:
        raise InputError(f"API key file {path}: no keys in it")
    return keys


def load_config(
    *, env: Mapping[str, str] | None = None, api_key_file: Path | None = None, **overrides: Any
) -> ServiceConfig:
    """Build the configuration from the environment and explicit overrides.

    Parameters
    ----------
    env : mapping, optional
        The environment to read (default ``os.environ``).
    api_key_file : Path, optional
        A key file (else ``PERISCOPE_API_KEY_FILE``); its keys add to
        ``PERISCOPE_API_KEYS``.
    **overrides
        Settings of :class:`ServiceConfig`; ``None`` values are ignored.

    Raises
    ------
    InputError
        A variable that does not parse, or a value out of range.
    """
    env = os.environ if env is None else env
    values: dict[str, Any] = {}
    for name, (var, kind) in _ENV.items():
        raw = env.get(var)
        if raw is None or raw == "":
            continue
        try:
            values[name] = kind(raw)
        except ValueError:
            raise InputError(f"{var}: expected {kind.__name__}, got {raw!r}") from None
    keys = _split(env.get("PERISCOPE_API_KEYS", ""))
    key_file = api_key_file or (
        Path(env["PERISCOPE_API_KEY_FILE"]) if env.get("PERISCOPE_API_KEY_FILE") else None
    )
    if key_file is not None:
        keys += read_key_file(key_file)
    values["api_keys"] = frozenset(keys)
    values["cors_origins"] = tuple(_split(env.get("PERISCOPE_CORS_ORIGINS", "")))
    known = {f.name for f in dataclasses.fields(ServiceConfig)}
    for name, value in overrides.items():
        if name not in known:
            raise TypeError(f"unknown setting {name!r}")
        if value is not None:
            values[name] = value
    return ServiceConfig(**values)


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (``localhost``, 127.0.0.0/8, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
