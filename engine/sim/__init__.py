"""Simulated captures: the simulator's own finer model, built-in scenes and model mismatches.

Imports :mod:`periscope.engine.model` (and the capture layer's array
readers for scene files); nothing in the job imports it.
"""
