"""OpenCL C sources of periscope's kernels, shipped inside the package.

One kernel per ``*.cl`` file; each file's header comment states its inputs,
outputs and memory layout.
"""

from importlib import resources


def kernel_source(name: str) -> str:
    """Return the OpenCL C source of kernel file ``name`` (without ``.cl``)."""
    return (resources.files(__name__) / f"{name}.cl").read_text(encoding="utf-8")
