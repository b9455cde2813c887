"""The inversion: operators, TV solvers, reconstruction, λ, risk, noise, evidence, ensemble.

Also the video solver. Works on transport matrices and measurements as
arrays; imports only :mod:`periscope.engine.model` and the floor.
"""
