"""Benchmarks behind ``periscope bench``: transport, the whole pipeline, video.

Imports the pipeline and the simulator; results are dicts ready for JSON
and for the Markdown tables in ``docs/``.
"""
