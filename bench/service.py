"""Service hardening benchmark (issue 16), against a real ``defwam serve`` subprocess over HTTP.

    .venv/bin/python bench/service.py [--sessions 1140] [--body-mb 16] [--steps 60] [--device cpu|cuda]
                                      [--skip-threads]

1. /api/health and GET /api/sessions latency with ``--sessions`` sessions in the store (copies of one real one).
2. Event loop under a big body: /api/health latency (median / max of probes every 20 ms from another thread)
   while a PUT goal of ``--body-mb`` MiB of JSON (just under the 16 MiB cap: ~1M points, answered 422) is
   parsed, and the time to refuse a 143 MB body (413, refused on Content-Length), with the server's RSS.
3. Job queue: one client submits single-job batches until the queue answers 429 (limit 256 by default).
4. Torch threads: a ``--steps``-step rope rollout (random-init tiny DefWAM) with ``--torch-threads 1`` (the
   default now) vs ``0`` (torch's default), each while another process keeps two threads busy with matmuls.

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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=1140)
    p.add_argument("--body-mb", type=float, default=16.0)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--device", default="cpu")
    p.add_argument("--skip-threads", action="store_true")
    p.add_argument("--only", default=None, help="comma list of store,body,queue,threads")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    from app.testing import tiny_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    try:
        ck = tmp / "ck"
        tiny_checkpoint(ck)
        res = {"machine": f"{platform.machine()} {os.cpu_count()} cpu", "date": time.strftime("%Y-%m-%d")}
        only = set(args.only.split(",")) if args.only else {"store", "body", "queue", "threads"}
        if args.skip_threads:
            only.discard("threads")
        for name, fn in (("store", bench_store), ("body", bench_body), ("queue", bench_queue), ("threads", bench_threads)):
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
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
