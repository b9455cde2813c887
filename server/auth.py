"""Optional API keys: ``Authorization: Bearer <key>`` on every ``/v1`` route.

With keys, each job belongs to the key that submitted it: the job's record
keeps the key's SHA-256 (:func:`key_owner`, never the key), and a key sees,
downloads and deletes only its own jobs; an admin key
(``PERISCOPE_ADMIN_KEYS``) sees every job. Without keys there is one owner,
everyone.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass

from fastapi import Request
from periscope.server.errors import ApiError


@dataclass(frozen=True)
class Caller:
    """Who made a request.

    Attributes
    ----------
    owner : str or None
        The SHA-256 (hex) of the caller's key; None without keys.
    admin : bool
        Whether the caller may see every job (always, without keys).
    """

    owner: str | None
    admin: bool

    def may_see(self, owner: str | None) -> bool:
        """Whether this caller may see a job of ``owner``."""
        return self.admin or owner == self.owner


def key_owner(key: str) -> str:
    """What a job records of the key that submitted it."""
    return hashlib.sha256(key.encode()).hexdigest()


def _matching(token: str, keys: frozenset[str]) -> str | None:
    found = None
    for key in keys:  # every key compared, in constant time per key
        if hmac.compare_digest(token.encode(), key.encode()):
            found = key
    return found


def identify(header: str | None, keys: frozenset[str], admin_keys: frozenset[str]) -> Caller | None:
    """The caller an ``Authorization`` header names; None when it carries no accepted key."""
    if not keys and not admin_keys:
        return Caller(owner=None, admin=True)
    scheme, _, token = (header or "").partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        return None
    admin = _matching(token, admin_keys)
    if admin is not None:
        return Caller(owner=key_owner(admin), admin=True)
    key = _matching(token, keys)
    return Caller(owner=key_owner(key), admin=False) if key is not None else None


def check_key(header: str | None, keys: frozenset[str]) -> bool:
    """Whether an ``Authorization`` header carries one of ``keys`` (always, without keys)."""
    return identify(header, keys, frozenset()) is not None


async def require_key(request: Request) -> None:
    """FastAPI dependency: ``401`` unless the request carries a valid key; sets ``state.caller``."""
    config = request.app.state.config
    caller = identify(request.headers.get("authorization"), config.api_keys, config.admin_keys)
    if caller is None:
        raise ApiError(
            401,
            "unauthorized",
            "missing or wrong API key (send Authorization: Bearer <key>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    request.state.caller = caller


def caller_of(request: Request) -> Caller:
    """The :class:`Caller` that :func:`require_key` found."""
    return request.state.caller
