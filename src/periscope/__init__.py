"""periscope: computational periscopy with an ordinary digital camera.

The import namespace holds three parts: :mod:`periscope.engine` (geometry,
light transport, algorithms), :mod:`periscope.server` (the HTTP service) and
:mod:`periscope.client` (the Python client of that service). The command line
lives in :mod:`periscope.cli`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("periscope")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
