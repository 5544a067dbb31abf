"""Network guards of ``defwam serve``: Host / Origin allow-list, an access token beyond loopback, body caps.

- :class:`Guard` decides per request (REST or the viser UI's HTTP / websocket): the ``Host`` header must name
  an allowed host (DNS-rebinding protection), a request that changes state (POST / PUT / PATCH / DELETE, and
  every websocket handshake) carrying an ``Origin`` must come from an allowed host (no cross-site uploads or
  UI control from another web page), and when a token is set every request except the public ones
  (``/api/health``, ``/docs``, ``/openapi.json``) must present it: ``Authorization: Bearer <token>``, an
  ``X-Defwam-Token`` header, the ``defwam_token`` cookie, or ``?token=`` in the URL (which also sets that
  cookie, ``HttpOnly; SameSite=Strict``, so a browser opened with ``?token=...`` keeps working).
- :class:`GuardMiddleware` applies a guard to an ASGI app (FastAPI); :func:`guard_viser` to viser's
  websocket server (its ``process_request`` hook).
- :class:`BodyLimitMiddleware` refuses bodies above a cap with 413 before they are parsed: a too large
  ``Content-Length`` at once, a chunked body as soon as the bytes received pass the cap.

Allowed hosts: always ``localhost``, ``127.0.0.1``, ``::1``; the bind address when it is a specific one; for a
wildcard bind (``0.0.0.0`` / ``::``) also this machine's host name, FQDN and their addresses; plus any given
with ``--allow-host`` (``*`` allows every host, the Origin check then only compares against the Host).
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
    """

    def __init__(self, bind_host: str = "127.0.0.1", *, token: str | None = None, allow_hosts: Iterable[str] = ()) -> None:
        extra = [h for h in allow_hosts if h != "*"]
        self.any_host = "*" in allow_hosts
        self.hosts = allowed_hosts(bind_host, extra)
        self.token = token or None

    @staticmethod
    def new_token() -> str:
        return secrets.token_urlsafe(24)

    def _token_ok(self, headers: Mapping[str, str], query: str) -> tuple[bool, bool]:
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
            o = urlsplit(origin.strip())
            oh = _norm(o.hostname or "") if o.scheme in ("http", "https") else ""
            ok = bool(oh) and (oh == host or (not self.any_host and oh in self.hosts))
            if not ok:
                return 403, f"cross-origin request from {origin[:100]!r} refused (Origin must be one of this server's hosts)", False
        if self.token is None:
            return 0, "", False
        good, from_query = self._token_ok(headers, query)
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


class BodyLimitMiddleware:
    """413 for request bodies over ``max_bytes`` (``max_upload_bytes`` on paths ending in one of
    ``upload_suffixes``), checked on ``Content-Length`` first and on the bytes actually received."""

    def __init__(self, app, max_bytes: int, max_upload_bytes: int, upload_suffixes: tuple[str, ...] = ("/upload",)) -> None:
        self.app, self.max_bytes, self.max_upload = app, int(max_bytes), int(max_upload_bytes)
        self.suffixes = upload_suffixes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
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
        exceeded = False
        started = False

        async def counted():
            nonlocal seen, exceeded
            m = await receive()
            if m["type"] == "http.request":
                seen += len(m.get("body", b""))
                if seen > limit:
                    exceeded = True
                    raise BodyTooLarge(msg)
            return m

        async def guarded_send(m):
            nonlocal started
            if exceeded and not started:  # the app answered the aborted body itself (e.g. a 400): answer 413
                started = True
                await _send_json(send, 413, msg)
                return
            if exceeded:
                return
            if m["type"] == "http.response.start":
                started = True
            await send(m)

        try:
            await self.app(scope, counted, guarded_send)
        except BaseException as exc:  # noqa: BLE001 - also exception groups from task groups
            if not exceeded:
                raise
            if not started:
                started = True
                await _send_json(send, 413, msg)
            del exc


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
                    return Response(status, http.HTTPStatus(status).phrase,
                                    Headers({"Content-Type": "application/json", "Content-Length": str(len(body))}), body)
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


__all__ = ["Guard", "GuardMiddleware", "BodyLimitMiddleware", "guard_viser", "allowed_hosts", "host_of", "is_loopback",
           "PUBLIC_PATHS", "COOKIE"]
