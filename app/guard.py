"""Network guards of ``defwam serve``: Host / Origin allow-list, an access token beyond loopback, body caps.

- :class:`Guard` decides per request (REST or the viser UI's HTTP / websocket): the ``Host`` header must name
  an allowed host (DNS-rebinding protection), a request that changes state (POST / PUT / PATCH / DELETE, and
  every websocket handshake) carrying an ``Origin`` must come from this server's own origins (no cross-site
  uploads or UI control from another web page, including another app on ``localhost``), and when a token is
  set every request except the public ones (``/api/health``, ``/docs``, ``/openapi.json``) must present it:
  ``Authorization: Bearer <token>``, an ``X-Defwam-Token`` header, the ``defwam_token`` cookie, or ``?token=``
  in the URL (which also sets that cookie, ``HttpOnly; SameSite=Strict``, so a browser opened with
  ``?token=...`` keeps working). ``/api/health`` without the token tells only that the server is up.
- :class:`GuardMiddleware` applies a guard to an ASGI app (FastAPI); :func:`guard_viser` to viser's
  websocket server (its ``process_request`` hook).
- :class:`BodyLimitMiddleware` refuses bodies above a cap with 413 before they are parsed: a too large
  ``Content-Length`` at once, a chunked body as soon as the bytes received pass the cap.

- :func:`timed_h11_protocol`: uvicorn's h11 protocol with a deadline on the request head (a connection that
  opens and sends no complete head within the read timeout is closed; uvicorn itself has none), and
  :class:`BodyLimitMiddleware` answers 408 when a body pauses longer than the read timeout.

Allowed hosts: always ``localhost``, ``127.0.0.1``, ``::1``; the bind address when it is a specific one; for a
wildcard bind (``0.0.0.0`` / ``::``) also this machine's host name, FQDN and their addresses; plus any given
with ``--allow-host`` (``*`` allows every host, the Origin check then only compares against the Host).

Own origins: ``http://<allowed host>:<port>`` for the ports this server listens on (``Guard(ports=...)`` /
:meth:`Guard.add_port`: the REST API and the UI, so the UI page and ``/docs`` may call either), or, for a guard
that knows no ports, the port the request was sent to; plus the exact origins given with ``--allow-origin``
(e.g. ``https://inspector.lab`` behind a TLS proxy). ``Origin: null`` and any other origin are refused.
"""

from __future__ import annotations

import hmac
import http
import json
import secrets
import socket
from collections.abc import Iterable, Mapping
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

LOOPBACK = ("localhost", "127.0.0.1", "::1")
PUBLIC_PATHS = ("/api/health", "/docs", "/docs/oauth2-redirect", "/openapi.json", "/redoc")
COOKIE = "defwam_token"
UNSAFE_METHODS = ("POST", "PUT", "PATCH", "DELETE")


def is_loopback(host: str) -> bool:
    """True for loopback bind addresses (127.0.0.0/8, ::1, localhost)."""
    h = host.strip("[]").lower()
    return h in ("localhost", "::1") or h.startswith("127.")


def _norm(host: str) -> str:
    return host.strip().strip("[]").rstrip(".").lower()


def host_of(header: str) -> str:
    """Host name of a ``Host`` header value (``name``, ``name:port``, ``[v6]:port``), lowercase."""
    h = header.strip()
    if h.startswith("["):
        return _norm(h[1:h.find("]")] if "]" in h else h)
    if h.count(":") == 1:
        h = h.split(":", 1)[0]
    return _norm(h)


def port_of(header: str) -> int | None:
    """Port of a ``Host`` header value (None when it names none or a bad one)."""
    h = header.strip()
    if h.startswith("["):  # [v6] or [v6]:port
        rest = h[h.find("]") + 1:] if "]" in h else ""
    else:  # name or name:port (a bare v6 address has no port)
        rest = h[h.find(":"):] if h.count(":") == 1 else ""
    p = rest[1:] if rest.startswith(":") else ""
    return int(p) if p.isdigit() and 0 < int(p) < 65536 else None


def normalize_origin(origin: str) -> str | None:
    """``scheme://host:port`` of an ``Origin`` value (lowercase, explicit port, IPv6 in brackets), or None when it
    is not an http(s) origin (``null``, another scheme, a path, a user, a bad port)."""
    try:
        o = urlsplit(origin.strip())
        port = o.port
    except ValueError:
        return None
    if o.scheme not in ("http", "https") or not o.hostname or o.username is not None or o.password is not None:
        return None
    if o.path not in ("", "/") or o.query or o.fragment:
        return None
    h = _norm(o.hostname)
    if not h:
        return None
    port = port if port is not None else (443 if o.scheme == "https" else 80)
    return f"{o.scheme}://{'[' + h + ']' if ':' in h else h}:{port}"


def allowed_hosts(bind_host: str, extra: Iterable[str] = ()) -> set[str]:
    """The Host names accepted for a server bound to ``bind_host`` (see the module docstring)."""
    out = set(LOOPBACK)
    b = _norm(bind_host)
    if b in ("0.0.0.0", "::", ""):
        names = {socket.gethostname(), socket.getfqdn()}
        for n in list(names):
            try:
                names.update(ai[4][0] for ai in socket.getaddrinfo(n, None))
            except OSError:
                pass
        out.update(_norm(n) for n in names if n)
    else:
        out.add(b)
    out.update(_norm(e) for e in extra if e)
    return out


class Guard:
    """Host / Origin / token checks for one server (see the module docstring).

    Args:
        bind_host: the address the servers bind to (loopback by default).
        token: access token; None: no token needed (only sensible on loopback; ``defwam serve`` refuses to bind
            beyond loopback without one).
        allow_hosts: extra allowed Host names (``*``: any).
        allow_origins: extra allowed origins (``scheme://host[:port]``, exact; ValueError for anything else).
        ports: the ports this server listens on (its own origins; more with :meth:`add_port`). None / empty: the
            port each request was sent to.
    """

    def __init__(self, bind_host: str = "127.0.0.1", *, token: str | None = None, allow_hosts: Iterable[str] = (),
                 allow_origins: Iterable[str] = (), ports: Iterable[int] = ()) -> None:
        allow_hosts = list(allow_hosts)
        extra = [h for h in allow_hosts if h != "*"]
        self.any_host = "*" in allow_hosts
        self.hosts = allowed_hosts(bind_host, extra)
        self.token = token or None
        self.allow_origins: set[str] = set()
        for o in allow_origins:
            n = normalize_origin(o)
            if n is None:
                raise ValueError(f"not an origin: {o!r} (expected scheme://host[:port], e.g. https://inspector.lab)")
            self.allow_origins.add(n)
        self.ports: set[int] = {int(p) for p in ports}

    def add_port(self, port: int) -> None:
        """Accept origins of one more port of this server (e.g. the UI's, known once it is bound)."""
        self.ports.add(int(port))

    def origin_ok(self, origin: str, host_header: str) -> bool:
        """Whether ``origin`` is one of this server's own origins or an allowed one (see the module docstring)."""
        n = normalize_origin(origin)
        if n is None:
            return False
        if n in self.allow_origins:
            return True
        scheme, rest = n.split("://", 1)
        oh, _, port = rest.rpartition(":")
        oh = oh.strip("[]")
        if scheme != "http":  # this server speaks plain HTTP; a TLS proxy in front is an --allow-origin
            return False
        if not (oh == host_of(host_header) or (not self.any_host and oh in self.hosts)):
            return False
        own = self.ports or {port_of(host_header) or 80}
        return int(port) in own

    def describe_origins(self) -> str:
        ports = ", ".join(str(p) for p in sorted(self.ports)) or "this one"
        extra = f"; or {', '.join(sorted(self.allow_origins))}" if self.allow_origins else ""
        return f"http://<localhost | 127.0.0.1 | [::1] | an allowed host>:<port {ports}>{extra}"

    @staticmethod
    def new_token() -> str:
        return secrets.token_urlsafe(24)

    def token_ok(self, headers: Mapping[str, str], query: str = "") -> tuple[bool, bool]:
        """(token presented and right, came from the query string)."""
        t = self.token
        assert t is not None
        auth = headers.get("authorization", "")
        cands = []
        if auth.lower().startswith("bearer "):
            cands.append((auth[7:].strip(), False))
        if headers.get("x-defwam-token"):
            cands.append((headers["x-defwam-token"].strip(), False))
        if headers.get("cookie"):
            try:
                c = SimpleCookie()
                c.load(headers["cookie"])
                if COOKIE in c:
                    cands.append((c[COOKIE].value, False))
            except Exception:
                pass
        if query:
            for v in parse_qs(query).get("token", [])[:1]:
                cands.append((v, True))
        for v, from_query in cands:
            if hmac.compare_digest(v.encode(), t.encode()):
                return True, from_query
        return False, False

    def check(self, method: str, path: str, headers: Mapping[str, str], query: str = "", websocket: bool = False
              ) -> tuple[int, str, bool]:
        """``(status, message, set_cookie)``: status 0 lets the request through (``set_cookie``: it carried a
        right ``?token=``, so the response should set the cookie); else 401 / 403 with the reason.
        ``headers``: lowercase names."""
        host = host_of(headers.get("host", ""))
        if not host:
            return 403, "request has no Host header", False
        if not self.any_host and host not in self.hosts:
            return 403, (f"Host {host!r} is not allowed (DNS-rebinding protection); allowed: {sorted(self.hosts)}; "
                         "start with --allow-host NAME to add one"), False
        origin = headers.get("origin")
        if origin is not None and (websocket or method.upper() in UNSAFE_METHODS):
            if not self.origin_ok(origin, headers.get("host", "")):
                return 403, (f"cross-origin request from {origin[:100]!r} refused (Origin must be this server's own: "
                             f"{self.describe_origins()}; start with --allow-origin ORIGIN to add one)"), False
        if self.token is None:
            return 0, "", False
        good, from_query = self.token_ok(headers, query)
        if not websocket and path in PUBLIC_PATHS:  # open to all; /docs?token=... still sets the cookie for its calls
            return 0, "", good and from_query
        if not good:
            return 401, ("missing or wrong access token: send 'Authorization: Bearer <token>' or open the URL with "
                         "?token=<token> (printed by defwam serve)"), False
        return 0, "", from_query

    def cookie_header(self) -> str:
        return f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"


def _headers(scope) -> dict[str, str]:
    """Lowercase header names -> value (the first one; several Cookie headers are joined with '; ')."""
    out: dict[str, str] = {}
    for k, v in scope.get("headers", []):
        name, val = k.decode("latin-1").lower(), v.decode("latin-1")
        if name == "cookie" and name in out:
            out[name] = f"{out[name]}; {val}"
        else:
            out.setdefault(name, val)
    return out


async def _send_json(send, status: int, detail: str, extra_headers: list[tuple[bytes, bytes]] = ()) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *extra_headers]})
    await send({"type": "http.response.body", "body": body})


class GuardMiddleware:
    """ASGI middleware applying a :class:`Guard` to every HTTP request and websocket handshake."""

    def __init__(self, app, guard: Guard) -> None:
        self.app, self.guard = app, guard

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        ws = scope["type"] == "websocket"
        status, msg, set_cookie = self.guard.check(scope.get("method", "GET"), scope.get("path", ""), _headers(scope),
                                                   scope.get("query_string", b"").decode("latin-1"), websocket=ws)
        if status:
            if ws:
                await send({"type": "websocket.close", "code": 1008, "reason": msg[:120]})
                return
            extra = [(b"www-authenticate", b"Bearer")] if status == 401 else []
            return await _send_json(send, status, msg, extra)
        if not set_cookie:
            return await self.app(scope, receive, send)
        cookie = self.guard.cookie_header().encode()

        async def send_cookie(m):
            if m["type"] == "http.response.start":
                m = dict(m, headers=list(m.get("headers", [])) + [(b"set-cookie", cookie)])
            await send(m)

        return await self.app(scope, receive, send_cookie)


class BodyTooLarge(Exception):
    """Raised from ``receive`` when a request body passes its cap (turned into a 413 by the middleware)."""


class BodyTimeout(Exception):
    """Raised from ``receive`` when a request body pauses longer than the read timeout (a 408)."""


READ_TIMEOUT_S = 20.0
"""Default read timeout (seconds): the request head must be complete, and a body may pause, at most this long."""


class BodyLimitMiddleware:
    """413 for request bodies over ``max_bytes`` (``max_upload_bytes`` on paths ending in one of
    ``upload_suffixes``), checked on ``Content-Length`` first and on the bytes actually received; 408 (and the
    connection closed) when a body stalls: no bytes for ``read_timeout`` seconds (None: wait forever)."""

    def __init__(self, app, max_bytes: int, max_upload_bytes: int, upload_suffixes: tuple[str, ...] = ("/upload",),
                 read_timeout: float | None = READ_TIMEOUT_S) -> None:
        self.app, self.max_bytes, self.max_upload = app, int(max_bytes), int(max_upload_bytes)
        self.suffixes = upload_suffixes
        self.read_timeout = read_timeout

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        import asyncio

        path = scope.get("path", "")
        limit = self.max_upload if path.endswith(self.suffixes) else self.max_bytes
        msg = f"request body too large (limit {limit} bytes{' for uploads' if limit == self.max_upload else ''})"
        cl = _headers(scope).get("content-length")
        if cl is not None:
            if not cl.strip().isdigit():
                return await _send_json(send, 400, f"bad Content-Length {cl[:40]!r}")
            if int(cl) > limit:
                return await _send_json(send, 413, msg)
        seen = 0
        aborted: tuple[int, str] | None = None  # (status, message) once the body was refused
        started = False
        body_done = cl is not None and int(cl) == 0
        close = [(b"connection", b"close")]

        async def counted():
            nonlocal seen, aborted, body_done
            if body_done or self.read_timeout is None:  # after the body: waits for a disconnect, unbounded
                m = await receive()
            else:
                try:
                    m = await asyncio.wait_for(receive(), self.read_timeout)
                except asyncio.TimeoutError:
                    aborted = (408, f"request body stalled: no bytes for {self.read_timeout:g} s (read timeout)")
                    raise BodyTimeout(aborted[1]) from None
            if m["type"] == "http.request":
                seen += len(m.get("body", b""))
                if seen > limit:
                    aborted = (413, msg)
                    raise BodyTooLarge(msg)
                if not m.get("more_body", False):
                    body_done = True
            else:
                body_done = True
            return m

        async def answer():
            nonlocal started
            started = True
            await _send_json(send, aborted[0], aborted[1], close if aborted[0] == 408 else [])

        async def guarded_send(m):
            nonlocal started
            if aborted and not started:  # the app answered the aborted body itself (e.g. a 400): answer 413 / 408
                await answer()
                return
            if aborted:
                return
            if m["type"] == "http.response.start":
                started = True
            await send(m)

        try:
            await self.app(scope, counted, guarded_send)
        except BaseException as exc:  # noqa: BLE001 - also exception groups from task groups
            if not aborted:
                raise
            if not started:
                await answer()
            del exc


def timed_h11_protocol(head_timeout: float = READ_TIMEOUT_S):
    """uvicorn's h11 protocol class with a deadline on each request head: from the connection's start (or the
    first byte of a later request on it) the head must be complete within ``head_timeout`` seconds, else the
    connection is closed (with a 408 when part of a head had arrived). For ``uvicorn.Config(http=...)``.
    uvicorn's own ``timeout_keep_alive`` only bounds the idle time *after* a response, so a connection that
    never sends a full head stayed open for ever."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class TimedH11Protocol(H11Protocol):
        _head_timer = None
        _head_bytes = 0

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm_head()

        def _arm_head(self) -> None:
            if self._head_timer is None:
                self._head_bytes = 0
                self._head_timer = self.loop.call_later(head_timeout, self._head_expired)

        def _disarm_head(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def data_received(self, data: bytes) -> None:
            waiting = self.conn.their_state is h11.IDLE
            if waiting:  # a request head is (still) arriving
                self._arm_head()
                self._head_bytes += len(data)
            super().data_received(data)
            if self.conn.their_state is not h11.IDLE:
                self._disarm_head()

        def connection_lost(self, exc) -> None:
            self._disarm_head()
            super().connection_lost(exc)

        def _head_expired(self) -> None:
            self._head_timer = None
            if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
                return
            if self._head_bytes and self.conn.our_state is h11.IDLE:
                body = json.dumps({"detail": f"request head not complete within {head_timeout:g} s (read timeout)"}).encode()
                self.transport.write(b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\n"
                                     b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body))
            self.transport.close()

    TimedH11Protocol.head_timeout = head_timeout
    return TimedH11Protocol


def guard_viser(guard: Guard):
    """A context manager: viser servers created inside it check every HTTP request and websocket handshake
    with ``guard`` (by wrapping ``websockets.asyncio.server.serve``'s ``process_request`` while the server
    starts; viser binds its socket in ``ViserServer.__init__``)."""
    import contextlib

    import websockets.asyncio.server as wss
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    @contextlib.contextmanager
    def cm():
        orig = wss.serve

        def serve(handler, *args, process_request=None, **kw):
            def check(connection, request):
                hdrs = {k.lower(): v for k, v in request.headers.raw_items()}
                path, _, query = request.path.partition("?")
                ws = hdrs.get("upgrade", "").lower() == "websocket"
                status, msg, set_cookie = guard.check("GET", path, hdrs, query, websocket=ws)
                if status:
                    body = json.dumps({"detail": msg}).encode()
                    # websockets closes the connection after a process_request response: say so, or a keep-alive
                    # client reuses the dead socket for its next request ("Server disconnected without sending a
                    # response", seen in tests/test_shared_use.py's second refused request)
                    return Response(status, http.HTTPStatus(status).phrase,
                                    Headers({"Content-Type": "application/json", "Content-Length": str(len(body)),
                                             "Connection": "close"}), body)
                resp = process_request(connection, request) if process_request is not None else None
                if set_cookie and resp is not None:
                    resp.headers["Set-Cookie"] = guard.cookie_header()
                return resp

            return orig(handler, *args, process_request=check, **kw)

        wss.serve = serve
        try:
            yield
        finally:
            wss.serve = orig

    return cm()


__all__ = ["Guard", "GuardMiddleware", "BodyLimitMiddleware", "guard_viser", "allowed_hosts", "host_of", "port_of",
           "normalize_origin", "is_loopback", "timed_h11_protocol", "PUBLIC_PATHS", "COOKIE", "READ_TIMEOUT_S"]
