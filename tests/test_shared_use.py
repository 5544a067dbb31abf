"""Issue 29, "reliability under shared use": child processes die with ``defwam serve`` (item 3) and the local-origin
rules (item 7). Real processes: a ``defwam serve`` subprocess killed with SIGKILL, and small parent scripts that
start :func:`app.lifeline.tied_process_pool` workers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import pytest

from app.testing import ROOT, free_port

CHROMIUM = Path("/usr/bin/chromium")
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")


# ---------------------------------------------------------------------------------------------- /proc helpers
def _stat(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of ``pid`` from /proc/<pid>/stat; None if it is gone."""
    try:
        st = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = st.rsplit(")", 1)[1].split()
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    s = _stat(pid)
    return s is not None and s[0] not in ("Z", "X")


def descendants(pid: int) -> list[int]:
    """Every living process below ``pid`` (children, grandchildren, ...), from /proc."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            s = _stat(int(d))
            if s is not None:
                kids.setdefault(s[1], []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return [p for p in out if alive(p)]


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:160]
    except OSError:
        return "?"


def wait_gone(pids, timeout: float) -> tuple[float, list[int]]:
    """Seconds until every pid in ``pids`` is gone (or ``timeout``), and those still alive then."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        left = [p for p in pids if alive(p)]
        if not left:
            return time.monotonic() - t0, []
        time.sleep(0.02)
    return time.monotonic() - t0, [p for p in pids if alive(p)]


def _reap(pids) -> None:
    """Clean up after a failed assertion: SIGKILL the given (recorded) pids that are still alive."""
    for p in pids:
        if alive(p):
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass


# ---------------------------------------------------------------------------------------------- item 3
PARENT = textwrap.dedent("""
    import os, sys, threading, time
    sys.path.insert(0, {root!r})
    from app.lifeline import tied_process_pool, parent_death_signal
    mode = sys.argv[1]
    box = {{}}
    def start():
        box["pool"] = pool = tied_process_pool(1)
        box["pid"], box["sig"] = pool.submit(os.getpid).result(), pool.submit(parent_death_signal).result()
    if mode == "main":
        start()
    else:  # started from a short-lived thread, which ends before the parent does
        t = threading.Thread(target=start); t.start(); t.join()
        time.sleep(0.5)
    pool = box["pool"]
    assert pool.submit(os.getpid).result() == box["pid"]  # the worker outlived the thread that started it
    if mode == "main":
        pool.submit(sum, range(10 ** 12))  # busy in C code, holding its GIL: only the kernel's signal can end it
    else:
        pool.submit(time.sleep, 600)
    time.sleep(0.3)
    print(box["pid"], box["sig"], flush=True)
    time.sleep(600)
""")


@pytest.mark.parametrize("mode", ["main", "thread"])
def test_tied_pool_worker_dies_with_its_parent(mode):
    """A tied worker started from the parent's main thread carries PR_SET_PDEATHSIG=SIGKILL and dies at once when
    the parent is SIGKILLed, even while it is busy in C code; one started from another thread gets no
    parent-death signal (the kernel would send it when that thread ends: it must survive that) and is ended by
    its getppid watchdog instead."""
    p = subprocess.Popen([sys.executable, "-c", PARENT.format(root=str(ROOT)), mode], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    kids: list[int] = []
    try:
        line = p.stdout.readline()
        assert line, p.stderr.read()
        wpid, sig = map(int, line.split())
        kids = descendants(p.pid)
        assert wpid in kids and alive(wpid)
        assert sig == (signal.SIGKILL if mode == "main" else 0)
        p.kill()
        p.wait()
        # main: the kernel's signal; thread: the watchdog sees the new parent within POLL_S
        took, left = wait_gone(kids, 10.0)
        print(f"tied worker ({mode}) gone {took:.3f} s after the parent's SIGKILL")
        assert left == [], [(k, cmdline(k)) for k in left]
        assert took < (1.0 if mode == "main" else 3.0), took
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        _reap(kids)


def test_tie_to_parent_exits_when_the_parent_is_already_gone():
    """The race a parent-death signal cannot cover: the parent died before the worker armed it."""
    code = ("import sys; sys.path.insert(0, %r); from app.lifeline import tie_to_parent; tie_to_parent(1); "
            "import time; time.sleep(30); print('still here')") % str(ROOT)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "still here" not in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert time.monotonic() - t0 < 20


def _serve(tmp_path: Path, *extra: str, env: dict | None = None) -> tuple[subprocess.Popen, int, Path]:
    api = free_port()
    cmd = [sys.executable, "-m", "defwam.cli", "serve", "--port", str(free_port()), "--api-port", str(api),
           "--sessions", str(tmp_path / "sessions"), "--checkpoint-dir", str(tmp_path / "ck"), *extra]
    log = tmp_path / f"serve-{api}.log"
    with open(log, "w") as f:
        p = subprocess.Popen(cmd, cwd=ROOT, env=env or ENV, stdout=f, stderr=subprocess.STDOUT)
    t0 = time.time()
    while True:
        assert p.poll() is None, log.read_text()
        assert time.time() - t0 < 90, log.read_text()
        try:
            if httpx.get(f"http://127.0.0.1:{api}/api/health", timeout=5).status_code == 200 and "REST API" in log.read_text():
                return p, api, log
        except httpx.HTTPError:
            pass
        time.sleep(0.2)


@pytest.mark.parametrize("screenshots", [False, pytest.param(True, marks=[
    pytest.mark.browser, pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian chromium")])])
def test_kill9_of_the_server_leaves_no_process_running(tmp_path, screenshots):
    """``kill -9`` of ``defwam serve`` after a large body went to its parser process: the parser, the resource
    tracker (and, with screenshots, Playwright's driver and every Chromium process) are gone within seconds."""
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="dwt", dir="/tmp"))  # short: Chromium's socket path must fit 108 bytes
    extra = ("--render-port", str(free_port())) if screenshots else ("--no-screenshots",)
    p, api, log = _serve(tmp_path, *extra, env=dict(ENV, TMPDIR=str(tmp)))
    kids: list[int] = []
    try:
        body = b'{"task": "rope"' + b" " * (2 << 20) + b"}"  # 2 MiB: parsed in the parser process
        r = httpx.post(f"http://127.0.0.1:{api}/api/sessions", content=body, headers={"content-type": "application/json"},
                       timeout=60)
        assert r.status_code == 201, r.text
        if screenshots:
            t0 = time.time()
            while not httpx.get(f"http://127.0.0.1:{api}/api/health").json()["renderer"]:
                assert time.time() - t0 < 90, log.read_text()
                time.sleep(0.2)
        kids = descendants(p.pid)
        names = " | ".join(cmdline(k) for k in kids)
        assert "spawn_main" in names and "resource_tracker" in names, names
        if screenshots:
            assert "chromium" in names and "playwright" in names, names
        p.kill()
        p.wait()
        took, left = wait_gone(kids, 10.0)
        print(f"{len(kids)} processes of the server gone {took:.3f} s after its SIGKILL")
        assert left == [], [(k, cmdline(k)) for k in left]
        assert took < 5.0, took
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        _reap(kids)
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- item 7
@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    from app.backend import Backend
    from app.service import Service

    root = tmp_path_factory.mktemp("shared")
    s = Service(root / "sessions", root / "ck", backend=Backend())
    yield s
    s.shutdown(timeout=5)


def _app_client(svc, guard=None, base="http://127.0.0.1:8000"):
    from fastapi.testclient import TestClient

    from app.api import create_app

    return TestClient(create_app(svc, guard=guard), base_url=base)


def test_only_the_servers_own_origins_and_allowed_ones_may_write(svc):
    from app.guard import Guard

    guard = Guard("127.0.0.1", ports=[8000, 8080], allow_origins=["https://Inspector.lab"])
    with _app_client(svc, guard) as c:
        def post(origin):
            return c.post("/api/sessions", json={"task": "rope"}, headers={"Origin": origin})

        for own in ("http://127.0.0.1:8000", "http://localhost:8080", "http://[::1]:8000", "http://LOCALHOST:8080/",
                    "https://inspector.lab", "https://inspector.lab:443"):
            r = post(own)
            assert r.status_code == 201, (own, r.text)
        n = len(c.get("/api/sessions").json())
        for foreign in ("http://localhost:3000", "http://127.0.0.1:8001", "http://localhost", "https://127.0.0.1:8000",
                        "http://evil.example:8000", "http://inspector.lab", "https://inspector.lab:8443", "null",
                        "file://", "http://u@localhost:8000", "http://localhost:8000/page", "http://localhost:99999"):
            r = post(foreign)
            assert r.status_code == 403 and "cross-origin" in r.json()["detail"], (foreign, r.status_code, r.text)
            assert "--allow-origin" in r.json()["detail"]
        assert len(c.get("/api/sessions").json()) == n  # nothing written
        assert c.get("/api/sessions", headers={"Origin": "http://localhost:3000"}).status_code == 200  # reads stay open
    with _app_client(svc, Guard("127.0.0.1"), base="http://127.0.0.1:8000") as c:  # no ports known: the one addressed
        assert c.post("/api/sessions", json={"task": "rope"}, headers={"Origin": "http://localhost:8000"}).status_code == 201
        assert c.post("/api/sessions", json={"task": "rope"}, headers={"Origin": "http://localhost:8080"}).status_code == 403
    with pytest.raises(ValueError, match="not an origin"):
        Guard("127.0.0.1", allow_origins=["inspector.lab"])


def test_ui_websocket_refuses_another_local_port(tmp_path):
    import viser
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from app.guard import Guard, guard_viser

    guard = Guard("127.0.0.1")
    with guard_viser(guard):
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    port = server.get_port()
    guard.add_port(port)
    proto = [f"viser-v{viser.__version__}"]
    try:
        with pytest.raises(InvalidStatus) as e:  # a page of another app on this machine
            connect(f"ws://127.0.0.1:{port}/", origin=f"http://localhost:{port + 1}", subprotocols=proto, proxy=None,
                    open_timeout=10)
        assert e.value.response.status_code == 403
        with connect(f"ws://127.0.0.1:{port}/", origin=f"http://localhost:{port}", subprotocols=proto, proxy=None,
                     open_timeout=10) as ws:
            assert ws.recv(timeout=10)
    finally:
        server.stop()


def test_json_bodies_must_be_sent_as_application_json(svc):
    with _app_client(svc) as c:
        n = len(c.get("/api/sessions").json())
        body = json.dumps({"task": "rope"})
        for ct in ("text/plain", "text/plain;charset=UTF-8", "application/x-www-form-urlencoded", "multipart/form-data",
                   "application/jsonx", None):
            r = c.post("/api/sessions", content=body, headers={"content-type": ct} if ct else {})
            assert r.status_code == 415, (ct, r.status_code, r.text)
            assert "application/json" in r.json()["detail"] and ("none was given" if ct is None else ct) in r.json()["detail"]
        r = c.post("/api/sessions", content="{not json", headers={"content-type": "text/plain"})
        assert r.status_code == 415  # refused before parsing: not a 422 of the bad JSON
        assert len(c.get("/api/sessions").json()) == n
        for ct in ("application/json", "application/json; charset=utf-8", "Application/JSON"):
            r = c.post("/api/sessions", content=body, headers={"content-type": ct})
            assert r.status_code == 201, (ct, r.text)
        sid = r.json()["id"]
        r = c.patch(f"/api/sessions/{sid}", content=json.dumps({"name": "x"}), headers={"content-type": "text/plain"})
        assert r.status_code == 415
        assert c.post(f"/api/jobs/nosuch/cancel").status_code == 404  # bodiless routes are unaffected
        spec = c.get("/openapi.json").json()
        for path, method in [("/api/sessions", "post"), ("/api/rollouts", "post"), ("/api/sessions/{sid}/goal", "put")]:
            assert spec["paths"][path][method]["responses"]["415"]["content"]["application/json"]["schema"][
                "$ref"].endswith("/ErrorOut")


def test_health_without_the_token_tells_nothing_but_ok(svc):
    from app.guard import Guard

    guard = Guard("0.0.0.0", token="s3cret-token", allow_hosts=["inspector.lab"])
    with _app_client(svc, guard, base="http://inspector.lab") as c:
        for kw in ({}, {"headers": {"Authorization": "Bearer wrong"}}, {"params": {"token": "wrong"}}):
            r = c.get("/api/health", **kw)
            assert r.status_code == 200 and r.json() == {"status": "ok"}, (kw, r.text)
        full = c.get("/api/health", headers={"Authorization": "Bearer s3cret-token"}).json()
        assert full["status"] == "ok" and {"sessions", "jobs", "limits", "renderer"} <= set(full)
        assert "sessions" in c.get("/api/health", params={"token": "s3cret-token"}).json()
        assert "sessions" in c.get("/api/health").json()  # the cookie the ?token= link set
    with _app_client(svc) as c:  # no token (loopback): details for everyone, as before
        assert "sessions" in c.get("/api/health").json()


def test_banner_prints_a_generated_token_once_and_a_given_one_never():
    from app.cli import banner

    text = "\n".join(banner("0.0.0.0", 8080, 8000, "gen-TOKEN-123", True))
    assert text.count("gen-TOKEN-123") == 1 and "?token=gen" not in text
    text = "\n".join(banner("127.0.0.1", 8080, 8000, "mine-TOKEN-456", False))
    assert "mine-TOKEN-456" not in text and "not shown" in text
    assert "token" not in "\n".join(banner("127.0.0.1", 8080, 8000, None, False))


def test_serve_in_token_mode_hides_the_token_and_guards_the_render_server(tmp_path):
    """A real ``defwam serve`` with ``DEFWAM_TOKEN`` (and the headless renderer where Chromium exists): the
    token is not in its output, health tells nothing without it, and the private render server refuses
    requests without its own token while screenshots (its browser) still work."""
    import tempfile

    from app.testing import tiny_checkpoint

    tiny_checkpoint(tmp_path / "ck")
    tok = "user-chosen-token-7f3a"
    shots = CHROMIUM.exists()
    rport = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="dwt", dir="/tmp"))
    extra = ("--render-port", str(rport)) if shots else ("--no-screenshots",)
    p, api, log = _serve(tmp_path, *extra, env=dict(ENV, DEFWAM_TOKEN=tok, TMPDIR=str(tmp)))
    kids: list[int] = []
    c = httpx.Client(timeout=120)  # a first session on a busy machine takes longer than httpx's 5 s
    try:
        base = f"http://127.0.0.1:{api}"
        auth = {"Authorization": f"Bearer {tok}"}
        assert c.get(f"{base}/api/health").json() == {"status": "ok"}
        assert c.get(f"{base}/api/sessions").status_code == 401
        sid = c.post(f"{base}/api/sessions", json={"task": "rope"}, headers=auth).json()["id"]
        if shots:
            t0 = time.time()
            while not c.get(f"{base}/api/health", headers=auth).json()["renderer"]:
                assert time.time() - t0 < 90, log.read_text()
                time.sleep(0.2)
            r = c.get(f"http://127.0.0.1:{rport}/")
            assert r.status_code == 401, r.text
            assert r.headers.get("connection") == "close"  # the server hangs up after a refusal: no socket reuse
            assert c.get(f"http://127.0.0.1:{rport}/", params={"token": tok}).status_code == 401  # not the user's
            r = c.post(f"{base}/api/screenshots", json={"session_id": sid, "width": 160, "height": 120},
                           headers=auth)
            assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n", r.text[:300]
        kids = descendants(p.pid)
        assert tok not in log.read_text() and "not shown" in log.read_text(), log.read_text()
    finally:
        c.close()
        p.kill()
        p.wait()
        wait_gone(kids, 10.0)
        _reap(kids)
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    assert tok not in log.read_text()


def test_read_timeouts_close_half_open_and_stalled_requests(tmp_path):
    """``--read-timeout 2``: connections that send nothing or half a head are closed (408 for half a head), a
    body that stalls gets 408, while a keep-alive connection idle longer than the read timeout (but within
    uvicorn's 5 s keep-alive) still serves its next request."""
    import socket

    def get_health(so) -> bytes:
        so.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data = b""
        while b"\r\n\r\n" not in data or not data.rstrip().endswith(b"}"):
            chunk = so.recv(4096)
            assert chunk, data
            data += chunk
        return data

    def read_all(so) -> bytes:
        data = b""
        while chunk := so.recv(4096):
            data += chunk
        return data

    p, api, log = _serve(tmp_path, "--no-screenshots", "--read-timeout", "2")
    socks = []
    try:
        t0 = time.monotonic()
        idle = [socket.create_connection(("127.0.0.1", api), timeout=30) for _ in range(50)]
        half = socket.create_connection(("127.0.0.1", api), timeout=30)
        half.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # no blank line: the head never ends
        stall = socket.create_connection(("127.0.0.1", api), timeout=30)
        stall.sendall(b"POST /api/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 100\r\n\r\n{\"task\": ")
        keep = socket.create_connection(("127.0.0.1", api), timeout=30)
        socks = [*idle, half, stall, keep]
        assert get_health(keep).startswith(b"HTTP/1.1 200")
        assert all(s.recv(1) == b"" for s in idle)  # closed by the server
        took = time.monotonic() - t0
        head = read_all(half)  # until the server closes it
        assert head.startswith(b"HTTP/1.1 408") and b"request head not complete" in head, head
        body = read_all(stall)
        assert body.startswith(b"HTTP/1.1 408") and b"stalled" in body, body
        print(f"50 idle connections closed {took:.2f} s after opening (read timeout 2 s)")
        assert 1.9 < took < 10.0, took
        time.sleep(max(0.0, 3.0 - (time.monotonic() - t0)))  # idle 3 s > read timeout, < keep-alive 5 s
        assert get_health(keep).startswith(b"HTTP/1.1 200")
    finally:
        for so in socks:
            so.close()
        p.kill()
        p.wait()


def test_serve_flags_allow_origin_and_read_timeout_are_checked():
    import argparse

    from app.cli import _check_args, add_arguments

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    _check_args(ap.parse_args(["--allow-origin", "https://inspector.lab", "--allow-origin", "http://10.0.0.5:9000"]))
    for bad in (["--allow-origin", "inspector.lab"], ["--allow-origin", "*"], ["--allow-origin", "http://a/b"],
                ["--read-timeout", "0"], ["--read-timeout", "-1"]):
        with pytest.raises(ValueError):
            _check_args(ap.parse_args(bad))
