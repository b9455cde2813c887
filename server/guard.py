"""The ``Host`` and ``Origin`` checks, before anything else sees a request.

* ``Host``: a request whose ``Host`` header is not one of the trusted names
  (:attr:`~periscope.server.config.ServiceConfig.trusted_hosts`: by default
  the loopback names and the bound address; ``--allowed-hosts``) is
  answered ``400 invalid_host``. This stops DNS rebinding: a page on
  another site whose name was pointed at this machine sends that name.
* ``Origin``: a state-changing request (``POST``, ``PUT``, ``PATCH``,
  ``DELETE``) that carries an ``Origin`` header is refused ``403
  forbidden_origin`` unless the origin is the server's own (the scheme and
  ``Host`` of the request) or one of the CORS origins. Browsers send
  ``Origin`` on every cross-site ``POST``, including the "simple" form
  posts CORS does not preflight; clients that are not browsers send none.
"""

from __future__ import annotations

from collections.abc import Sequence

from periscope.server.errors import error_response
from starlette.types import ASGIApp, Receive, Scope, Send

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def host_name(header: str) -> str:
    """The name in a ``Host`` header: lowercased, without port or IPv6 brackets."""
    text = header.strip().lower()
    if text.startswith("["):
        return text[1 : text.find("]")] if "]" in text else text
    name, sep, port = text.rpartition(":")
    return name if sep and port.isdigit() and ":" not in name else text


def host_allowed(name: str, trusted: Sequence[str]) -> bool:
    """Whether ``name`` matches a trusted entry (``*``, ``*.domain`` or a name)."""
    for entry in trusted:
        if entry == "*" or entry == name:
            return True
        if entry.startswith("*.") and name.endswith(entry[1:]):
            return True
    return False


def _header(scope: Scope, key: bytes) -> str | None:
    for name, value in scope.get("headers", []):
        if name == key:
            return value.decode("latin-1")
    return None


class GuardMiddleware:
    """Refuse untrusted ``Host`` headers (400) and foreign origins of state changes (403)."""

    def __init__(self, app: ASGIApp, *, hosts: Sequence[str], cors_origins: Sequence[str]) -> None:
        self.app = app
        self.hosts = tuple(hosts)
        self.origins = frozenset(o.rstrip("/").lower() for o in cors_origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = _header(scope, b"host")
        if host is None or not host_allowed(host_name(host), self.hosts):
            shown = (host or "")[:100]
            response = error_response(
                400,
                "invalid_host",
                f"Host '{shown}' is not a name this server answers to (see --allowed-hosts)",
            )
            await response(scope, receive, send)
            return
        origin = _header(scope, b"origin")
        if scope["method"] in STATE_CHANGING and origin is not None:
            own = f"{scope.get('scheme', 'http')}://{host.strip().lower()}"
            seen = origin.strip().rstrip("/").lower()
            if seen != own and seen not in self.origins:
                response = error_response(
                    403,
                    "forbidden_origin",
                    f"requests from the origin '{origin[:100]}' may not change anything here "
                    "(see PERISCOPE_CORS_ORIGINS)",
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
