"""periscope's engine: geometry, light transport and the imaging algorithms.

The engine knows nothing of the service or the client. Stages take and
return small typed values (:class:`~periscope.engine.setup.Setup`, arrays,
dataclasses) and neither read files nor print, except the edge modules that
exist to do so (setup loading, ingestion, reports).
"""

from periscope.engine.errors import InputError, PeriscopeError, SetupError
from periscope.engine.setup import Setup, list_presets, load_setup

__all__ = ["InputError", "PeriscopeError", "Setup", "SetupError", "list_presets", "load_setup"]
