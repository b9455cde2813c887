"""The Python client of the periscope service (httpx + numpy only).

Arrives with the service issue; nothing is importable from here yet.
"""
