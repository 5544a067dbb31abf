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
