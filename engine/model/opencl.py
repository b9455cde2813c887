"""The process's OpenCL state: one context, two queues, built programs.

Nothing else in periscope touches pyopencl's context or program machinery.
The state is created lazily on first use and belongs to one process: after
a ``fork`` the child builds its own (contexts never cross a fork), and worker
processes are started with ``spawn``.

Device choice, first match wins:

1. :func:`select_device` (the command line's ``--device``),
2. the ``PERISCOPE_DEVICE`` environment variable,
3. ``PYOPENCL_CTX`` (pyopencl's own selector, e.g. ``0:1``),
4. PoCL's CPU device (from the ``pocl-binary-distribution`` wheel), else the
   first device found.

A device spec is ``"P:D"`` (platform and device index) or a case-insensitive
substring of the platform or device name (``"nvidia"``, ``"pocl"``).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from typing import Any

import pyopencl as cl
from periscope.engine.errors import InputError
from periscope.kernels import kernel_source

_lock = threading.Lock()
_requested: str | None = None


@dataclass
class ComputeState:
    """Context, queues and the programs built for them (one per process).

    ``queue`` carries the transport kernels (launched ahead of the host's
    use of their matrices); ``solver_queue`` the solvers' short per-iteration
    kernels, so that an iteration does not wait behind matrices computed
    for later.
    """

    pid: int
    context: cl.Context
    queue: cl.CommandQueue
    device: cl.Device
    solver_queue: cl.CommandQueue
    programs: dict[tuple[str, str], cl.Program] = field(default_factory=dict)

    @property
    def has_fp64(self) -> bool:
        """Whether the device computes in double precision (cl_khr_fp64)."""
        return "cl_khr_fp64" in self.device.extensions

    def describe(self) -> str:
        """One line naming the platform and device."""
        return f"{self.device.platform.name.strip()} / {self.device.name.strip()}"


_state: ComputeState | None = None


def select_device(spec: str | None) -> None:
    """Choose the device for this process before first use (``--device``)."""
    global _requested, _state
    with _lock:
        _requested = spec
        _state = None


def _pick_device(spec: str | None) -> cl.Device:
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise InputError(f"no OpenCL platform found ({exc})") from None
    devices = [
        (pi, di, p, d) for pi, p in enumerate(platforms) for di, d in enumerate(p.get_devices())
    ]
    if not devices:
        raise InputError("no OpenCL device found")
    if spec:
        if ":" in spec and all(part.isdigit() for part in spec.split(":", 1)):
            want = tuple(int(x) for x in spec.split(":", 1))
            for pi, di, _p, d in devices:
                if (pi, di) == want:
                    return d
        else:
            for _pi, _di, p, d in devices:
                if spec.lower() in f"{p.name} {d.name}".lower():
                    return d
        names = "; ".join(
            f"{pi}:{di} {p.name.strip()} / {d.name.strip()}" for pi, di, p, d in devices
        )
        raise InputError(f"OpenCL device '{spec}' not found (available: {names})")
    for _pi, _di, p, d in devices:
        if "portable computing language" in p.name.lower() and d.type & cl.device_type.CPU:
            return d
    return devices[0][3]


def get_state() -> ComputeState:
    """The process's compute state, created on first call (and after a fork)."""
    global _state
    with _lock:
        if _state is not None and _state.pid == os.getpid():
            return _state
        spec = _requested or os.environ.get("PERISCOPE_DEVICE")
        if spec is None and os.environ.get("PYOPENCL_CTX"):
            context = cl.create_some_context(interactive=False)
            device = context.devices[0]
        else:
            device = _pick_device(spec)
            context = cl.Context([device])
        queue = cl.CommandQueue(context)
        _state = ComputeState(os.getpid(), context, queue, device, cl.CommandQueue(context))
        return _state


def build_program(name: str, defines: dict[str, Any]) -> cl.Program:
    """Build kernel file ``name`` with ``-D`` defines, once per process and option set."""
    state = get_state()
    options = " ".join(f"-D{k}={v}" for k, v in sorted(defines.items()))
    key = (name, options)
    program = state.programs.get(key)
    if program is None:
        program = cl.Program(state.context, kernel_source(name)).build(options=options)
        state.programs[key] = program
    return program


def list_devices() -> list[str]:
    """Lines ``P:D platform / device`` for every OpenCL device found."""
    out = []
    for pi, p in enumerate(cl.get_platforms()):
        for di, d in enumerate(p.get_devices()):
            out.append(f"{pi}:{di} {p.name.strip()} / {d.name.strip()}")
    return out
