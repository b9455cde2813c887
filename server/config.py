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
max_mesh_bytes           ``PERISCOPE_MAX_MESH_BYTES`` 50,000,000 per mesh
max_triangles            ``PERISCOPE_MAX_TRIANGLES``  1,000,000 per mesh
max_validations          ``PERISCOPE_MAX_VALIDATIONS`` 2 submissions at once
validation_timeout       ``PERISCOPE_VALIDATION_TIMEOUT`` 300 s per submission
max_data_bytes           ``PERISCOPE_MAX_DATA_BYTES`` 10 GiB in the data folder
scheduler                ``PERISCOPE_SCHEDULER``      none (embedded workers)
api_keys                 ``PERISCOPE_API_KEYS``       none (comma-separated)
api_key_file             ``PERISCOPE_API_KEY_FILE``   none (one key a line)
admin_keys               ``PERISCOPE_ADMIN_KEYS``     none (comma-separated)
insecure_no_keys         ``PERISCOPE_INSECURE_NO_KEYS`` off (``1`` to serve
                                                      beyond loopback without keys)
allowed_hosts            ``PERISCOPE_ALLOWED_HOSTS``  loopback names and the bound
                                                      address (comma-separated)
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
        How many times a job whose worker (or server) died is run again.
    max_mesh_bytes : int
        Largest uploaded mesh file, bytes.
    max_triangles : int
        Most triangles per mesh (and three times as many vertices).
    max_validations : int
        Submissions validated at once; one more gets ``429 busy``.
    validation_timeout : float
        Seconds the validation of one submission may take (``422
        validation_timeout`` past it).
    max_data_bytes : int
        Bytes the data folder may hold; a submission that would pass it gets
        ``507 insufficient_storage``.
    admin_keys : frozenset of str
        Keys that see every job (they are accepted keys too).
    host : str
        The address the server binds (for the default trusted hosts).
    allowed_hosts : tuple of str
        Accepted ``Host`` header names (``*`` for any, ``*.example.org``
        for a domain's names); empty means the loopback names and ``host``.
    insecure_no_keys : bool
        Allow binding beyond loopback without API keys.
    scheduler : str or None
        ``tcp://HOST:PORT`` of a Dask scheduler: jobs run on its cluster
        instead of ``workers`` local processes.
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
    max_mesh_bytes: int = 50_000_000
    max_triangles: int = 1_000_000
    max_validations: int = 2
    validation_timeout: float = 300.0
    max_data_bytes: int = 10 * 1024 * MiB
    admin_keys: frozenset[str] = field(default_factory=frozenset)
    host: str = "127.0.0.1"
    allowed_hosts: tuple[str, ...] = ()
    insecure_no_keys: bool = False
    scheduler: str | None = None

    def __post_init__(self) -> None:
        positive = (
            "workers",
            "max_upload_bytes",
            "max_pixels",
            "max_frames",
            "max_queued",
            "max_mesh_bytes",
            "max_triangles",
            "max_validations",
            "max_data_bytes",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("job_timeout", "retention", "validation_timeout"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be a positive number of seconds")
        if self.scheduler is not None:
            from periscope.engine.distributed.cluster import check_address

            object.__setattr__(self, "scheduler", check_address(self.scheduler))

    @property
    def all_keys(self) -> frozenset[str]:
        """Every accepted key: the API keys and the admin keys."""
        return self.api_keys | self.admin_keys

    @property
    def trusted_hosts(self) -> tuple[str, ...]:
        """The ``Host`` names accepted: ``allowed_hosts``, else loopback names and ``host``."""
        if self.allowed_hosts:
            return self.allowed_hosts
        names = ["localhost", "127.0.0.1", "::1"]
        if self.host not in ("", "0.0.0.0", "::") and self.host not in names:
            names.append(self.host)
        return tuple(names)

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
            "max_mesh_bytes": self.max_mesh_bytes,
            "max_triangles": self.max_triangles,
            "max_validations": self.max_validations,
            "validation_timeout": self.validation_timeout,
            "max_data_bytes": self.max_data_bytes,
            "auth": bool(self.all_keys),
            "backend": "dask" if self.scheduler else "embedded",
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
    "max_mesh_bytes": ("PERISCOPE_MAX_MESH_BYTES", int),
    "max_triangles": ("PERISCOPE_MAX_TRIANGLES", int),
    "max_validations": ("PERISCOPE_MAX_VALIDATIONS", int),
    "validation_timeout": ("PERISCOPE_VALIDATION_TIMEOUT", float),
    "max_data_bytes": ("PERISCOPE_MAX_DATA_BYTES", int),
    "device": ("PERISCOPE_DEVICE", str),
    "scheduler": ("PERISCOPE_SCHEDULER", str),
}

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}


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
    values["admin_keys"] = frozenset(_split(env.get("PERISCOPE_ADMIN_KEYS", "")))
    values["cors_origins"] = tuple(_split(env.get("PERISCOPE_CORS_ORIGINS", "")))
    values["allowed_hosts"] = tuple(
        _host_name(h) for h in _split(env.get("PERISCOPE_ALLOWED_HOSTS", ""))
    )
    insecure = env.get("PERISCOPE_INSECURE_NO_KEYS", "").strip().lower()
    if insecure not in _TRUE | _FALSE:
        raise InputError(f"PERISCOPE_INSECURE_NO_KEYS: expected 1 or 0, got {insecure!r}")
    values["insecure_no_keys"] = insecure in _TRUE
    known = {f.name for f in dataclasses.fields(ServiceConfig)}
    for name, value in overrides.items():
        if name not in known:
            raise TypeError(f"unknown setting {name!r}")
        if value is not None:
            values[name] = value
    values["allowed_hosts"] = tuple(_host_name(h) for h in values.get("allowed_hosts", ()))
    return ServiceConfig(**values)


def _host_name(text: str) -> str:
    """A trusted-host entry as compared: lowercased, IPv6 brackets dropped."""
    name = text.strip().lower()
    return name[1:-1] if name.startswith("[") and name.endswith("]") else name


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (``localhost``, 127.0.0.0/8, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
