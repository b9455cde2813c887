"""Photos and files in: a camera's raw file, a burst, TIFF, PNG, MATLAB or NumPy → a Measurement.

Decoders of untrusted files run in an isolated, resource-limited child
process (:mod:`.isolate`); :func:`.ingest.load_capture` is the one entry.
Imports only :mod:`periscope.engine.model` (the setup's wall grid and
camera) and the floor. A new file format goes in :mod:`.decoders`.
"""
