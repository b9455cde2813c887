"""Optional API keys: ``Authorization: Bearer <key>`` on every ``/v1`` route."""

from __future__ import annotations

import hmac

from fastapi import Request
from periscope.server.errors import ApiError


def check_key(header: str | None, keys: frozenset[str]) -> bool:
    """Whether an ``Authorization`` header carries one of ``keys`` (always, without keys)."""
    if not keys:
        return True
    scheme, _, token = (header or "").partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return False
    token = token.strip()
    # compare with every key, in constant time per key
    return any(hmac.compare_digest(token.encode(), key.encode()) for key in keys)


async def require_key(request: Request) -> None:
    """FastAPI dependency: ``401`` unless the request carries a valid key."""
    keys: frozenset[str] = request.app.state.config.api_keys
    if not check_key(request.headers.get("authorization"), keys):
        raise ApiError(
            401,
            "unauthorized",
            "missing or wrong API key (send Authorization: Bearer <key>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
