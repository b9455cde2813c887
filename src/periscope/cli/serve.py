"""``periscope serve``: run the HTTP service (API, web page, worker processes)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the HTTP service and its web page",
        description="Run the periscope service: the REST API under /v1 (OpenAPI at /docs), "
        "the web page at /, and a pool of worker processes. Every limit can also be set by "
        "a PERISCOPE_* environment variable (see the README); flags win.",
    )
    p.add_argument(
        "--host",
        help="address to bind (default 127.0.0.1; 0.0.0.0 when API keys are configured)",
    )
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument(
        "--data-dir",
        type=Path,
        metavar="DIR",
        help="job records and files (default PERISCOPE_DATA_DIR or ./periscope-data)",
    )
    p.add_argument("--workers", type=int, metavar="N", help="worker processes (default 1)")
    p.add_argument("--max-upload-bytes", type=int, metavar="B", help="largest request body")
    p.add_argument("--max-pixels", type=int, metavar="P", help="largest image per capture file")
    p.add_argument("--max-frames", type=int, metavar="N", help="most files per capture")
    p.add_argument("--max-queued", type=int, metavar="N", help="most queued or running jobs")
    p.add_argument("--job-timeout", type=float, metavar="S", help="seconds a job may run")
    p.add_argument("--retention", type=float, metavar="S", help="seconds finished jobs are kept")
    p.add_argument("--max-mesh-bytes", type=int, metavar="B", help="largest mesh file (50 MB)")
    p.add_argument("--max-triangles", type=int, metavar="N", help="most triangles per mesh (10^6)")
    p.add_argument(
        "--max-validations", type=int, metavar="N", help="submissions validated at once (2)"
    )
    p.add_argument(
        "--validation-timeout",
        type=float,
        metavar="S",
        help="seconds the validation of one submission may take (300)",
    )
    p.add_argument(
        "--max-data-bytes", type=int, metavar="B", help="most bytes in the data folder (10 GiB)"
    )
    p.add_argument(
        "--allowed-hosts",
        metavar="NAMES",
        help="accepted Host names, comma-separated ('*' any; default: loopback names and --host)",
    )
    p.add_argument(
        "--insecure-no-keys",
        action="store_true",
        default=None,
        help="allow listening beyond loopback without API keys (anyone who can reach it "
        "can submit, see and delete jobs)",
    )
    p.add_argument(
        "--api-key-file",
        type=Path,
        metavar="FILE",
        help="accepted API keys, one a line (also PERISCOPE_API_KEYS, comma-separated)",
    )
    p.add_argument("--device", metavar="SPEC", help="OpenCL device of the workers")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run jobs on the Dask cluster of this scheduler (tcp://HOST:8786; also "
        "PERISCOPE_SCHEDULER) instead of --workers local processes",
    )
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from periscope.engine.errors import InputError
    from periscope.server.app import create_app
    from periscope.server.config import is_loopback, load_config

    allowed = (
        tuple(h for h in (p.strip() for p in args.allowed_hosts.split(",")) if h)
        if args.allowed_hosts
        else None
    )
    config = load_config(
        api_key_file=args.api_key_file,
        max_mesh_bytes=args.max_mesh_bytes,
        max_triangles=args.max_triangles,
        max_validations=args.max_validations,
        validation_timeout=args.validation_timeout,
        max_data_bytes=args.max_data_bytes,
        allowed_hosts=allowed,
        insecure_no_keys=args.insecure_no_keys,
        data_dir=args.data_dir,
        workers=args.workers,
        max_upload_bytes=args.max_upload_bytes,
        max_pixels=args.max_pixels,
        max_frames=args.max_frames,
        max_queued=args.max_queued,
        job_timeout=args.job_timeout,
        retention=args.retention,
        device=args.device,
        scheduler=args.scheduler,
    )
    host = args.host or ("0.0.0.0" if config.all_keys else "127.0.0.1")
    if not config.all_keys and not is_loopback(host):
        if not config.insecure_no_keys:
            raise InputError(
                f"refusing to listen on {host} without API keys: set PERISCOPE_API_KEYS or "
                "--api-key-file, or pass --insecure-no-keys to allow anyone who can reach it"
            )
        print(
            f"periscope serve: warning: listening on {host} without API keys "
            "(--insecure-no-keys); anyone who can reach it can submit, see and delete jobs",
            file=sys.stderr,
        )
    config = dataclasses.replace(config, host=host)
    if config.scheduler:
        _check_cluster_extra()
    backend = (
        f"jobs on the Dask cluster of {config.scheduler}"
        if config.scheduler
        else f"{config.workers} worker(s)"
    )
    print(
        f"periscope serve: http://{host}:{args.port}/ (API /v1, docs /docs), "
        f"{backend}, data in {config.data_dir}",
        file=sys.stderr,
        flush=True,
    )
    uvicorn.run(create_app(config), host=host, port=args.port, log_level=args.log_level)
    return 0


def _check_cluster_extra() -> None:
    """InputError when dask's ``distributed`` is not installed."""
    import importlib.util

    from periscope.engine.errors import InputError

    if importlib.util.find_spec("distributed") is None:
        raise InputError("--scheduler needs dask's distributed: pip install 'periscope[cluster]'")
