"""periscope's engine: reading captures, the forward model, the inversion, the search.

The engine knows nothing of the service or the client. Its subpackages, by
concern, import one way (each only from those listed before it):

- :mod:`~periscope.engine.errors`, :mod:`~periscope.engine.arrays` — the floor;
- :mod:`~periscope.engine.model` — setups, occluder geometry, the transport
  matrix A(p_o) (OpenCL kernels and their NumPy oracle), presets;
- :mod:`~periscope.engine.capture` — photos and files in: decoders, the
  isolated decoder process, bursts, rectification, the flat field;
- :mod:`~periscope.engine.inverse` — linear operators, TV solvers,
  reconstruction, λ and risk, noise, evidence, ensemble, video;
- :mod:`~periscope.engine.localize` — the occluder search, one module per stage;
- :mod:`~periscope.engine.pipeline`, :mod:`~periscope.engine.report` — a whole job;
- :mod:`~periscope.engine.sim` — the simulator, its scenes and mismatches;
- :mod:`~periscope.engine.bench` — the benchmarks.

Stages take and return small typed values (:class:`Setup`,
:class:`Measurement`, :class:`OccluderEstimate`, :class:`Reconstruction`)
and neither read files nor print, except the edge modules that exist to do
so (setup loading, ingestion, reports). The names below are importable from
``periscope.engine`` directly; the heavy ones load on first use, so that
importing the package stays cheap (the service's API process imports it).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from periscope.engine.errors import InputError, PeriscopeError, SetupError
from periscope.engine.model.setup import Setup, list_presets, load_setup

if TYPE_CHECKING:
    from periscope.engine.capture.ingest import load_capture
    from periscope.engine.capture.measurement import Measurement
    from periscope.engine.inverse.reconstruct import Reconstruction, reconstruct_scene
    from periscope.engine.localize import OccluderEstimate, SearchSchedule, localize_occluder
    from periscope.engine.model.transport import TransportModel
    from periscope.engine.pipeline import JobOptions, JobResult, run_job
    from periscope.engine.report import write_result
    from periscope.engine.sim.simulate import CaptureModel, simulate_capture

#: Public names loaded on first use, and the module each comes from.
_LAZY = {
    "load_capture": "periscope.engine.capture.ingest",
    "Measurement": "periscope.engine.capture.measurement",
    "Reconstruction": "periscope.engine.inverse.reconstruct",
    "reconstruct_scene": "periscope.engine.inverse.reconstruct",
    "OccluderEstimate": "periscope.engine.localize",
    "SearchSchedule": "periscope.engine.localize",
    "localize_occluder": "periscope.engine.localize",
    "TransportModel": "periscope.engine.model.transport",
    "JobOptions": "periscope.engine.pipeline",
    "JobResult": "periscope.engine.pipeline",
    "run_job": "periscope.engine.pipeline",
    "write_result": "periscope.engine.report",
    "CaptureModel": "periscope.engine.sim.simulate",
    "simulate_capture": "periscope.engine.sim.simulate",
}

__all__ = [
    "CaptureModel",
    "InputError",
    "JobOptions",
    "JobResult",
    "Measurement",
    "OccluderEstimate",
    "PeriscopeError",
    "Reconstruction",
    "SearchSchedule",
    "Setup",
    "SetupError",
    "TransportModel",
    "list_presets",
    "load_capture",
    "load_setup",
    "localize_occluder",
    "reconstruct_scene",
    "run_job",
    "simulate_capture",
    "write_result",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'periscope.engine' has no attribute {name!r}")
