"""The worker plugin: one OpenCL context per Dask worker process, made before any task.

Registered by :func:`periscope.engine.distributed.cluster.connect`, so every
worker that joins the cluster, now or later, runs :meth:`OpenCLPlugin.setup`
once: it picks the device, builds the context and queue, and imports what
the tasks need. Programs built by the tasks are kept in that context (see
:func:`periscope.engine.model.opencl.build_program`) for the worker's
lifetime, and so are the normal systems of :mod:`.video` (:func:`cached`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar

from distributed.diagnostics.plugin import WorkerPlugin

T = TypeVar("T")

#: The name the plugin is registered under (registering again replaces it).
PLUGIN_NAME = "periscope-opencl"

_cache: dict[str, Any] = {}
_cache_lock = threading.Lock()
#: Most entries :func:`cached` keeps per worker (the oldest is dropped).
CACHE_SIZE = 4


class OpenCLPlugin(WorkerPlugin):
    """Make the OpenCL state of a worker process when the worker starts.

    Parameters
    ----------
    device : str, optional
        OpenCL device spec (``periscope devices``); the worker's default
        (``PERISCOPE_DEVICE``, ``PYOPENCL_CTX``, else PoCL's CPU) when None.
    """

    name = PLUGIN_NAME

    def __init__(self, device: str | None = None) -> None:
        self.device = device

    def setup(self, worker: Any) -> None:
        """Build the context and queue, and import the tasks' modules."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
        import periscope.engine.pipeline  # noqa: F401
        import periscope.engine.report  # noqa: F401
        from periscope.engine.model.opencl import get_state, select_device

        if self.device:
            select_device(self.device)
        state = get_state()
        state.queue.finish()
        worker.periscope_device = state.describe()


def device_description() -> str:
    """The OpenCL device of this worker process (run on a worker)."""
    from periscope.engine.model.opencl import get_state

    return get_state().describe()


def cached(key: str, make: Callable[[], T]) -> T:
    """``make()``, computed once per worker process for ``key``."""
    with _cache_lock:
        if key in _cache:
            return _cache[key]
    value = make()
    with _cache_lock:
        _cache[key] = value
        while len(_cache) > CACHE_SIZE:
            _cache.pop(next(iter(_cache)))
    return value
