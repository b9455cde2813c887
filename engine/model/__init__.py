"""The forward model: setups, occluder geometry, the light-transport matrix A(p_o).

:mod:`.setup` parses and validates the geometry (TOML or a preset),
:mod:`.geometry` holds the occluder's shapes, :mod:`.transport` builds A(p_o)
with the OpenCL kernels of ``periscope.kernels`` (state in :mod:`.opencl`)
and :mod:`.oracle` is their float64 NumPy reference for tests and
benchmarks. Imports nothing above the floor. A new visibility kernel goes
in ``kernels/`` and is selected in :mod:`.transport`.
"""
