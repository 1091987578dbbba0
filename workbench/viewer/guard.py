"""Who may drive the workbench server: its own page only.

viser (1.1) starts its websockets server itself and offers no hook for the opening handshake,
so :func:`guarded_server` wraps ``websockets.asyncio.server.serve`` for the one call viser makes
while a :class:`viser.ViserServer` starts, and chains an :class:`Access` check in front of viser's
own ``process_request``. Every HTTP request and WebSocket handshake then passes the check before
viser sees it; a refused one gets ``403 Forbidden`` and no WebSocket message ever flows. The patch
is undone as soon as the server is bound, and if viser ever stops calling that function the server
refuses to start (fail closed) rather than run unguarded.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import ipaddress
import secrets
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

COOKIE = "workbench_token"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
_PATCH_LOCK = threading.Lock()


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    return secrets.token_urlsafe(24)


def _origin(url: str) -> str:
    """``scheme://host[:port]`` of a URL, lower case, as browsers send it in ``Origin``."""
    parts = urlsplit(url.strip())
    try:
        port_ok = parts.port is None or parts.port > 0
    except ValueError:  # http://a:b, http://a:99999
        port_ok = False
    if (parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") or not port_ok
            or parts.username is not None or parts.query or parts.fragment or parts.netloc.endswith(":")):  # fmt: skip
        raise ValueError(f"{url!r} is not an origin like http://host:8080 (a port is a number, 1 to 65535)")
    return f"{parts.scheme}://{parts.netloc}".lower()


@dataclass(frozen=True)
class Access:
    """The rules a request must meet.

    On a loopback address the page's origin and ``Host`` must be ``127.0.0.1``, ``localhost`` or
    ``[::1]`` at the server's port (a web page in another tab, or one reaching the port through
    DNS rebinding, has another origin) or one of ``extra_origins``. With a ``token`` (any other
    bind address) a request must also carry it, as ``?token=…`` or the cookie the first page
    load sets, and a same-origin page at any host name is accepted.
    """

    token: str | None = None
    extra_origins: frozenset[str] = frozenset()

    @classmethod
    def for_host(cls, host: str, allow_origins: tuple[str, ...] = ()) -> Access:
        origins = frozenset(_origin(o) for o in allow_origins)
        return cls(None if is_loopback(host) else new_token(), origins)

    def _origins(self, port: int) -> set[str]:
        return {f"http://{h}:{port}" for h in LOOPBACK_NAMES} | set(self.extra_origins)

    def _hosts(self, port: int) -> set[str]:
        return {f"{h}:{port}" for h in LOOPBACK_NAMES} | {urlsplit(o).netloc for o in self.extra_origins}

    def _token_ok(self, request) -> bool:
        query = parse_qs(urlsplit(request.path).query).get("token", [])
        cookie = SimpleCookie()
        with contextlib.suppress(Exception):
            cookie.load(request.headers.get("Cookie", ""))
        given = [*query, *([cookie[COOKIE].value] if COOKIE in cookie else [])]
        return any(hmac.compare_digest(g.encode(), self.token.encode()) for g in given)

    def refusal(self, port: int, request) -> str | None:
        """Why ``request`` (a websockets ``Request``) is refused, or None."""
        host = request.headers.get("Host", "").lower()
        websocket = request.headers.get("Upgrade", "").lower() == "websocket"
        if self.token is None and host not in self._hosts(port):
            return f"unknown Host {host!r}: open the workbench at http://127.0.0.1:{port}"
        if self.token is not None and not self._token_ok(request):
            return "this workbench needs its token: open the URL with ?token=… that `workbench serve` printed"
        if websocket:
            origin = request.headers.get("Origin", "").lower()
            allowed = self._origins(port) | ({f"http://{host}"} if self.token is not None else set())
            if origin not in allowed:
                return f"WebSocket from origin {origin or '(none)'!r} refused: only the workbench's own page may connect"
        return None

    def check(self, connection, request):
        """A websockets ``process_request``: a 403 response, or None to go on."""
        port = connection.local_address[1]
        why = self.refusal(port, request)
        if why is not None:
            return connection.respond(http.HTTPStatus.FORBIDDEN, why + "\n")
        return None

    def remember(self, request, response):
        """Set the token cookie on the page a ``?token=`` URL opened, so that the page's own
        WebSocket (whose URL carries no query) is let in."""
        if self.token is not None and response is not None and "token=" in request.path:
            response.headers["Set-Cookie"] = f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        return response


@contextlib.contextmanager
def guarded_server(access: Access) -> Iterator[None]:
    """Inside this block, the websockets server that a new ``viser.ViserServer`` starts checks
    ``access`` first. Raises RuntimeError after the block if no server was guarded."""
    import websockets.asyncio.server as ws

    guarded = threading.Event()
    original = ws.serve

    def serve(handler, *args, process_request=None, **kwargs):
        inner = process_request

        def checked(connection, request):
            refused = access.check(connection, request)
            if refused is not None:
                return refused
            return access.remember(request, inner(connection, request) if inner else None)

        guarded.set()
        return original(handler, *args, process_request=checked, **kwargs)

    with _PATCH_LOCK:
        ws.serve = serve
        try:
            yield
        finally:
            ws.serve = original
    if not guarded.is_set():
        raise RuntimeError("the installed viser did not start its server through websockets.asyncio.server.serve: "
                           "the origin check could not be installed, so the workbench will not serve "
                           "(pin viser to the range in pyproject.toml)")


def check_bindable(host: str, port: int) -> None:
    """An OSError that says why ``host:port`` cannot be served, before viser tries (viser retries
    the next port on any bind error, and waits forever when none works)."""
    import errno
    import socket

    if not 0 <= port <= 65535:
        raise OSError(f"port {port} is not in 0..65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise OSError(f"cannot serve on {host!r}: {getattr(e, 'strerror', None) or e}") from None
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server does
            try:
                sock.bind(addr)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise OSError(f"port {port} is in use; stop the other server or choose --port") from None
                if e.errno == errno.EADDRNOTAVAIL:
                    raise OSError(f"{host} is not an address of this machine; use --host 127.0.0.1 or 0.0.0.0") from None
                raise OSError(f"cannot serve on {host}:{port}: {e.strerror}") from None
