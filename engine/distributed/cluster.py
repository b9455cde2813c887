"""Connecting to a Dask scheduler, and whether the cluster behind it can run jobs."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from periscope.engine.errors import InputError

#: Seconds to wait for a scheduler to answer before giving up.
CONNECT_TIMEOUT = 5.0


def check_address(address: str) -> str:
    """``address`` if it reads as a scheduler address (``tcp://HOST:PORT``), else InputError."""
    text = address.strip()
    scheme, sep, rest = text.partition("://")
    host, colon, port = rest.rpartition(":")
    if not sep or scheme not in ("tcp", "tls") or not colon or not host or not port.isdigit():
        raise InputError(f"--scheduler {address!r}: expected tcp://HOST:PORT")
    if not 0 < int(port) < 65536:
        raise InputError(f"--scheduler {address!r}: port out of range")
    return text


def quiet_dask_logs() -> None:
    """Keep the client's connection messages off standard error (they repeat our one line)."""
    for name in ("distributed", "distributed.client", "distributed.core", "distributed.comm"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def connect(address: str, *, device: str | None = None, timeout: float = CONNECT_TIMEOUT) -> Any:
    """A :class:`distributed.Client` of the scheduler at ``address``, the plugin registered.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT`` of a ``dask scheduler``.
    device : str, optional
        OpenCL device spec for the workers (their default when None).
    timeout : float
        Seconds to wait for the scheduler.

    Raises
    ------
    InputError
        A malformed address, or no scheduler answering there in time.
    """
    from distributed import Client
    from periscope.engine.distributed.plugin import OpenCLPlugin

    address = check_address(address)
    try:
        client = Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(
            f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s ({reason})"
        ) from None
    try:
        client.register_plugin(OpenCLPlugin(device))
    except Exception:
        client.close()
        raise
    return client


@dataclass(frozen=True)
class ClusterState:
    """What the scheduler says about its workers.

    Attributes
    ----------
    reachable : bool
        The scheduler answered.
    workers : int
        Workers connected to it.
    threads : int
        Their threads in all (tasks that can run at once).
    """

    reachable: bool
    workers: int
    threads: int


def cluster_state(client: Any, *, timeout: float = CONNECT_TIMEOUT) -> ClusterState:
    """Ask the scheduler for its workers (a round trip); unreachable if it does not answer.

    Parameters
    ----------
    client : distributed.Client or None
    timeout : float
        Seconds to wait for the answer.
    """
    if client is None or client.status != "running":
        return ClusterState(False, 0, 0)
    try:
        nthreads = client.nthreads(callback_timeout=timeout)
    except Exception:
        return ClusterState(False, 0, 0)
    return ClusterState(True, len(nthreads), int(sum(nthreads.values())))


def wait_for_workers(client: Any, n: int, *, timeout: float) -> None:
    """Block until ``n`` workers are connected; InputError after ``timeout`` seconds."""
    try:
        client.wait_for_workers(n, timeout=timeout)
    except TimeoutError:
        have = cluster_state(client).workers
        raise InputError(
            f"--scheduler {client.scheduler.address}: {have} worker(s) connected after "
            f"{timeout:g} s, {n} wanted (start some with 'dask worker {client.scheduler.address}')"
        ) from None
