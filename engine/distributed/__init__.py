"""Jobs and videos on a Dask cluster (``--scheduler tcp://HOST:8786``).

The same engine calls as a local run, as Dask tasks: :mod:`.plugin` keeps
one OpenCL context (and the programs built in it) per worker process,
:mod:`.cluster` connects to a scheduler and answers whether it is usable,
:mod:`.job` turns one job into tasks (localization, reconstruction, the
result files) on inputs scattered once, and :mod:`.video` splits a
sequence of frames into batches that run on the workers side by side.

Only the optional ``cluster`` extra (``dask``, ``distributed``) is needed,
and only when these modules are imported.
"""
