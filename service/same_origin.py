"""Without a token, the API answers only its own machine and its own pages.

A `serve` without a token listens on loopback only (server.py refuses anything else), but
any web page the user opens can still send requests to 127.0.0.1: a cross-site form POST
(no preflight: form or text/plain bodies), or a page of a domain that resolves to 127.0.0.1
(DNS rebinding, which reads the answers too). So, when serve has no token:

- every request needs a loopback ``Host`` (localhost, 127.0.0.0/8, ::1; any port), else 403;
- a state-changing request (any method but GET, HEAD, OPTIONS) with an ``Origin`` needs that
  Origin to be the service itself (``http://`` + its Host), else 403; one without an Origin
  (curl, the `warpshade` client) needs a JSON or ``application/octet-stream`` body type,
  which no cross-site page can send without a preflight that this server never grants,
  else 415.

With a token none of this applies: a browser never attaches a bearer token by itself.
"""
from __future__ import annotations

import ipaddress

from .api_errors import error_response

SAFE_METHODS = ("GET", "HEAD", "OPTIONS")
BODY_TYPES = ("application/json", "application/octet-stream")


def is_loopback(host: str) -> bool:
    """Whether a host name or address is this machine's loopback."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def loopback_host(host: str) -> bool:
    """Whether a Host header's name (without its port) names this machine's loopback."""
    name = host.strip().lower()
    if name.startswith("["):  # [::1]:8470
        name = name[1:name.find("]")] if "]" in name else name
    elif name.count(":") == 1:
        name = name.rsplit(":", 1)[0]
    return is_loopback(name)


def refusal(method: str, headers: dict[str, str]) -> tuple[int, str] | None:
    """(status, detail) refusing a request to a server without a token, or None."""
    host = headers.get("host")
    if host is not None and not loopback_host(host):
        return 403, (f"Host: {host!r} is not this machine; without a token the service "
                     "answers only requests to localhost (set WARPSHADE_TOKEN to serve others)")
    if method in SAFE_METHODS:
        return None
    origin = headers.get("origin")
    if origin is not None:
        own = {f"{scheme}://{host}".lower() for scheme in ("http", "https")} if host else set()
        if origin.lower() not in own:
            return 403, (f"Origin: {origin!r} is not this service; without a token only its "
                         "own pages may change anything")
        return None
    kind = headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if kind not in BODY_TYPES:
        return 415, (f"Content-Type: {kind or 'none'} is neither application/json nor "
                     "application/octet-stream; without a token a request that changes "
                     "anything must be one of them")
    return None


class SameOrigin:
    """ASGI middleware applying `refusal` to every HTTP request."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                       for k, v in scope["headers"]}
            refused = refusal(scope["method"], headers)
            if refused is not None:
                await error_response(*refused)(scope, receive, send)
                return
        await self.app(scope, receive, send)
