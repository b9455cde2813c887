"""The periscope HTTP service (FastAPI + uvicorn).

Arrives with the service issue; nothing is importable from here yet.
"""
