"""The periscope HTTP service (FastAPI + uvicorn).

:func:`~periscope.server.app.create_app` builds the application for a
:class:`~periscope.server.config.ServiceConfig`; ``periscope serve`` runs it
with uvicorn. Modules, one job each: ``config`` (settings), ``app``
(assembly, health, the page), ``api`` (the ``/v1`` routes), ``uploads``
(safe names, setup and options), ``limits``, ``auth``, ``errors``,
``models`` and ``views`` (JSON bodies), ``jobs_store`` (SQLite),
``workers`` (the process pool), ``worker_main`` (inside a worker) and
``cluster_pool`` (jobs on a Dask cluster instead).
"""
