"""Issue 29, "reliability under shared use", items 2, 4 and 6: parsing with bounded work (limits checked before any
work, a parser pool whose workers are killed at a deadline), ``.npy`` uploads checked on their header, and disk
quotas for rollout records and screenshots (eviction of the oldest records of non-demo sessions, else 507).

Pure cases call :mod:`app.goal_edit`, :mod:`app.parsepool` and :mod:`app.quota` directly; in-process cases drive
the FastAPI app over a real :class:`app.service.Service`; the last cases run a real ``defwam serve``.
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import socket
import struct
import threading
import time
import tracemalloc
from pathlib import Path

import httpx
import numpy as np
import plyfile
import pytest
from fastapi.testclient import TestClient

from app import api as api_mod
from app import goal_edit as ge
from app.api import create_app
from app.parsepool import ParserPool, ParseTimeout
from app.quota import DiskQuota, QuotaExceeded
from app.schemas import parse_json_body
from app.store import SessionStore, new_id

BASE = "http://127.0.0.1"
N_ROPE = 80


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------- item 6: .npy
def _npy(arr: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, **kw)
    return buf.getvalue()


def _npy_header(d: dict, data: bytes = b"", version=(1, 0)) -> bytes:
    from numpy.lib import format as npf

    buf = io.BytesIO()
    (npf.write_array_header_1_0 if version == (1, 0) else npf.write_array_header_2_0)(buf, d)
    return buf.getvalue() + data


def test_npy_is_checked_on_its_header_before_its_data_is_touched():
    p = np.asfortranarray(np.random.default_rng(0).random((20, 3)).astype(np.float32))
    pts = ge.load_npy("g.npy", _npy(p))
    assert np.array_equal(pts, p)
    assert pts.dtype == np.float32 and not pts.flags.writeable  # a view of the upload: nothing converted
    assert np.array_equal(ge.load_points_file("g.npy", _npy(p.astype(">f8"))), p)  # big-endian float64 too
    v3 = b"\x93NUMPY\x03\x00" + struct.pack("<I", 64) + b"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }".ljust(63) + b"\n"
    cases = [
        (_npy(np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True), "plain numbers.*object"),
        (_npy(np.zeros((4, 3), dtype=[("x", "<f4")])), "plain numbers"),
        (_npy(np.zeros((4, 3), dtype=bool)), "plain numbers"),
        (_npy(np.zeros((4, 3), dtype=np.complex64)), "plain numbers"),
        (_npy(np.zeros((4, 3), dtype="U3")), "plain numbers"),
        (_npy(np.zeros((20, 4), dtype=np.float32)), r"shape \(N, 3\), got \(20, 4\)"),
        (_npy(np.zeros(60, dtype=np.float32)), r"shape \(N, 3\), got \(60,\)"),
        (_npy(np.zeros((0, 3), dtype=np.float32)), "no points"),
        # the header alone refuses these: the data they announce is not even there
        (_npy_header({"descr": "<f8", "fortran_order": False, "shape": (10**9, 3)}, b"\x00" * 48), "too many points"),
        (_npy_header({"descr": "<f4", "fortran_order": False, "shape": (50, 3)}, b"\x00" * 40), "truncated"),
        (_npy_header({"descr": "<f4", "fortran_order": False, "shape": (2, 3)}, b"\x00" * 24, version=(2, 0)), None),
        (v3 + b"\x00" * 24, "version 3.0 is not supported"),
        (b"\x93NUMPY\x01\x00\xff\xff{'descr': ", "header cannot be read"),
        (b"PK\x03\x04 not an npy", "not a .npy"),
    ]
    for data, words in cases:
        if words is None:
            assert ge.load_points_file("g.npy", data).shape == (2, 3)
            continue
        with pytest.raises(ge.GoalError, match=words):
            ge.load_points_file("g.npy", data)


def test_a_too_large_npy_is_refused_without_converting_it():
    """300,000 float32 points (3.6 MB, all there): refused on the header; the peak memory of the call stays far
    below what a float64 copy (7.2 MB) or even a float32 one would take."""
    data = _npy(np.zeros((300_000, 3), dtype=np.float32))
    tracemalloc.start()
    try:
        with pytest.raises(ge.GoalError, match="too many points"):
            ge.load_points_file("big.npy", data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000, peak


# ---------------------------------------------------------------------------------------------- item 2: PLY, JSON
def _ply_head(n, props=("x", "y", "z"), fmt="ascii") -> bytes:
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n}\n" + "".join(f"property float {p}\n" for p in props)
            + "end_header\n").encode()


def test_ply_counts_and_line_lengths_are_checked_before_any_vertex_is_parsed(monkeypatch):
    def parsed(*a, **k):
        raise AssertionError("the vertices were parsed")

    monkeypatch.setattr(plyfile.PlyData, "read", parsed)  # plyfile parses; the limits come first
    cases = [
        (_ply_head(2) + b"0 " * (1 << 20) + b"\n0 0 0\n", "line 1 is longer than 1024 bytes"),
        (_ply_head(2) + b"0 0 0\n" + b"1" * (8 << 20), "line 2 is longer than 1024 bytes"),  # no newline at all
        (_ply_head(150_000) + b"0 0 0\n", "need at least 899999 bytes; the body holds 6"),
        (_ply_head(5) + b"0.5 0.5 0.5\n" * 3, "says 5 vertices, the body has only 3 lines"),
        (_ply_head(10**9), "too many vertices"),
        (_ply_head(3, props=[f"p{i}" for i in range(40)]), "more than 32 properties"),
        (_ply_head(1000, fmt="binary_little_endian") + b"\x00" * 12, "body holds 12"),
    ]
    for data, words in cases:
        with pytest.raises(ge.GoalError, match=words):
            ge.load_points_file("g.ply", data)
    monkeypatch.undo()
    p = np.random.default_rng(1).random((N_ROPE, 3)).astype(np.float32)
    assert np.allclose(ge.load_points_file("g.ply", ge.to_ply(p)), p, atol=1e-6)
    no_last_newline = ge.to_ply(p)[:-1]
    assert np.allclose(ge.load_points_file("g.ply", no_last_newline), p, atol=1e-6)
    with_faces = ge.to_ply(p).replace(b"end_header", b"element face 1\nproperty list uchar int vertex_indices\nend_header") + b"3 0 1 2\n"
    assert np.allclose(ge.load_points_file("g.ply", with_faces), p, atol=1e-6)  # lines after the vertices are not read


def test_ply_elements_before_the_vertices_and_list_properties_are_read_by_plyfile():
    p = np.random.default_rng(2).random((4, 3)).astype(np.float32)
    head = ("ply\nformat {fmt} 1.0\ncomment made by hand\nelement face 2\nproperty list uchar int vertex_indices\n"
            "element vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n"
            "element edge 1\nproperty int a\nproperty int b\nend_header\n")
    rows = "".join(f"{x} {y} {z} 7\n" for x, y, z in p)
    asc = (head.format(fmt="ascii") + "3 0 1 2\n4 0 1 2 3\n" + rows + "0 1\n").encode()
    assert np.allclose(ge.load_points_file("g.ply", asc), p, atol=1e-6)
    for fmt, e in (("binary_little_endian", "<"), ("binary_big_endian", ">")):
        faces = b"".join(bytes([k]) + np.arange(k, dtype=e + "i4").tobytes() for k in (3, 4))
        rec = np.zeros(4, dtype=[("x", e + "f4"), ("y", e + "f4"), ("z", e + "f4"), ("red", "u1")])
        rec["x"], rec["y"], rec["z"] = p.T
        data = head.format(fmt=fmt).encode() + faces + rec.tobytes() + b"\x00" * 3  # the edge row cut short
        assert np.allclose(ge.load_points_file("b.ply", data), p), fmt
    bad = [
        (asc.replace(b"4 0 1 2 3", b"4 0 1 2"), "could not read PLY rows"),
        (asc.replace(b" 7\n", b" seven\n", 1), "could not read PLY vertices"),
        (asc.replace(b"element face 2", b"element face 300000"), "too many rows before the vertices"),
        (asc.replace(b"element face 2", b"element face x"), "'face' count must be a whole number"),
        (head.format(fmt="binary_little_endian").encode() + b"\x03" * 12, "with the rows before them"),
        (asc.replace(b"property list uchar int", b"property list uchar wide"), "unknown PLY list type"),
    ]
    for data, words in bad:
        with pytest.raises(ge.GoalError, match=words):
            ge.load_points_file("g.ply", data)


def test_bad_lists_cost_one_error_and_too_many_values_none(svc):
    """500,000 bad items under the value limit: one error (lists stop at their first bad item); over the limit:
    refused before json.loads."""
    bad = json.dumps({"points": [1] * 500_000}).encode()
    status, errs = parse_json_body("GoalPut", bad)
    assert status == "err" and len(errs) == 1 and errs[0]["loc"][:3] == ("body", "points", 0), errs
    status, errs = parse_json_body("GoalPut", json.dumps({"points": [[0.5, 0.0, 0.01]] * 200_001}).encode())
    assert status == "err" and len(errs) == 1 and errs[0]["msg"] == "too many points (200001 > 200000)", errs
    status, errs = parse_json_body("GoalPut", b'{"points": [' + b"1," * 1000 + b"1]}", max_items=1000)
    assert status == "err" and errs[0]["type"] == "too_long" and "1000 JSON values" in errs[0]["msg"]


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    from app.backend import Backend
    from app.service import Service

    root = tmp_path_factory.mktemp("bounds")
    s = Service(root / "sessions", root / "ck", backend=Backend())
    yield s
    s.shutdown(timeout=5)


def _session(c) -> str:
    r = c.post("/api/sessions", json={"task": "rope"})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_json_item_limit_refuses_before_parsing_and_uploads_are_checked(svc, monkeypatch):
    app = create_app(svc, max_json_items=5000)
    with TestClient(app, base_url=BASE) as c:
        sid = _session(c)
        seen = []
        real = api_mod.parse_json_body
        monkeypatch.setattr(api_mod, "parse_json_body", lambda *a: seen.append(a[0]) or real(*a))
        body = json.dumps({"points": [[0.5, 0.0, 0.01]] * 2000})  # 6,000 values
        r = c.put(f"/api/sessions/{sid}/goal", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 413 and "more than 5000 JSON values" in r.json()["detail"], r.text
        assert seen == []  # refused before any parsing
        pts = [[0.5, 0.01 * (i % 7), 0.01] for i in range(N_ROPE)]
        assert c.put(f"/api/sessions/{sid}/goal", json={"points": pts}).status_code == 200
        assert seen == ["GoalPut"]
        # hostile uploads: a clear 422 each, the goal unchanged
        for name, data, words in [
            ("g.npy", _npy(np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True), "plain numbers"),
            ("g.npy", _npy_header({"descr": "<f8", "fortran_order": False, "shape": (10**12, 3)}), "too many points"),
            ("g.npy", _npy(np.zeros((N_ROPE, 2), np.float32)), "shape"),
            ("g.ply", _ply_head(2) + b"0 " * (2 << 20), "longer than 1024 bytes"),  # 4 MiB: in a parser process
        ]:
            r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": (name, data)})
            assert r.status_code == 422 and words in r.json()["detail"], (name, r.status_code, r.text)
        assert np.allclose(c.get(f"/api/sessions/{sid}/goal").json()["points"], pts)
        big = ge.to_ply(np.asarray(pts, np.float32)) + b"\n" * (300 << 10)  # over 256 KiB: a parser process reads it
        r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.ply", big)})
        assert r.status_code == 200 and r.json()["goal_name"] == "upload:g.ply", r.text
        assert app.state.body_parser._pool is not None  # it did go to the pool


def test_parser_pool_kills_a_worker_at_its_deadline_and_serves_the_others():
    pool = ParserPool(2, timeout=60.0, cpu_limit=60.0)

    async def scenario():
        pids = set(await asyncio.gather(pool.run(os.getpid), pool.run(os.getpid)))  # both workers booted

        async def hostile():
            try:
                await pool.run(sum, range(10**13), timeout=1.0)  # busy in C code: only a kill ends it
            except ParseTimeout as exc:
                return str(exc)
            return "finished"

        async def others():
            await asyncio.sleep(0.2)
            return [await pool.run(sum, range(10)) for _ in range(3)]

        h, o = await asyncio.gather(hostile(), others())
        return pids, h, o

    try:
        pids, h, o = asyncio.run(scenario())
        assert len(pids) == 2
        assert "stopped at the deadline" in h, h
        assert o == [45, 45, 45]
        now = set(pool.pids())
        assert len(now) == 2 and len(now & pids) == 1  # one replaced
        assert not any(_alive(p) for p in pids - now)  # the killed one is gone
        assert pool.stats["killed"] == 1 and pool.stats["replaced"] == 1
        assert asyncio.run(pool.run(sum, range(5))) == 10
    finally:
        pool.shutdown()


def test_parser_pool_cpu_limit_ends_a_worker_that_outlives_its_cpu_seconds():
    pool = ParserPool(1, timeout=120.0, cpu_limit=1.0)
    try:
        with pytest.raises(ParseTimeout, match="CPU limit"):
            asyncio.run(pool.run(sum, range(10**13)))
        assert asyncio.run(pool.run(sum, range(10))) == 45  # the replacement
    finally:
        pool.shutdown()


def test_a_body_that_misses_its_deadline_is_503_and_its_worker_replaced(svc):
    app = create_app(svc, parse_timeout=0.02)
    with TestClient(app, base_url=BASE) as c:
        sid = _session(c)
        pool = app.state.body_parser._executor()
        asyncio.run(pool.run(parse_json_body, "SessionFork", b"{}", timeout=120))  # booted, app.schemas imported
        (before,) = pool.pids()
        big = json.dumps({"points": [[0.5, 0.0, 0.01]] * 200_000})  # 4.6 MB: far more than 20 ms to parse
        r = c.put(f"/api/sessions/{sid}/goal", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 503 and "deadline" in r.json()["detail"] and r.headers["retry-after"], r.text
        assert not _alive(before) and before not in pool.pids() and len(pool.pids()) == 1
        pts = [[0.5, 0.0, 0.01]] * N_ROPE
        assert c.put(f"/api/sessions/{sid}/goal", json={"points": pts}).status_code == 200  # small: a thread
        pool.timeout = 120.0
        r = c.put(f"/api/sessions/{sid}/goal", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "expected 80 points" in r.json()["detail"], r.text  # the replacement parsed it


# ---------------------------------------------------------------------------------------------- item 4: quotas
def _store_session(store: SessionStore, demo: bool = False) -> str:
    meta = {"task": "rope", "seed": 0, "name": "q", "demo": demo} if demo else {"task": "rope", "seed": 0, "name": "q"}
    return store.create(meta, {"scene_points": np.zeros((N_ROPE, 3), np.float32)}, np.zeros((N_ROPE, 3), np.float32))


def _record(store, quota, sid, nbytes) -> str:
    rid = new_id("r")
    store.save_rollout(sid, rid, lambda d: (d / "record.npz").write_bytes(b"x" * nbytes), {"created": time.time()},
                       admit=lambda n: quota.admit(sid, n))
    return rid


def _listed(store, sid):
    return [r["id"] for r in store.meta(sid)["rollouts"]]


def _on_disk(store, sid):
    d = store.session_dir(sid) / "rollouts"
    return sorted(p.name for p in d.iterdir()) if d.is_dir() else []


def test_quota_evicts_the_oldest_records_of_the_session_then_of_all_non_demo_sessions(tmp_path):
    store = SessionStore(tmp_path / "s")
    demo = _store_session(store)
    q = DiskQuota(store, session_bytes=2500, total_bytes=4500)
    d1 = _record(store, q, demo, 1000)  # written before it became a demo
    store.update_meta(demo, lambda m: m.update(demo=True))
    a, b = _store_session(store), _store_session(store)
    a1, a2 = _record(store, q, a, 1000), _record(store, q, a, 1000)
    a3 = _record(store, q, a, 1000)  # session quota: a1 goes
    assert _listed(store, a) == [a2, a3] and _on_disk(store, a) == sorted([a2, a3])
    assert [e["id"] for e in store.meta(a)["evicted"]] == [a1] and store.meta(a)["evicted"][0]["bytes"] == 1000
    b1 = _record(store, q, b, 1000)  # total 4000
    b2 = _record(store, q, b, 1000)  # total 5000 > 4500: the oldest non-demo record (a2) goes, never the demo's
    assert _listed(store, a) == [a3] and _listed(store, b) == [b1, b2] and _listed(store, demo) == [d1]
    assert q.usage(a) == 1000 and q.total()[0] == 4000 and q.evicted == {"records": 2, "bytes": 2000}
    with pytest.raises(QuotaExceeded, match="alone is larger"):  # larger than a session may hold: nothing evicted
        _record(store, q, a, 3000)
    assert _listed(store, a) == [a3] and _on_disk(store, a) == [a3]  # no temp folder left behind
    store.update_meta(a, lambda m: m.update(demo=True))
    store.update_meta(b, lambda m: m.update(demo=True))
    c = _store_session(store)
    with pytest.raises(QuotaExceeded, match=r"total disk quota exceeded.*4000 bytes of it in demo or damaged"):
        q.check(c)  # a record like the recent ones (1000 bytes) cannot fit: demos hold 4000 of 4500
    c1 = _record(store, q, c, 400)  # a smaller one does
    c2 = _record(store, q, c, 400)  # 4800 > 4500: c's own record is the only evictable one
    assert _listed(store, c) == [c2] and _listed(store, demo) == [d1] and c1 != c2


def test_quota_refuse_mode_and_forks(tmp_path):
    store = SessionStore(tmp_path / "s")
    q = DiskQuota(store, session_bytes=2500, total_bytes=10_000, evict=False)
    a = _store_session(store)
    _record(store, q, a, 1000), _record(store, q, a, 1000)
    with pytest.raises(QuotaExceeded, match="session .* exceeded.*eviction is off"):
        _record(store, q, a, 1000)
    with pytest.raises(QuotaExceeded, match="eviction is off"):
        q.check(a)  # a record as large as the recent ones would not fit either: refused before any work
    assert len(_listed(store, a)) == 2 and len(_on_disk(store, a)) == 2
    with q.admit(None, q.usage(a), kind="copy"):  # a copy counts toward the total
        store.copy(a)
    assert q.total()[0] == 4000


def test_quota_check_uses_the_smallest_recent_record(tmp_path):
    store = SessionStore(tmp_path / "s")
    q = DiskQuota(store, session_bytes=2500, total_bytes=10_000)
    a = _store_session(store)
    assert q.expected("rollout") == 1
    _record(store, q, a, 1000)
    _record(store, q, a, 700)
    assert q.expected("rollout") == 700
    q.check(a)  # evicting makes room


# ---------------------------------------------------------------------------------------------- a real server
def _record_size(tmp_path: Path, ck: Path) -> int:
    """Bytes of the record of one 2-step rope rollout (seed 0, the session's goal) with the tiny checkpoint."""
    from app.backend import Backend
    from app.store import tree_bytes
    from app.service import Service

    s = Service(tmp_path / "probe", ck, backend=Backend(), persist_jobs=False)
    try:
        sid = s.create_session("rope", seed=0)["id"]
        (job,) = s.submit_rollouts(sid, max_steps=2)
        t0 = time.time()
        while s.job(job.id)["status"] not in ("done", "failed", "cancelled"):
            assert time.time() - t0 < 120
            time.sleep(0.05)
        j = s.job(job.id)
        assert j["status"] == "done", j
        return tree_bytes(s.store.rollout_dir(sid, j["rollout_id"]))
    finally:
        s.shutdown(timeout=5)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from app.testing import Server, tiny_checkpoint

    root = tmp_path_factory.mktemp("served")
    tiny_checkpoint(root / "ck")
    size = _record_size(root, root / "ck")
    mib = 2.0**20
    srv = Server(root / "sessions", root / "ck", extra_args=(
        "--session-quota-mb", repr(2.5 * size / mib), "--total-quota-mb", repr(3.5 * size / mib)))
    try:
        yield srv, root / "sessions", size
    finally:
        srv.stop()


def _chunked_without_end(port: int, path: str, chunk: bytes, n: int) -> int:
    """PUT ``n`` chunks and never the last one; the status of the answer (the server must answer before the end;
    send no more than it needs to decide, or a close with unread bytes could reset the connection)."""
    with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
        s.sendall(f"PUT {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
                  "Transfer-Encoding: chunked\r\n\r\n".encode())
        try:
            for _ in range(n):
                s.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
        except (BrokenPipeError, ConnectionResetError):
            pass
        head = b""
        while b"\r\n" not in head:
            got = s.recv(4096)
            if not got:
                break
            head += got
    return int(head.split()[1]) if head.startswith(b"HTTP/1.1") else -1


def test_hostile_bodies_are_refused_while_health_keeps_answering(served):
    """The issue's hostile bodies, all at once against a real server: each is refused with a clear 4xx, and
    /api/health answers every poll meanwhile (latency is measured in the benchmarks, not asserted here)."""
    srv, _, _ = served
    sid = srv.api.post("/api/sessions", json={"task": "rope"}).json()["id"]
    url = f"/api/sessions/{sid}/goal"
    hostile = {
        "16 MiB, 8M bad items": lambda c: c.put(url, content=b'{"points": [' + b"0," * ((16 << 20) // 2 - 8) + b"0]}",
                                               headers={"content-type": "application/json"}),
        "1 MiB, 500k bad items": lambda c: c.put(url, content=json.dumps({"points": [1] * 500_000}),
                                                headers={"content-type": "application/json"}),
        "62 MiB PLY, one row": lambda c: c.post(url + "/upload", files={"file": (
            "g.ply", _ply_head(N_ROPE) + b"0.1 " * (62 << 18))}),
        "200k points, wrong count": lambda c: c.put(url, json={"points": [[0.5, 0.0, 0.01]] * 200_000}),
    }
    expect = {"16 MiB, 8M bad items": (413, "JSON values"), "1 MiB, 500k bad items": (422, "points.0"),
              "62 MiB PLY, one row": (422, "longer than 1024 bytes"), "200k points, wrong count": (422, "expected 80")}
    out, health = {}, []
    done = threading.Event()

    def send(name, fn):
        with httpx.Client(base_url=srv.base, timeout=120) as c:
            r = fn(c)
            out[name] = (r.status_code, r.text)

    def poll():
        with httpx.Client(base_url=srv.base, timeout=60) as c:
            while not done.is_set():
                try:
                    health.append(c.get("/api/health").status_code)
                except httpx.HTTPError as exc:
                    health.append(repr(exc))
                time.sleep(0.01)

    p = threading.Thread(target=poll)
    p.start()
    ts = [threading.Thread(target=send, args=kv) for kv in hostile.items()]
    for t in ts:
        t.start()
    # 16 x 65,536 commas: over the 1,000,000 values at the 16th chunk; no end chunk follows
    unterminated = _chunked_without_end(srv.api_port, url, b"0," * 65536, 16)
    for t in ts:
        t.join(300)
    done.set()
    p.join(60)
    for name, (code, words) in expect.items():
        assert out[name][0] == code and words in out[name][1], (name, out[name][:2])
    assert unterminated == 413  # refused while it was still arriving (not 408 at the read timeout)
    assert len(health) >= 5 and set(health) == {200}, health
    assert srv.api.put(url, json={"points": [[0.5, 0.0, 0.01]] * N_ROPE}).status_code == 200


def test_disk_quota_evicts_then_answers_507_through_the_server(served):
    srv, sessions, size = served

    def rollout(sid):
        r = srv.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 2, "seeds": [0]})
        assert r.status_code == 202, r.text
        j = srv.wait_job(r.json()["job_ids"][0])
        assert j["status"] == "done", j
        return j["rollout_id"]

    def listed(sid):
        return [r["id"] for r in srv.api.get(f"/api/sessions/{sid}").json()["rollouts"]]

    def usage(sid):
        from app.store import tree_bytes

        return tree_bytes(sessions / sid / "rollouts")

    a, b, c = (srv.api.post("/api/sessions", json={"task": "rope"}).json()["id"] for _ in range(3))
    r1 = rollout(a)
    assert 0.9 * size < usage(a) < 1.1 * size, (usage(a), size)  # the probe's size holds: the plan below works
    r2, r3 = rollout(a), rollout(a)  # 3 records > 2.5: the session's oldest goes
    assert listed(a) == [r2, r3] and srv.api.get(f"/api/sessions/{a}/rollouts/{r1}").status_code == 404
    meta = srv.api.get(f"/api/sessions/{a}").json()
    assert [e["id"] for e in meta["evicted"]] == [r1] and meta["evicted"][0]["reason"] == "disk quota"
    assert not (sessions / a / "rollouts" / r1).exists() and usage(a) <= 2.5 * size
    r4, r5 = rollout(b), rollout(b)  # 4 records > 3.5 in total: the oldest of all non-demo sessions (r2) goes
    assert listed(a) == [r3] and listed(b) == [r4, r5]
    h = srv.api.get("/api/health").json()
    assert h["disk"]["evicted"]["records"] == 2 and abs(h["limits"]["total_quota_bytes"] - 3.5 * size) <= 1
    for sid in (a, b):  # now demos (as shipped): never evicted
        p = sessions / sid / "session.json"
        p.write_text(json.dumps(dict(json.loads(p.read_text()), demo=True)))
    r = srv.api.post("/api/rollouts", json={"session_id": c, "max_steps": 2, "seeds": [0]})
    assert r.status_code == 507 and "total disk quota exceeded" in r.json()["detail"], r.text
    assert "demo" in r.json()["detail"]
    assert listed(a) == [r3] and listed(b) == [r4, r5]  # nothing evicted for a refused request
