"""Service hardening benchmark (issue 16), against a real ``defwam serve`` subprocess over HTTP.

    .venv/bin/python bench/service.py [--sessions 1140] [--body-mb 16] [--steps 60] [--device cpu|cuda]
                                      [--skip-threads]
    .venv/bin/python bench/service.py --minutes 10 [--kill-every 120]        # the soak alone (issue 29)

1. /api/health and GET /api/sessions latency with ``--sessions`` sessions in the store (copies of one real one).
2. Event loop under a big body: /api/health latency (median / max of probes every 20 ms from another thread)
   while a PUT goal of ``--body-mb`` MiB of JSON (just under the 16 MiB cap: ~1M points, answered 422) is
   parsed, and the time to refuse a 143 MB body (413, refused on Content-Length), with the server's RSS.
3. Job queue: one client submits single-job batches until the queue answers 429 (limit 256 by default).
4. Torch threads: a ``--steps``-step rope rollout (random-init tiny DefWAM) with ``--torch-threads 1`` (the
   default now) vs ``0`` (torch's default), each while another process keeps two threads busy with matmuls.
5. Soak (``--only soak`` or ``--minutes``; not in the default set): one server on fixed ports, mixed clients
   (health every ~0.1 s, two readers of sessions / goals / jobs, goal edits + PATCH, rollout submissions every
   ~``--soak-submit-s`` s, .npy / PLY uploads every ~2 s) for ``--minutes``; kill -9 of the server every
   ``--kill-every`` s (once, mid-run, when the run is shorter) and a restart on the same sessions dir. Counts
   answers by status, 5xx and connection errors (those within a restart window apart), the server's children
   still alive after each kill (orphans), server RSS (sampled every 5 s) and the sessions dir's size on disk; then
   every accepted job must finish ``done`` with its record readable (else it counts as lost), and health is
   probed while 16 MiB bodies of 8M JSON values arrive back to back (``--hostile-s``).

Prints a table; the last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != Path(__file__).resolve().parent]  # bench/*.py shadow stdlib
sys.path.insert(0, str(ROOT))


def _serve(sessions: Path, ck: Path, *extra: str):
    import httpx

    from app.testing import free_port

    port = free_port()
    cmd = [sys.executable, "-m", "defwam.cli", "serve", "--port", str(free_port()), "--api-port", str(port),
           "--sessions", str(sessions), "--checkpoint-dir", str(ck), "--no-screenshots", *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120.0)
    t0 = time.time()
    while True:
        if proc.poll() is not None:
            raise RuntimeError("defwam serve exited")
        try:
            if client.get("/api/health").status_code == 200:
                return proc, client
        except httpx.HTTPError:
            pass
        if time.time() - t0 > 120:
            raise TimeoutError("defwam serve did not come up")
        time.sleep(0.2)


def _stop(proc, client) -> None:
    client.close()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _rss_mb(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _ms(xs) -> float:
    return round(1000 * statistics.median(xs), 2)


def bench_store(args, tmp: Path, ck: Path) -> dict:
    sessions = tmp / "many"
    proc, c = _serve(sessions, ck)
    try:
        sid = c.post("/api/sessions", json={"task": "rope"}).json()["id"]
        src = sessions / sid
        for i in range(args.sessions - 1):
            shutil.copytree(src, sessions / f"copy{i:05d}")
        h = [0.0] * 30
        for i in range(len(h)):
            t = time.perf_counter()
            assert c.get("/api/health").json()["sessions"] == args.sessions
            h[i] = time.perf_counter() - t
        ls = []
        for _ in range(5):
            t = time.perf_counter()
            assert len(c.get("/api/sessions").json()) == args.sessions
            ls.append(time.perf_counter() - t)
        return {"sessions": args.sessions, "health_ms": _ms(h), "list_sessions_ms": _ms(ls[1:]), "list_first_ms": round(1000 * ls[0], 1)}
    finally:
        _stop(proc, c)


def bench_body(args, tmp: Path, ck: Path) -> dict:
    import httpx

    proc, c = _serve(tmp / "body", ck)
    try:
        sid = c.post("/api/sessions", json={"task": "rope"}).json()["id"]
        pt = b"[0.512345678, -0.012345678, 0.012345678],"
        n = int(args.body_mb * 2**20 * 0.98) // len(pt)
        body = b'{"points": [' + pt * (n - 1) + pt[:-1] + b"]}"
        rss0 = _rss_mb(proc.pid)
        lat, stop = [], threading.Event()

        def probe():
            with httpx.Client(base_url=c.base_url, timeout=60) as pc:
                while not stop.is_set():
                    t = time.perf_counter()
                    pc.get("/api/health")
                    lat.append(time.perf_counter() - t)
                    time.sleep(0.02)

        th = threading.Thread(target=probe)
        th.start()
        time.sleep(0.3)
        t = time.perf_counter()
        r = c.put(f"/api/sessions/{sid}/goal", content=body, headers={"content-type": "application/json"})
        put_s = time.perf_counter() - t
        rss_peak = _rss_mb(proc.pid)
        time.sleep(0.2)
        stop.set()
        th.join()
        import socket

        port = int(str(c.base_url).rsplit(":", 1)[1].strip("/"))
        t = time.perf_counter()
        with socket.create_connection(("127.0.0.1", port), timeout=60) as so:  # announces 143 MB, sends 1 MB
            so.sendall(f"PUT /api/sessions/{sid}/goal HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                       f"Content-Length: {143 * 10**6}\r\n\r\n".encode() + b"{" + b" " * (2**20))
            status_line = so.recv(4096).split(b"\r\n", 1)[0].decode()
        refuse_s = time.perf_counter() - t
        r2 = type("R", (), {"status_code": int(status_line.split()[1])})
        return {"body_mb": round(len(body) / 2**20, 2), "points": n, "put_status": r.status_code, "put_s": round(put_s, 2),
                "health_during_median_ms": _ms(lat), "health_during_max_ms": round(1000 * max(lat), 1), "probes": len(lat),
                "rss_before_mb": round(rss0), "rss_after_mb": round(rss_peak), "huge_status": r2.status_code,
                "huge_refused_s": round(refuse_s, 3)}
    finally:
        _stop(proc, c)


def bench_queue(args, tmp: Path, ck: Path) -> dict:
    proc, c = _serve(tmp / "queue", ck, "--max-rollouts-per-session", "100000")
    try:
        sid = c.post("/api/sessions", json={"task": "rope"}).json()["id"]
        accepted, status, retry = 0, None, None
        for _ in range(400):
            r = c.post("/api/rollouts", json={"session_id": sid, "max_steps": 2000})
            if r.status_code != 202:
                status, retry = r.status_code, r.headers.get("retry-after")
                break
            accepted += 1
        jobs_kb = round(len(c.get("/api/jobs", params={"limit": 1000}).content) / 1024, 1)
        return {"accepted": accepted, "then_status": status, "retry_after_s": retry, "jobs_list_kb": jobs_kb}
    finally:
        _stop(proc, c)


def bench_threads(args, tmp: Path, ck: Path) -> dict:
    busy = subprocess.Popen([sys.executable, "-c", "import torch\ntorch.set_num_threads(2)\na=torch.randn(1500,1500)\n"
                             "while True: a@a"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = {}
    try:
        for th in ("1", "0"):
            proc, c = _serve(tmp / f"threads{th}", ck, "--torch-threads", th, "--device", args.device)
            try:
                sid = c.post("/api/sessions", json={"task": "rope"}).json()["id"]
                walls = []
                for _ in range(2):  # the first one loads the model and compiles kernels
                    jid = c.post("/api/rollouts", json={"session_id": sid, "max_steps": args.steps}).json()["job_ids"][0]
                    while (j := c.get(f"/api/jobs/{jid}").json())["status"] not in ("done", "failed", "cancelled"):
                        time.sleep(0.1)
                    assert j["status"] == "done", j
                    walls.append(j["finished"] - j["started"])
                out[f"rollout_s_threads_{'default' if th == '0' else th}"] = round(walls[-1], 2)
            finally:
                _stop(proc, c)
    finally:
        busy.kill()
        busy.wait()
    return out


# ------------------------------------------------------------------------------------------------ soak (issue 29)
def _descendants(pid: int) -> set[int]:
    """Live descendants of ``pid`` (every thread's children, recursively)."""
    out, todo = set(), [pid]
    while todo:
        q = todo.pop()
        try:
            for t in os.listdir(f"/proc/{q}/task"):
                try:
                    kids = [int(x) for x in open(f"/proc/{q}/task/{t}/children").read().split()]
                except OSError:
                    continue
                for k in kids:
                    if k not in out:
                        out.add(k)
                        todo.append(k)
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        st = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return st[0] not in ("Z", "X")
    except OSError:
        return False


def _pct(xs, q) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))] if xs else float("nan")


def _du(path: Path) -> int:
    tot = 0
    for dp, _, fs in os.walk(path):
        for f in fs:
            try:
                tot += os.lstat(os.path.join(dp, f)).st_blocks * 512
            except OSError:
                pass
    return tot


class _Soak:
    """One ``defwam serve`` on fixed ports over one sessions dir, killed -9 and restarted on schedule, with client
    threads counting every answer (by status) and every connection error (with the time it happened)."""

    def __init__(self, tmp: Path, ck: Path) -> None:
        from app.testing import free_port

        self.sessions, self.ck, self.tmp = tmp / "soak-sessions", ck, tmp
        self.api_port, self.ui_port = free_port(), free_port()
        self.base = f"http://127.0.0.1:{self.api_port}"
        self.proc = None
        self.instance = 0
        self.lock = threading.Lock()
        self.down: list[list[float]] = []  # [kill time, back-up time]
        self.stats: dict[str, dict] = {}
        self.conn_errors: list[tuple[float, str, str]] = []
        self.server_errors: list[tuple[str, int, str]] = []
        self.accepted: dict[str, str] = {}  # job id -> session id
        self.health_ms: list[float] = []
        self.health_t: list[float] = []
        self.rss: list[tuple[float, int, float, float]] = []  # (t, instance, server MiB, server + children MiB)
        self.kills: list[dict] = []

    def start(self) -> float:
        import httpx

        self.instance += 1
        log = open(self.tmp / f"soak-serve-{self.instance}.log", "w")
        cmd = [sys.executable, "-m", "defwam.cli", "serve", "--port", str(self.ui_port), "--api-port", str(self.api_port),
               "--sessions", str(self.sessions), "--checkpoint-dir", str(self.ck), "--no-screenshots", "--workers", "1",
               "--torch-threads", "1"]
        t0 = time.time()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1"))
        with httpx.Client(base_url=self.base, timeout=5.0) as c:
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError("defwam serve exited:\n" + (self.tmp / f"soak-serve-{self.instance}.log").read_text()[-3000:])
                try:
                    if c.get("/api/health").status_code == 200:
                        return time.time() - t0
                except httpx.HTTPError:
                    pass
                if time.time() - t0 > 120:
                    raise TimeoutError("defwam serve did not come up")
                time.sleep(0.1)

    def kill_restart(self) -> None:
        pid = self.proc.pid
        kids = _descendants(pid)
        t_kill = time.time()
        with self.lock:
            self.down.append([t_kill, float("inf")])
        self.proc.kill()
        self.proc.wait()
        left, t = set(kids), time.time()
        while left and time.time() - t < 15:  # children notice the parent's death (PDEATHSIG / watchdog)
            left = {k for k in left if _alive(k)}
            time.sleep(0.1)
        gone_s = time.time() - t
        up_s = self.start()
        with self.lock:
            self.down[-1][1] = time.time()
        self.kills.append({"t_s": round(t_kill - self.t0, 1), "children": len(kids), "orphans": len(left),
                           "children_gone_s": round(gone_s, 2), "restart_s": round(up_s, 2)})
        for k in left:  # do not leave them running on the machine (they count as orphans above)
            try:
                os.kill(k, signal.SIGKILL)
            except OSError:
                pass

    def stop(self) -> dict:
        pid = self.proc.pid
        kids = _descendants(pid)
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        left, t = set(kids), time.time()
        while left and time.time() - t < 15:
            left = {k for k in left if _alive(k)}
            time.sleep(0.1)
        for k in left:
            try:
                os.kill(k, signal.SIGKILL)
            except OSError:
                pass
        return {"rc": rc, "children": len(kids), "orphans": len(left)}

    def count(self, kind: str, fn, expect=None):
        """Call ``fn()`` (an httpx request) and count its outcome under ``kind``; returns the response or None."""
        import httpx

        s = self.stats.setdefault(kind, {"n": 0, "codes": {}, "conn": 0})
        t = time.perf_counter()
        try:
            r = fn()
        except httpx.HTTPError as exc:
            with self.lock:
                s["conn"] += 1
                self.conn_errors.append((time.time(), kind, type(exc).__name__))
            time.sleep(0.2)
            return None
        dt = time.perf_counter() - t
        with self.lock:
            s["n"] += 1
            s["codes"][r.status_code] = s["codes"].get(r.status_code, 0) + 1
            if r.status_code >= 500:
                self.server_errors.append((kind, r.status_code, r.text[:300]))
            if kind == "health" and r.status_code == 200:
                self.health_ms.append(1000 * dt)
                self.health_t.append(time.time())
        return r


def bench_soak(args, tmp: Path, ck: Path) -> dict:
    """Mixed clients against one server for ``--minutes``, killed -9 every ``--kill-every`` s (at mid-run when the
    run is shorter) and restarted on the same sessions dir; then the accepted jobs are drained and checked."""
    import io

    import httpx
    import numpy as np

    S = _Soak(tmp, ck)
    S.start()
    boot = httpx.Client(base_url=S.base, timeout=60.0)
    sids = [boot.post("/api/sessions", json={"task": "rope", "seed": i, "name": f"soak {i}"}).json()["id"] for i in range(3)]
    goals = {sid: np.asarray(boot.get(f"/api/sessions/{sid}/goal").json()["points"]) for sid in sids}
    n_pts = len(goals[sids[0]])
    boot.close()
    disk0 = _du(S.sessions)
    duration = 60.0 * args.minutes
    kill_every = args.kill_every if args.kill_every < duration else duration / 2
    stop = threading.Event()
    S.t0 = time.time()

    def client(kind: str, period: float, body):
        rng = np.random.default_rng(zlib.crc32(kind.encode()))
        with httpx.Client(base_url=S.base, timeout=30.0) as c:
            while not stop.is_set():
                body(c, rng)
                stop.wait(period * (0.5 + rng.random()) if period else 0)

    def health(c, rng):
        S.count("health", lambda: c.get("/api/health"))

    def reads(c, rng):
        sid = sids[rng.integers(len(sids))]
        k = rng.integers(4)
        if k == 0:
            S.count("read", lambda: c.get("/api/sessions"))
        elif k == 1:
            S.count("read", lambda: c.get(f"/api/sessions/{sid}"))
        elif k == 2:
            S.count("read", lambda: c.get(f"/api/sessions/{sid}/goal"))
        else:
            S.count("read", lambda: c.get("/api/jobs", params={"limit": 50}))

    def goal_edit(c, rng):
        sid = sids[rng.integers(len(sids))]
        pts = (goals[sid] + rng.normal(0, 0.002, goals[sid].shape)).round(5).tolist()
        body = json.dumps({"points": pts, "name": "soak"}).encode()
        if rng.random() < 0.3:  # padded past 256 KiB: parsed in the parser pool (its processes are the kill's children)
            body += b" " * (300 << 10)
        S.count("goal_edit", lambda: c.put(f"/api/sessions/{sid}/goal", content=body,
                                           headers={"content-type": "application/json"}))
        if rng.random() < 0.3:
            S.count("goal_edit", lambda: c.patch(f"/api/sessions/{sid}", json={"notes": f"soak {time.time():.0f}"}))

    def rollout(c, rng):
        sid = sids[rng.integers(len(sids))]
        r = S.count("rollout", lambda: c.post("/api/rollouts", json={
            "session_id": sid, "max_steps": int(rng.integers(args.soak_steps // 2, args.soak_steps + 1)),
            "seeds": [int(rng.integers(1000))]}))
        if r is not None and r.status_code == 202:
            with S.lock:
                for j in r.json()["job_ids"]:
                    S.accepted[j] = sid

    def upload(c, rng):
        sid = sids[rng.integers(len(sids))]
        pts = goals[sid] + rng.normal(0, 0.002, goals[sid].shape)
        if rng.random() < 0.5:
            buf = io.BytesIO()
            np.save(buf, pts.astype(np.float32))
            f = ("soak.npy", buf.getvalue())
        else:
            f = ("soak.ply", (f"ply\nformat ascii 1.0\nelement vertex {n_pts}\nproperty float x\nproperty float y\n"
                              "property float z\nend_header\n" + "".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in pts)).encode())
        S.count("upload", lambda: c.post(f"/api/sessions/{sid}/goal/upload", files={"file": f}))

    def sampler():
        while not stop.is_set():
            p = S.proc
            if p is not None and p.poll() is None:
                main = _rss_mb(p.pid)
                tot = main + sum(x for x in map(_rss_mb, _descendants(p.pid)) if x == x)
                if main == main:  # NaN: the process went away between poll() and reading /proc (a kill)
                    S.rss.append((time.time() - S.t0, S.instance, main, tot))
            stop.wait(5.0)

    threads = [threading.Thread(target=client, args=a, daemon=True) for a in (
        ("health", 0.1, health), ("read", 0.2, reads), ("read2", 0.2, reads), ("goal_edit", 1.0, goal_edit),
        ("rollout", args.soak_submit_s, rollout), ("upload", 2.0, upload))]
    threads.append(threading.Thread(target=sampler, daemon=True))
    for th in threads:
        th.start()
    next_kill = S.t0 + kill_every
    while time.time() - S.t0 < duration:
        if time.time() >= next_kill and time.time() - S.t0 < duration - 5:
            S.kill_restart()
            next_kill += kill_every
        time.sleep(0.2)
    stop.set()
    for th in threads:
        th.join(timeout=60)
    wall = time.time() - S.t0
    rss_end = S.rss[-1] if S.rss else (0, 0, float("nan"), float("nan"))

    # drain: every accepted job must finish with its record stored (lost = anything else)
    c = httpx.Client(base_url=S.base, timeout=60.0)
    t_drain, status = time.time(), {}
    while time.time() - t_drain < args.drain_s:
        status = {}
        for j in S.accepted:
            r = c.get(f"/api/jobs/{j}")
            status[j] = r.json() if r.status_code == 200 else {"status": f"http {r.status_code}"}
        if all(s["status"] in ("done", "failed", "cancelled") for s in status.values()):
            break
        time.sleep(2.0)
    drain_s = time.time() - t_drain
    done = [j for j, s in status.items() if s["status"] == "done"]
    missing = [j for j in done if c.get(f"/api/sessions/{status[j]['session_id']}/rollouts/{status[j]['rollout_id']}").status_code != 200]
    records = sum(len(c.get(f"/api/sessions/{sid}").json().get("rollouts", [])) for sid in sids)
    evicted = sum(len(c.get(f"/api/sessions/{sid}").json().get("evicted", []) or []) for sid in sids)
    lost = [j for j in status if status[j]["status"] != "done"] + missing
    resumed = sum(1 for s in status.values() if s.get("resumed_from_step") is not None)
    rerun = sum(1 for s in status.values() if s.get("rerun_after_restart"))
    restarted = sum(1 for s in status.values() if (s.get("restarts") or 0) > 0)

    hostile = {}
    if args.hostile_s > 0:  # health while 16 MiB bodies of 8M values arrive back to back
        sid = sids[0]
        body = b'{"points": [' + b"0," * ((16 << 20) // 2 - 8) + b"0]}"
        hs, codes, hstop = [], {}, threading.Event()

        def send():
            with httpx.Client(base_url=S.base, timeout=120.0) as hc:
                while not hstop.is_set():
                    r = hc.put(f"/api/sessions/{sid}/goal", content=body, headers={"content-type": "application/json"})
                    codes[r.status_code] = codes.get(r.status_code, 0) + 1

        sender = threading.Thread(target=send)
        sender.start()
        with httpx.Client(base_url=S.base, timeout=60.0) as hc:
            t = time.time()
            while time.time() - t < args.hostile_s:
                t1 = time.perf_counter()
                r = hc.get("/api/health")
                if r.status_code == 200:
                    hs.append(1000 * (time.perf_counter() - t1))
                time.sleep(0.02)
        hstop.set()
        sender.join()
        hostile = {"bodies": sum(codes.values()), "codes": codes, "health_n": len(hs),
                   "health_p50_ms": round(_pct(hs, 0.5), 1), "health_p99_ms": round(_pct(hs, 0.99), 1),
                   "health_max_ms": round(max(hs), 1) if hs else None}
    c.close()
    final = S.stop()
    disk1 = _du(S.sessions)

    def in_down(t: float) -> bool:
        return any(a - 1.0 <= t <= b + 2.0 for a, b in S.down)

    conn_down = sum(1 for t, _, _ in S.conn_errors if in_down(t))
    n_req = sum(s["n"] for s in S.stats.values())
    first = [r for r in S.rss if r[1] == 1 and r[0] >= min(20.0, kill_every / 2)] or S.rss
    rss0 = first[0] if first else (0, 0, float("nan"), float("nan"))
    per_inst = {}
    for t, inst, m, tot in S.rss:
        per_inst.setdefault(inst, []).append(m)
    codes_all: dict[int, int] = {}
    for s in S.stats.values():
        for k, v in s["codes"].items():
            codes_all[k] = codes_all.get(k, 0) + v
    return {
        "minutes": args.minutes, "kill_every_s": round(kill_every, 1), "wall_s": round(wall, 1), "requests": n_req,
        "req_per_s": round(n_req / wall, 1),
        "by_client": {k: {"n": s["n"], "conn": s["conn"], "codes": {str(c_): v for c_, v in sorted(s["codes"].items())}}
                      for k, s in S.stats.items()},
        "status_codes": {str(k): v for k, v in sorted(codes_all.items())},
        "health_n": len(S.health_ms), "health_p50_ms": round(_pct(S.health_ms, 0.5), 1),
        "health_p99_ms": round(_pct(S.health_ms, 0.99), 1), "health_max_ms": round(max(S.health_ms), 1),
        "health_max_at_s": round(S.health_t[S.health_ms.index(max(S.health_ms))] - S.t0, 1),
        "health_over_200ms": sum(1 for x in S.health_ms if x > 200),
        "server_errors_5xx": len(S.server_errors), "server_error_samples": S.server_errors[:5],
        "conn_errors": len(S.conn_errors), "conn_errors_during_restarts": conn_down,
        "conn_errors_outside_restarts": len(S.conn_errors) - conn_down,
        "kills": S.kills, "orphans": sum(k["orphans"] for k in S.kills) + final["orphans"], "final_stop": final,
        "jobs_accepted": len(S.accepted), "jobs_done": len(done), "jobs_lost": len(lost), "lost_samples": [
            (j, status.get(j, {}).get("status"), status.get(j, {}).get("error")) for j in lost[:5]],
        "jobs_restarted": restarted, "jobs_resumed_from_checkpoint": resumed, "jobs_rerun_from_start": rerun,
        "records": records, "records_evicted": evicted, "drain_s": round(drain_s, 1),
        "rss_start_mb": round(rss0[2]), "rss_end_mb": round(rss_end[2]),
        "rss_growth_pct": round(100 * (rss_end[2] / rss0[2] - 1), 1),
        "rss_with_children_start_mb": round(rss0[3]), "rss_with_children_end_mb": round(rss_end[3]),
        "rss_per_instance_mb": {str(k): [round(v[0]), round(max(v)), round(v[-1])] for k, v in per_inst.items()},
        "disk_start_mb": round(disk0 / 2**20, 2), "disk_end_mb": round(disk1 / 2**20, 2),
        "disk_growth_mb": round((disk1 - disk0) / 2**20, 2), "hostile": hostile,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=1140)
    p.add_argument("--body-mb", type=float, default=16.0)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--device", default="cpu")
    p.add_argument("--skip-threads", action="store_true")
    p.add_argument("--only", default=None, help="comma list of store,body,queue,threads,soak (soak: not by default)")
    p.add_argument("--minutes", type=float, default=None, help="soak length (implies --only soak unless --only is given)")
    p.add_argument("--kill-every", type=float, default=120.0, help="soak: kill -9 period, s (mid-run if the soak is shorter)")
    p.add_argument("--soak-steps", type=int, default=40, help="soak: rollouts of steps/2 .. steps")
    p.add_argument("--soak-submit-s", type=float, default=4.0, help="soak: mean seconds between rollout submissions")
    p.add_argument("--drain-s", type=float, default=600.0, help="soak: longest wait for the accepted jobs at the end")
    p.add_argument("--hostile-s", type=float, default=20.0, help="soak: health probes while 16 MiB hostile bodies arrive (0: skip)")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    from app.testing import tiny_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    try:
        ck = tmp / "ck"
        tiny_checkpoint(ck)
        res = {"machine": f"{platform.machine()} {os.cpu_count()} cpu", "date": time.strftime("%Y-%m-%d")}
        only = set(args.only.split(",")) if args.only else ({"soak"} if args.minutes else {"store", "body", "queue", "threads"})
        if args.minutes is None:
            args.minutes = 10.0
        if args.skip_threads:
            only.discard("threads")
        for name, fn in (("store", bench_store), ("body", bench_body), ("queue", bench_queue), ("threads", bench_threads),
                         ("soak", bench_soak)):
            if name in only:
                res[name] = fn(args, tmp, ck)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = []
    if "store" in res:
        s = res["store"]
        rows += [("health, %d sessions (median ms)" % s["sessions"], s["health_ms"]),
                 ("GET /api/sessions, cached (median ms)", s["list_sessions_ms"]),
                 ("GET /api/sessions, first (ms)", s["list_first_ms"])]
    if "body" in res:
        b = res["body"]
        rows += [(f"PUT {b['body_mb']} MiB goal ({b['points']} pts): status / s", f"{b['put_status']} / {b['put_s']}"),
                 ("health while it parses: median / max ms", f"{b['health_during_median_ms']} / {b['health_during_max_ms']}"),
                 ("server RSS before / after MiB", f"{b['rss_before_mb']} / {b['rss_after_mb']}"),
                 ("143 MB body: status / s", f"{b['huge_status']} / {b['huge_refused_s']}")]
    if "queue" in res:
        q = res["queue"]
        rows += [("jobs accepted before 429 (Retry-After s)", f"{q['accepted']} -> {q['then_status']} ({q['retry_after_s']})"),
                 ("GET /api/jobs?limit=1000 (kB)", q["jobs_list_kb"])]
    for k, v in res.get("threads", {}).items():
        rows.append((f"{args.steps}-step rope rollout, busy neighbour: {k} (s)", v))
    if "soak" in res:
        k = res["soak"]
        h = k["hostile"]
        rows += [(f"soak: minutes / kill -9 every s / kills", f"{k['minutes']} / {k['kill_every_s']} / {len(k['kills'])}"),
                 ("soak: requests / req/s", f"{k['requests']} / {k['req_per_s']}"),
                 ("soak: health p50 / p99 / max ms (max at s; n > 200 ms)", f"{k['health_p50_ms']} / {k['health_p99_ms']} / "
                  f"{k['health_max_ms']} ({k['health_max_at_s']}; {k['health_over_200ms']} of {k['health_n']})"),
                 ("soak: 5xx", k["server_errors_5xx"]),
                 ("soak: connection errors during / outside restarts", f"{k['conn_errors_during_restarts']} / {k['conn_errors_outside_restarts']}"),
                 ("soak: jobs accepted / done / lost", f"{k['jobs_accepted']} / {k['jobs_done']} / {k['jobs_lost']}"),
                 ("soak: jobs restarted / resumed / re-run from 0", f"{k['jobs_restarted']} / {k['jobs_resumed_from_checkpoint']} / {k['jobs_rerun_from_start']}"),
                 ("soak: orphans after kills (children per kill)", f"{k['orphans']} ({', '.join(str(x['children']) for x in k['kills'])})"),
                 ("soak: restart to healthy s", ", ".join(str(x["restart_s"]) for x in k["kills"])),
                 ("soak: server RSS start / end MiB (growth)", f"{k['rss_start_mb']} / {k['rss_end_mb']} ({k['rss_growth_pct']} %)"),
                 ("soak: sessions dir start / end MiB", f"{k['disk_start_mb']} / {k['disk_end_mb']}")]
        if h:
            rows.append(("soak: health p50 / p99 / max ms under 16 MiB hostile bodies",
                         f"{h['health_p50_ms']} / {h['health_p99_ms']} / {h['health_max_ms']} ({h['bodies']} bodies {h['codes']})"))
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
