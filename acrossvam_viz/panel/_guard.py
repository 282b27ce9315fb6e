"""Who may open the panel's WebSocket: the panel's own pages, holding this launch's token.

viser 1.1.1 accepts a WebSocket from any page, and the socket carries the whole GUI (instructions
included) and drives it: any site open in the user's browser could read and steer the panel
(cross-site WebSocket hijacking). viser offers no hook for this: ``WebsockServer._background_worker``
calls ``websockets.asyncio.server.serve`` itself, with viser's static-file ``process_request`` only.
So while the panel's :class:`viser.ViserServer` starts, :func:`guarding` wraps ``serve`` (viser looks
it up at call time) and puts :meth:`ConnectionGuard.process_request` after viser's: a request that
viser would turn into a WebSocket is answered ``403`` unless

* its ``Origin`` is the panel's own: ``http(s)://`` 127.0.0.1, localhost or [::1], or the bound host,
  at the panel's port; on a wildcard bind (0.0.0.0, ::) the machine is reached by names the panel
  cannot know, so there the Origin must equal the request's ``Host`` (the page's own origin). A
  missing Origin is allowed: browsers always send one with a WebSocket, so it is not a web page;
* and its path is ``/<token>``, the launch's random token, which the panel's URL hands to viser's
  client (``?websocket=ws://host:port/<token>``): other local users and DNS-rebinding pages, which can
  pass the Origin test, do not know it.

Refused handshakes get no WebSocket at all, so nothing of the GUI is ever sent to them.
"""

from __future__ import annotations

import errno
import hmac
import http
import logging
import secrets
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlsplit

from websockets.asyncio.server import ServerConnection
from websockets.http11 import Request, Response

from acrossvam_core.errors import UsageError

log = logging.getLogger(__name__)
LOOPBACK = frozenset({"127.0.0.1", "localhost", "::1"})
WILDCARD = frozenset({"", "0.0.0.0", "::"})
ProcessRequest = Callable[[ServerConnection, Request], Any]
_PATCH_LOCK = threading.Lock()


def netloc(host: str, port: int) -> str:
    """``host:port`` for a URL (IPv6 literals in brackets)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class ConnectionGuard:
    """The Origin and token test of every WebSocket handshake; ``port`` is set once the server is
    bound (0 asks the OS for one), ``token`` None turns the token test off."""

    def __init__(self, host: str, port: int, token: str | None) -> None:
        self.host, self.port, self.token = host, port, token
        self.installed = False  # set when viser's serve() call got the guard

    @staticmethod
    def new_token() -> str:
        return secrets.token_urlsafe(18)

    @property
    def ws_path(self) -> str:
        return f"/{self.token}" if self.token else "/"

    def refusal(self, request: Request) -> str | None:
        """Why this handshake is refused, or None to accept it."""
        if self.token is not None:
            path = request.path.partition("?")[0]
            if not hmac.compare_digest(path.encode(), self.ws_path.encode()):
                return "missing or wrong panel token"
        origin = request.headers.get("Origin")
        if origin is None or self._origin_ok(origin, request.headers.get("Host")):
            return None
        return f"origin {origin!r} is not the panel's"

    def _origin_ok(self, origin: str, host_header: str | None) -> bool:
        try:
            url = urlsplit(origin)
            port = url.port or {"http": 80, "https": 443}.get(url.scheme)
        except ValueError:
            return False
        if url.scheme not in ("http", "https") or not url.hostname or port != self.port:
            return False
        if self.host in WILDCARD:
            return host_header is not None and url.netloc.lower() == host_header.lower()
        return url.hostname.lower() in LOOPBACK | {self.host.lower()}

    def wrap(self, inner: ProcessRequest | None) -> ProcessRequest:
        """viser's ``process_request`` (pages; None lets the handshake go on), then the guard's test."""

        def process_request(connection: ServerConnection, request: Request) -> Response | None:
            response = inner(connection, request) if inner is not None else None
            if response is not None:
                return response  # type: ignore[no-any-return]
            reason = self.refusal(request)
            if reason is None:
                return None
            log.info("panel: refused a WebSocket: %s", reason)
            return connection.respond(http.HTTPStatus.FORBIDDEN, f"{reason}\n")

        return process_request


@contextmanager
def guarding(guard: ConnectionGuard) -> Iterator[None]:
    """Start a :class:`viser.ViserServer` inside this block to have ``guard`` test its handshakes.

    Only viser's own ``serve`` call (its handler is ``WebsockServer._background_worker``'s) is
    wrapped, and only while the block runs (``ViserServer()`` returns once the server is bound);
    the block raises if viser never made that call, rather than serve a panel without the guard.
    """
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def serve(handler: Any, *args: Any, process_request: ProcessRequest | None = None, **kw: Any) -> Any:
        if getattr(handler, "__qualname__", "").startswith("WebsockServer._background_worker"):
            process_request, guard.installed = guard.wrap(process_request), True
        return original(handler, *args, process_request=process_request, **kw)

    with _PATCH_LOCK:
        ws_server.serve = serve  # type: ignore[misc,assignment]
        try:
            yield
        finally:
            ws_server.serve = original  # type: ignore[misc]
    if not guard.installed:
        raise RuntimeError("viser did not start its server through websockets' serve(): no origin guard")


def check_port_free(host: str, port: int) -> None:
    """Raise :class:`UsageError` unless ``host:port`` can be bound (viser would silently move on to
    the next free port). Binds as asyncio's server does (SO_REUSEADDR), then lets go."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        for family, kind, proto, _, addr in infos:
            with socket.socket(family, kind, proto) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind(addr)
    except OSError as err:
        why = "the port is already in use" if err.errno == errno.EADDRINUSE else (err.strerror or err)
        raise UsageError(f"cannot serve the panel on {netloc(host, port)}: {why}") from None
