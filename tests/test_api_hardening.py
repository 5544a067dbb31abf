"""Issue 16, reliability and security of the service: every reproduction of the issue is a case here.

In-process cases drive the real FastAPI app (TestClient) over a real :class:`app.service.Service` (real
simulator resets, a tiny random-init DefWAM for rollouts); restart / SIGTERM / kill -9 / token / body-cap /
websocket cases run a real ``defwam serve`` subprocess over HTTP.
"""

from __future__ import annotations

import io
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.backend import Backend
from app.guard import Guard
from app.service import Service
from app.testing import ROOT, free_port, tiny_checkpoint

BASE = "http://127.0.0.1"
N_ROPE = 80


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("hard")
    ck = root / "ck"
    tiny_checkpoint(ck)  # task rope
    tiny_checkpoint(ck, name="tiny-granular", task="granular")
    return root, ck


@pytest.fixture(scope="module")
def backend():
    return Backend()


@pytest.fixture(scope="module")
def svc(dirs, backend):
    s = Service(dirs[0] / "sessions", dirs[1], backend=backend)
    yield s
    s.shutdown(timeout=5)


@pytest.fixture(scope="module")
def client(svc):
    with TestClient(create_app(svc), base_url=BASE) as c:
        yield c


def _make_service(dirs, backend, name, **kw) -> Service:
    return Service(dirs[0] / name, dirs[1], backend=backend, **kw)


def _wait(c, jid, timeout=60.0, states=("done", "failed", "cancelled")):
    t0 = time.time()
    while time.time() - t0 < timeout:
        j = c.get(f"/api/jobs/{jid}").json()
        if j["status"] in states:
            return j
        time.sleep(0.05)
    raise TimeoutError(f"job {jid}: {j}")


def _session(c, task="rope", **kw) -> str:
    r = c.post("/api/sessions", json={"task": task, **kw})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _raw_post(c, path, text):
    return c.post(path, content=text, headers={"content-type": "application/json"})


# ---------------------------------------------------------------------------------------------- 5xx -> 4xx
SCENE_CASES = [  # (task, raw JSON of scene_config, words in the message)
    ("rope", '{"foo": 1}', "unknown key"),
    ("rope", '{"shape": "zigzag"}', "shape"),
    ("rope", '{"center": "abc"}', "center"),
    ("rope", '{"yaw": NaN}', "yaw"),
    ("rope", '{"yaw": Infinity}', "yaw"),
    ("rope", '{"particles": [[0, 0, 0]]}', "particles"),
    ("rope", '{"q": [1, 2]}', "q"),
    ("rope", '{"q": "x"}', "q"),
    ("granular", '{"pile": 5}', "pile"),
    ("granular", '{"shape": "bent"}', "unknown key"),
    ("rope-hang", '{"stand": 3}', "stand"),
    ("rope-hang", '{"stand": {"height": 10}}', "height"),
    ("rope-hang", '{"stand": {"wobble": 1}}', "wobble"),
    ("rope-hang", '{"stand": {"position": [1e9, 0]}}', "outside the workspace"),
    ("rope", '{"center": [1e9, 1e9]}', "outside the workspace"),
    ("rope", '{"center": [0.69, 0.0], "shape": "straight", "yaw": 0.0}', "does not fit"),
    ("rope", '{"center": [true, 0.0]}', "center"),
    ("rope", '[1, 2]', "scene_config"),
]


def test_malformed_scene_config_is_422_and_writes_nothing(client):
    before = client.get("/api/sessions").json()
    for task, sc, words in SCENE_CASES:
        r = _raw_post(client, "/api/sessions", f'{{"task": "{task}", "scene_config": {sc}}}')
        assert r.status_code == 422, (task, sc, r.status_code, r.text)
        assert words in r.json()["detail"], (sc, r.json()["detail"])
    far = [[0.5, 0.0, 0.01]] * (N_ROPE - 1) + [[1e6, 0.0, 0.01]]  # particles at 1e6 m
    r = client.post("/api/sessions", json={"task": "rope", "scene_config": {"particles": far}})
    assert r.status_code == 422 and "outside the workspace" in r.json()["detail"], r.text
    tray_out = [[0.5, 0.0, 0.02]] * 2999 + [[0.3, 0.25, 0.02]]  # inside the workspace but outside the sand tray
    r = client.post("/api/sessions", json={"task": "granular", "scene_config": {"particles": tray_out}})
    assert r.status_code == 422 and "tray" in r.json()["detail"], r.text
    r = client.post("/api/sessions", json={"task": "rope", "scene_config": {"q": [9.0] * 8}})
    assert r.status_code == 422 and "joint limits" in r.json()["detail"], r.text
    assert client.get("/api/sessions").json() == before


def test_valid_scene_config_is_used_and_stored(client, backend):
    from defwam.tasks import get_task, task_names

    body = client.get("/openapi.json").json()["components"]["schemas"]["SessionCreate"]
    documented = {b["if"]["properties"]["task"]["const"]: b["then"]["properties"]["scene_config"]["anyOf"][0]
                  for b in body["allOf"]}
    assert sorted(documented) == sorted(task_names())
    props = body["properties"]["scene_config"]["properties"]
    for task, doc in documented.items():  # the documented keys and enums are the task's, which it checks
        t = get_task(task)
        assert sorted(doc["propertyNames"]["enum"]) == sorted(t.scene_keys), task
        for key, sch in t.scene_schema()["properties"].items():
            assert {k: v for k, v in props[key].items() if k != "description"} == {k: v for k, v in sch.items() if k != "description"}
            for value in sch.get("enum", []):
                assert t.validate_scene_config({key: value}) == {key: value}
    assert props["shape"]["enum"] == ["straight", "bent", "coiled", "random"] and props["pile"]["enum"][-1] == "random"
    sc = {"shape": "straight", "center": [0.5, 0.05], "yaw": 0.0}
    sid = _session(client, scene_config=sc)
    m = client.get(f"/api/sessions/{sid}", params={"arrays": True}).json()
    assert m["scene_config"] == sc
    pts = np.array(m["arrays"]["scene_points"])
    assert np.allclose(0.5 * (pts.min(0) + pts.max(0))[:2], [0.5, 0.05], atol=1e-4)
    assert np.ptp(pts[:, 1]) < 1e-6  # straight along x at yaw 0
    explicit = pts.copy()
    explicit[:, 1] -= 0.1
    sid2 = _session(client, scene_config={"particles": explicit.tolist()})
    got = np.array(client.get(f"/api/sessions/{sid2}", params={"arrays": True}).json()["arrays"]["scene_points"])
    assert np.allclose(got, explicit, atol=1e-5)
    sid3 = _session(client, task="rope-hang", scene_config={"stand": {"position": [0.55, 0.0], "height": 0.15}})
    obst = client.get(f"/api/sessions/{sid3}").json()["obstacles"]
    post = next(o for o in obst if o["name"] == "stand_post")
    assert np.allclose(post["position"][:2], [0.55, 0.0]), obst


BAD_PLY = [  # (file body, words in the message)
    (b"ply\nformat ascii 1.0\nelement vertex abc\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
     "whole number"),
    (b"ply\nformat ascii 1.0\nelement vertex\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
     "element <name> <count>"),
    (b"ply\nformat\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n", "format"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nproperty float y\nproperty float z\nend_header\n0 0 0\n",
     "property <type> <name>"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header", "newline"),
    (b"ply\nformat ascii 1.0\nelement vertex -3\nproperty float x\nend_header\n", "whole number"),
    (b"ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nend_header\n", "unknown format"),
    (b"ply\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n", "no 'format'"),
    (b"ply\nformat ascii 1.0\nelement vertex 99999999999\nproperty float x\nend_header\n", "too many"),
    (b"ply\nformat ascii 1.0\nbogus\nend_header\n", "unknown keyword"),
    (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2\n", "PLY"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00",
     "PLY"),
    (b"ply\xff\xfe\nformat ascii 1.0\nend_header\n", "PLY"),
]


def test_malformed_ply_upload_is_422_and_goal_unchanged(client):
    sid = _session(client, goal_preset="U")
    goal = client.get(f"/api/sessions/{sid}/goal").json()["points"]
    for data, words in BAD_PLY:
        r = client.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.ply", data)})
        assert r.status_code == 422, (data, r.status_code, r.text)
        assert words in r.json()["detail"], (data, r.json()["detail"])
    assert client.get(f"/api/sessions/{sid}/goal").json()["points"] == goal
    pts = np.array(goal) + [0.0, 0.02, 0.0]
    ply = ("ply\nformat ascii 1.0\ncomment ok\nelement vertex %d\nproperty float x\nproperty float y\nproperty float z\n"
           "end_header\n" % len(pts) + "".join(f"{x} {y} {z}\n" for x, y, z in pts)).encode()
    r = client.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.ply", ply)})
    assert r.status_code == 200, r.text
    assert np.allclose(client.get(f"/api/sessions/{sid}/goal").json()["points"], pts, atol=1e-5)
    assert client.post("/api/sessions/nosuch/goal/upload", files={"file": ("g.ply", ply)}).status_code == 404


def test_damaged_sessions_are_4xx_and_listed_as_broken(client, svc):
    sid = _session(client, goal_preset="U")
    jid = client.post("/api/rollouts", json={"session_id": sid, "max_steps": 1}).json()["job_ids"][0]
    rid = _wait(client, jid)["rollout_id"]
    d = svc.store.root / sid
    # a listed rollout whose folder is missing: 404 with a message, never 500
    os.rename(d / "rollouts" / rid, d / "rollouts" / ".gone")
    for path in (f"/api/sessions/{sid}/rollouts/{rid}", f"/api/sessions/{sid}/rollouts/{rid}/record.npz",
                 f"/api/sessions/{sid}/rollouts/{rid}/record.json"):
        r = client.get(path)
        assert r.status_code == 404 and "missing" in r.json()["detail"], (path, r.text)
    r = client.post("/api/screenshots", json={"session_id": sid, "rollout_id": rid})
    assert r.status_code == 404 and "missing" in r.json()["detail"], r.text
    r = client.post("/api/rollouts", json={"session_id": sid, "max_steps": 1})  # the session itself still works
    assert r.status_code == 202 and _wait(client, r.json()["job_ids"][0])["status"] == "done"
    os.rename(d / "rollouts" / ".gone", d / "rollouts" / rid)
    # a truncated record.npz: 409
    npz = d / "rollouts" / rid / "record.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    r = client.get(f"/api/sessions/{sid}/rollouts/{rid}")
    assert r.status_code == 409 and "damaged" in r.json()["detail"], r.text
    # a missing goal.npz: 409 on reading it and on submitting with the session goal
    sid_g = _session(client)
    (svc.store.root / sid_g / "goal.npz").unlink()
    assert client.get(f"/api/sessions/{sid_g}/goal").status_code == 409
    r = client.post("/api/rollouts", json={"session_id": sid_g})
    assert r.status_code == 409 and "goal.npz" in r.json()["detail"], r.text
    # a truncated session.json: 409 on every route, and the list flags it instead of failing
    sj = d / "session.json"
    sj.write_bytes(sj.read_bytes()[: len(sj.read_bytes()) // 2])
    for method, path, body in [("GET", f"/api/sessions/{sid}", None), ("GET", f"/api/sessions/{sid}/goal", None),
                               ("PATCH", f"/api/sessions/{sid}", {"name": "x"}), ("PUT", f"/api/sessions/{sid}/goal",
                                                                                   {"points": [[0.5, 0, 0.01]] * N_ROPE}),
                               ("POST", "/api/rollouts", {"session_id": sid}),
                               ("GET", f"/api/sessions/{sid}/rollouts/{rid}", None),
                               ("GET", f"/api/presets/rope/U?session_id={sid}", None),
                               ("POST", "/api/screenshots", {"session_id": sid})]:
        r = client.request(method, path, json=body)
        assert r.status_code == 409 and "damaged" in r.json()["detail"], (method, path, r.status_code, r.text)
    sj2 = svc.store.root / sid_g / "session.json"
    sj2.write_text('["not", "a", "session"]')
    listed = {s["id"]: s for s in client.get("/api/sessions").json()}
    assert listed[sid]["broken"] is True and "session.json" in listed[sid]["error"]
    assert listed[sid_g]["broken"] is True
    assert all(not s.get("broken") for k, s in listed.items() if k not in (sid, sid_g))
    assert client.get("/api/health").status_code == 200
    assert client.delete(f"/api/sessions/{sid}").status_code == 204  # a damaged session can still be deleted
    assert client.delete(f"/api/sessions/{sid_g}").status_code == 204


# ---------------------------------------------------------------------------------------------- bounded work
def test_body_caps_before_parsing(svc):
    app = create_app(svc, max_body_bytes=200_000, max_upload_bytes=300_000)
    with TestClient(app, base_url=BASE) as c:
        sid = _session(c)
        big = json.dumps({"points": [[0.5, 0.0, 0.01]] * 20_000})  # ~400 kB
        r = c.put(f"/api/sessions/{sid}/goal", content=big, headers={"content-type": "application/json"})
        assert r.status_code == 413 and "too large" in r.json()["detail"]

        def chunks():  # no Content-Length: the bytes received are counted
            for _ in range(40):
                yield b" " * 10_000

        r = c.put(f"/api/sessions/{sid}/goal", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413, r.text
        r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.npy", b"\x00" * 400_000)})
        assert r.status_code == 413, r.text
        r = c.put(f"/api/sessions/{sid}/goal", content=b"{", headers={"content-type": "application/json"})
        assert r.status_code == 422 and "invalid JSON" in r.json()["detail"]
        assert c.put(f"/api/sessions/{sid}/goal", json={"points": [[0.5, 0.0, 0.01]] * N_ROPE}).status_code == 200
    app = create_app(svc, large_body_bytes=1000)  # every body here goes to the parser process
    with TestClient(app, base_url=BASE) as c:
        sid = _session(c)
        pts = [[0.5, 0.01 * (i % 7), 0.01] for i in range(N_ROPE)]
        r = c.put(f"/api/sessions/{sid}/goal", json={"points": pts, "name": "via-process"})
        assert r.status_code == 200 and r.json()["goal_name"] == "via-process", r.text
        assert np.allclose(c.get(f"/api/sessions/{sid}/goal").json()["points"], pts)
        r = c.put(f"/api/sessions/{sid}/goal", json={"points": pts + [[0, 0]]})
        assert r.status_code == 422 and "points.80" in r.json()["detail"], r.text
        parser = app.state.body_parser
        assert parser._pool is not None and parser.large_bytes == 1000  # the process did it (no fallback)


def test_queue_limit_429_with_retry_after(dirs, backend):
    s = _make_service(dirs, backend, "q", max_pending_jobs=2)
    try:
        with TestClient(create_app(s), base_url=BASE) as c:
            sid = _session(c)
            r = c.post("/api/rollouts", json={"session_id": sid, "seeds": [0, 1, 2]})
            assert r.status_code == 422 and "larger than" in r.json()["detail"] or "batch too large" in r.json()["detail"]
            ids = c.post("/api/rollouts", json={"session_id": sid, "seeds": [0, 1], "max_steps": 2000}).json()["job_ids"]
            r = c.post("/api/rollouts", json={"session_id": sid, "max_steps": 1})
            assert r.status_code == 429 and "queue full" in r.json()["detail"], r.text
            assert int(r.headers["Retry-After"]) >= 1
            for j in ids:
                c.post(f"/api/jobs/{j}/cancel")
            for j in ids:
                assert _wait(c, j)["status"] == "cancelled"
            r = c.post("/api/rollouts", json={"session_id": sid, "max_steps": 1})
            assert r.status_code == 202
            _wait(c, r.json()["job_ids"][0])
    finally:
        s.shutdown(timeout=5)


def test_job_history_is_bounded_on_disk_too(dirs, backend):
    s = _make_service(dirs, backend, "hist", job_history=2)
    try:
        with TestClient(create_app(s), base_url=BASE) as c:
            sid = _session(c)
            ids = c.post("/api/rollouts", json={"session_id": sid, "seeds": [0, 1, 2, 3, 4], "max_steps": 1}).json()["job_ids"]
            t0 = time.time()
            while True:  # one snapshot per poll: four separate reads raced with the workers on a loaded machine
                h = c.get("/api/health").json()["jobs"]
                if h["done"] + h["running"] + h["queued"] <= 2 and h["done"] >= 2:
                    break
                assert time.time() - t0 < 60
                time.sleep(0.05)
            jobs = c.get("/api/jobs").json()
            assert len(jobs) == 2 and {j["id"] for j in jobs} == set(ids[-2:])
            assert c.get(f"/api/jobs/{ids[0]}").status_code == 404
            jobs_dir = s.store.root / ".jobs"
            t0 = time.time()  # the disk follows the memory right after (outside the pool's lock)
            while len(list(jobs_dir.glob("*.json"))) != 2 or list(jobs_dir.glob("*.goal.npy")):
                assert time.time() - t0 < 10, sorted(p.name for p in jobs_dir.iterdir())
                time.sleep(0.05)
            assert sorted(p.stem for p in jobs_dir.glob("*.json")) == sorted(ids[-2:])  # goals dropped once finished
            assert len(c.get("/api/jobs", params={"limit": 1}).json()) == 1
            assert c.get("/api/jobs", params={"status": "failed"}).json() == []
            assert len(c.get(f"/api/sessions/{sid}").json()["rollouts"]) == 5  # results stay with the session
    finally:
        s.shutdown(timeout=5)


def test_session_and_rollout_quotas_409(dirs, backend):
    s = _make_service(dirs, backend, "quota", max_sessions=2, max_rollouts_per_session=2)
    try:
        with TestClient(create_app(s), base_url=BASE) as c:
            a = _session(c)
            _session(c)
            r = c.post("/api/sessions", json={"task": "rope"})
            assert r.status_code == 409 and "quota" in r.json()["detail"]
            r = c.post("/api/rollouts", json={"session_id": a, "seeds": [0, 1, 2], "max_steps": 1})
            assert r.status_code == 409 and "rollouts" in r.json()["detail"]
            ids = c.post("/api/rollouts", json={"session_id": a, "seeds": [0, 1], "max_steps": 1}).json()["job_ids"]
            assert [_wait(c, j)["status"] for j in ids] == ["done", "done"]
            assert c.post("/api/rollouts", json={"session_id": a, "max_steps": 1}).status_code == 409
            assert c.delete(f"/api/sessions/{a}").status_code == 204
            assert c.post("/api/sessions", json={"task": "rope"}).status_code == 201
    finally:
        s.shutdown(timeout=5)


def test_health_reads_no_session_json(dirs, backend, monkeypatch):
    s = _make_service(dirs, backend, "health", persist_jobs=False)
    with TestClient(create_app(s), base_url=BASE) as c:
        sid = _session(c)
        src = s.store.root / sid
        for i in range(150):  # copies of one session (as a big store would have)
            d = s.store.root / f"copy{i:03d}"
            d.mkdir()
            for f in src.iterdir():
                if f.is_file():
                    (d / f.name).write_bytes(f.read_bytes())
        from app.store import SessionStore

        def boom(*a, **k):
            raise AssertionError("health read a session.json")

        monkeypatch.setattr(SessionStore, "_read_meta", boom)
        h = c.get("/api/health")
        assert h.status_code == 200 and h.json()["sessions"] == 151
        monkeypatch.undo()
        assert c.delete(f"/api/sessions/{sid}").status_code == 204
        assert c.get("/api/health").json()["sessions"] == 150
        assert len(c.get("/api/sessions").json()) == 150


def test_one_torch_thread_per_worker_by_default(dirs, backend):
    seen: dict[str, int] = {}

    def run(service, key):
        import torch

        service.jobs.add_listener(lambda j: seen.setdefault(key, torch.get_num_threads()) if j.step >= 1 else None)
        with TestClient(create_app(service), base_url=BASE) as c:
            sid = _session(c)
            jid = c.post("/api/rollouts", json={"session_id": sid, "max_steps": 2}).json()["job_ids"][0]
            assert _wait(c, jid)["status"] == "done"
        service.shutdown(timeout=5)

    assert Backend().torch_threads == 1 and Service.__init__.__kwdefaults__["torch_threads"] == 1
    run(_make_service(dirs, backend, "th1"), "default")
    run(Service(dirs[0] / "th2", dirs[1], backend=Backend(torch_threads=2)), "two")
    assert seen == {"default": 1, "two": 2}


def test_checkpoint_of_another_task_refused_and_empty_goals(client):
    sid = _session(client)
    r = client.post("/api/rollouts", json={"session_id": sid, "checkpoint": "tiny-granular", "max_steps": 1})
    assert r.status_code == 422 and "trained for task 'granular'" in r.json()["detail"], r.text
    hang = _session(client, task="rope-hang")
    assert "tiny-rope" in [c["name"] for c in client.get("/api/checkpoints", params={"task": "rope-hang"}).json()]
    r = client.post("/api/rollouts", json={"session_id": hang, "checkpoint": "tiny-granular", "max_steps": 1})
    assert r.status_code == 422, r.text
    r = client.post("/api/rollouts", json={"session_id": hang, "checkpoint": "tiny-rope", "max_steps": 1})
    assert r.status_code == 202, r.text  # rope checkpoints drive rope-hang, as the checkpoint list offers them
    assert _wait(client, r.json()["job_ids"][0])["status"] == "done"
    sand = _session(client, task="granular")
    r = client.post("/api/rollouts", json={"session_id": sand, "checkpoint": "tiny-rope", "max_steps": 1})
    assert r.status_code == 422 and "trained for task 'rope'" in r.json()["detail"]
    r = client.post("/api/rollouts", json={"session_id": sand, "max_steps": 1})  # the default is the granular one
    assert r.status_code == 202 and client.get(f"/api/jobs/{r.json()['job_ids'][0]}").json()["checkpoint"] == "tiny-granular"
    _wait(client, r.json()["job_ids"][0])
    for body, word in [({"goals": []}, "goals must not be empty"), ({"seeds": []}, "seeds must not be empty")]:
        r = client.post("/api/rollouts", json={"session_id": sid, **body})
        assert r.status_code == 422 and word in r.json()["detail"], r.text


# ---------------------------------------------------------------------------------------------- security
def test_host_origin_and_token_checks(svc):
    with TestClient(create_app(svc), base_url=BASE) as c:
        sid = _session(c)
        goal = c.get(f"/api/sessions/{sid}/goal").json()["points"]
        buf = io.BytesIO()
        np.save(buf, np.array(goal, np.float32) + [0.0, 0.03, 0.0])
        r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.npy", buf.getvalue())},
                   headers={"Origin": "http://evil.example"})
        assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
        r = c.post("/api/sessions", json={"task": "rope"}, headers={"Origin": "null"})
        assert r.status_code == 403
        assert c.get(f"/api/sessions/{sid}/goal").json()["points"] == goal  # not replaced
        r = c.get("/api/sessions", headers={"Host": "evil.example:8000"})
        assert r.status_code == 403 and "Host" in r.json()["detail"]
        r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.npy", buf.getvalue())},
                   headers={"Origin": "http://127.0.0.1:8080"})  # another local app's page (issue 29: was accepted)
        assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
        r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.npy", buf.getvalue())},
                   headers={"Origin": BASE})  # this server's own page (/docs)
        assert r.status_code == 200, r.text
    with TestClient(create_app(svc, guard=Guard("127.0.0.1", ports=[8000, 8080])), base_url=f"{BASE}:8000") as c:
        r = c.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.npy", buf.getvalue())},
                   headers={"Origin": "http://localhost:8080"})  # the UI page of this server (its other port)
        assert r.status_code == 200, r.text
    guard = Guard("0.0.0.0", token="s3cret-token", allow_hosts=["inspector.lab"])
    with TestClient(create_app(svc, guard=guard), base_url="http://inspector.lab") as c:
        assert c.get("/api/health").json() == {"status": "ok"}  # public, but no details without the token
        assert c.get("/docs").status_code == 200 and "set-cookie" not in c.get("/docs").headers
        assert "defwam_token=s3cret-token" in c.get("/docs", params={"token": "s3cret-token"}).headers["set-cookie"]
        c.cookies.clear()
        assert c.get("/openapi.json").json()["components"]["securitySchemes"]["token"]["scheme"] == "bearer"
        r = c.get("/api/sessions")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.delete(f"/api/sessions/{sid}").status_code == 401
        assert c.get("/api/sessions", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/api/sessions", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
        r = c.get("/api/sessions", params={"token": "s3cret-token"})  # a browser link: sets the cookie
        assert r.status_code == 200 and "defwam_token=s3cret-token" in r.headers["set-cookie"]
        assert "SameSite=Strict" in r.headers["set-cookie"]
        assert c.get("/api/sessions").status_code == 200  # the cookie now
        c.cookies.clear()
        assert c.get("/api/sessions", headers={"Host": "evil.example"}).status_code == 403


def test_openapi_documents_errors(client):
    spec = client.get("/openapi.json").json()
    comps = spec["components"]["schemas"]
    assert comps["ValidationErrorOut"]["properties"]["detail"]["type"] == "string"
    for path, method in [("/api/sessions/{sid}", "get"), ("/api/rollouts", "post"), ("/api/jobs/{job_id}", "get")]:
        resp = spec["paths"][path][method]["responses"]
        assert {"400", "404", "409", "422"} <= set(resp), (path, resp.keys())
        assert resp["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ValidationErrorOut")
    body = spec["paths"]["/api/sessions"]["post"]["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    assert body.endswith("/SessionCreate") and "SessionCreate" in comps and "GoalIn" in comps
    r = client.post("/api/rollouts", json={"session_id": 5})
    assert r.status_code == 422 and isinstance(r.json()["detail"], str) and r.json()["errors"][0]["loc"][0] == "body"
    assert client.get("/api/sessions/UPPER").status_code == 400
    assert client.get("/api/jobs/nojob").status_code == 404


def _value(schema, comps, rng, depth=0):
    """A schema-valid-ish value for a JSON schema (for the fuzzer's starting points)."""
    if "$ref" in schema:
        return _value(comps[schema["$ref"].rsplit("/", 1)[1]], comps, rng, depth)
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return _value(rng.choice(schema[key]), comps, rng, depth)
    t = schema.get("type")
    if "enum" in schema:
        return rng.choice(schema["enum"])
    if "const" in schema:
        return schema["const"]
    if t == "object" or "properties" in schema:
        return {k: _value(v, comps, rng, depth + 1) for k, v in schema.get("properties", {}).items()
                if k in schema.get("required", []) or rng.random() < 0.5}
    if t == "array":
        if "prefixItems" in schema:
            return [_value(s, comps, rng, depth + 1) for s in schema["prefixItems"]]
        return [_value(schema.get("items", {}), comps, rng, depth + 1) for _ in range(rng.randint(0, 2 if depth else 3))]
    if t == "integer":
        return rng.choice([0, 1, 2, schema.get("maximum", 7)])
    if t == "number":
        return rng.choice([0.0, 0.5, 0.01])
    if t == "boolean":
        return rng.random() < 0.5
    if t == "string":
        return rng.choice(["", "rope", "U", "x" * 70, "../etc", "s0"])
    return None


NASTY = [None, True, -1, 0, 2**63, -1e308, 1e308, "", "abc", "\u0000", "../../x", [], [[1, 2]], {}, {"a": 1}, [None] * 3,
         "NaN", 0.5]


def test_schema_fuzz_never_5xx(client, svc):
    """A small schemathesis-like run: every operation of the OpenAPI schema, schema-shaped and broken bodies and
    path parameters (seeded), against the live app; no answer may be a 5xx."""
    sid = _session(client)
    spec = client.get("/openapi.json").json()
    comps = spec["components"]["schemas"]
    rng = random.Random(16)
    n = 0
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            schema = (op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema"))
            for i in range(14):
                url = path
                for name in re.findall(r"{(\w+)}", path):
                    val = rng.choice([sid, sid, "nosuch", "UPPER", "a" * 80, "rope", "U", "record.npz", "%2e%2e"])
                    url = url.replace("{" + name + "}", val)
                kw = {}
                if schema is not None:
                    body = _value(schema, comps, rng)
                    if i % 2 and isinstance(body, dict) and body:
                        k = rng.choice(list(body))
                        body[k] = rng.choice(NASTY)
                    elif i % 7 == 3:
                        body = rng.choice(NASTY)
                    if isinstance(body, dict) and "session_id" in body and rng.random() < 0.7:
                        body["session_id"] = sid
                    if isinstance(body, dict) and "max_steps" in body:
                        body["max_steps"] = min(int(body["max_steps"]) if isinstance(body["max_steps"], int) else 1, 2)
                    kw["content"] = json.dumps(body)
                    kw["headers"] = {"content-type": "application/json"}
                if op.get("parameters") and rng.random() < 0.5:
                    kw["params"] = {p["name"]: rng.choice(["", "x", "-1", "99999", "true", "npy", "ply"])
                                    for p in op["parameters"] if p["in"] == "query"}
                if "upload" in path:
                    kw = {"files": {"file": (rng.choice(["g.ply", "g.npy", "g.txt", ""]),
                                             rng.choice([b"", b"ply\n", b"\x93NUMPY", os.urandom(64)]))}}
                r = client.request(method.upper(), url, **kw)
                n += 1
                assert r.status_code < 500, (method, url, kw.get("content", "")[:300], r.status_code, r.text[:300])
                if r.status_code >= 400:
                    assert isinstance(r.json()["detail"], str)
    assert n > 200
    for j in svc.jobs.list():  # leave nothing running for the next tests
        svc.jobs.cancel(j.id)


# ---------------------------------------------------------------------------------------------- real server
class Serve:
    """``defwam serve`` in a subprocess; ``stop()`` sends SIGTERM, ``kill()`` SIGKILL."""

    def __init__(self, sessions: Path, ck: Path, *extra: str, tmpdir: Path | None = None, token: str | None = None) -> None:
        self.api_port, self.ui_port = free_port(), free_port()
        cmd = [sys.executable, "-m", "defwam.cli", "serve", "--port", str(self.ui_port), "--api-port", str(self.api_port),
               "--sessions", str(sessions), "--checkpoint-dir", str(ck), *extra]
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        if tmpdir is not None:
            env["TMPDIR"] = str(tmpdir)
        self.log_path = sessions.parent / f"serve-{self.api_port}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)
        self.token = token
        self.api = httpx.Client(base_url=f"http://127.0.0.1:{self.api_port}", timeout=30.0)
        t0 = time.time()
        while True:
            assert self.proc.poll() is None, self.log()
            assert time.time() - t0 < 90, self.log()
            try:
                if self.api.get("/api/health").status_code == 200 and "REST API" in self.log():
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        if token is None and "access token" in self.log():
            self.token = re.search(r"access token \([^)]*\): (\S+)", self.log()).group(1)
        if self.token:
            self.api.headers["Authorization"] = f"Bearer {self.token}"

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def wait(self, jid, states=("done", "failed", "cancelled"), timeout=60.0) -> dict:
        t0 = time.time()
        while time.time() - t0 < timeout:
            j = self.api.get(f"/api/jobs/{jid}").json()
            if j["status"] in states:
                return j
            time.sleep(0.1)
        raise TimeoutError(j)

    def stop(self, sig=signal.SIGTERM, timeout=30.0) -> int:
        self.api.close()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise
        self._log.close()
        return self.proc.returncode


def test_jobs_survive_sigterm_and_kill9_and_sigterm_cleans_up(dirs, tmp_path):
    import shutil
    import tempfile

    sessions, ck = tmp_path / "sessions", dirs[1]
    tmpdir = Path(tempfile.mkdtemp(prefix="dwt", dir="/tmp"))  # short: Chromium's socket path must fit 108 bytes
    try:
        _survive(sessions, ck, tmpdir)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def _survive(sessions, ck, tmpdir):
    # 1. with the headless renderer and a 1 MiB body cap; SIGTERM while a job runs
    s1 = Serve(sessions, ck, "--max-body-mb", "1", "--render-port", str(free_port()), tmpdir=tmpdir)
    try:
        sid = s1.api.post("/api/sessions", json={"task": "rope"}).json()["id"]
        r = s1.api.put(f"/api/sessions/{sid}/goal", content=(b" " * 64_000 for _ in range(20)),
                       headers={"content-type": "application/json"})  # chunked, 1.28 MB
        assert r.status_code == 413, r.text
        with socket.create_connection(("127.0.0.1", s1.api_port), timeout=30) as so:  # 143 MB announced: refused at once
            so.sendall(f"PUT /api/sessions/{sid}/goal HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                       f"Content-Length: {143 * 10**6}\r\n\r\n{{\"points\": [".encode())
            assert so.recv(4096).split(b"\r\n", 1)[0].split()[1] == b"413"
        long_job = s1.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 2000}).json()["job_ids"][0]
        s1.wait(long_job, states=("running",))
        t0 = time.time()
        while not s1.api.get("/api/health").json()["renderer"] or not list(tmpdir.glob("defwam-serve-*/defwam-chromium-*")):
            assert time.time() - t0 < 60, s1.log()
            time.sleep(0.2)
    finally:
        rc = s1.stop(signal.SIGTERM)
    assert rc == 0, s1.log()
    assert "stopped (SIGTERM)" in s1.log()
    assert list(tmpdir.iterdir()) == [], list(tmpdir.rglob("*"))  # browser profile and Chromium's temp files removed
    # 2. restart beyond loopback (a token is generated): the interrupted job was re-queued and resumes
    s2 = Serve(sessions, ck, "--host", "0.0.0.0", "--no-screenshots", "--torch-threads", "1")
    try:
        assert s2.token and s2.log().count(s2.token) == 1  # a generated token is printed once
        assert httpx.get(f"http://127.0.0.1:{s2.api_port}/api/sessions").status_code == 401
        assert httpx.get(f"http://127.0.0.1:{s2.api_port}/api/health").status_code == 200
        j = s2.wait(long_job, states=("running",))
        assert j["resumed"] is True and "shutdown" in j["note"]
        t0 = time.time()
        while s2.api.get(f"/api/jobs/{long_job}").json()["step"] < 1:  # its "running" record is on disk by now
            assert time.time() - t0 < 60
            time.sleep(0.1)
        queued = s2.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 1, "seeds": [3, 4]}).json()["job_ids"]
        assert [s2.api.get(f"/api/jobs/{q}").json()["status"] for q in queued] == ["queued", "queued"]
    finally:
        s2.stop(signal.SIGKILL)
    # 3. after kill -9: the running job is re-queued (continued from its loop state or re-run: issue 29 item 5,
    # tests/test_job_resume.py) and cancelled here; the queued ones resume and finish
    s3 = Serve(sessions, ck, "--no-screenshots", "--torch-threads", "1")
    try:
        j = s3.api.get(f"/api/jobs/{long_job}").json()
        assert j["status"] in ("queued", "running") and j["resumed"] and "server died" in j["note"], j
        assert s3.api.post(f"/api/jobs/{long_job}/cancel").status_code == 200
        assert s3.wait(long_job)["status"] == "cancelled"
        done = [s3.wait(q, timeout=120) for q in queued]
        assert all(d["status"] == "done" and d["resumed"] for d in done), done
        assert sorted(x["seed"] for x in done) == [3, 4]
        rollouts = s3.api.get(f"/api/sessions/{sid}").json()["rollouts"]
        assert sorted(r["id"] for r in rollouts) == sorted(d["rollout_id"] for d in done)
        assert "3 resumed, 0 failed" in s3.log()
    finally:
        assert s3.stop() == 0


def test_serve_refuses_busy_api_port_before_banner(dirs, tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "defwam.cli", "serve", "--api-port", str(port), "--port", str(free_port()),
                            "--sessions", str(tmp_path / "s"), "--no-screenshots"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "cannot bind the REST API" in p.stderr and "REST API:" not in p.stdout and "inspector UI:" not in p.stdout


def test_viser_websocket_checks_origin_and_host(dirs):
    import viser
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from app.guard import guard_viser

    with guard_viser(Guard("127.0.0.1")):
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    port = server.get_port()
    try:
        proto = [f"viser-v{viser.__version__}"]
        with pytest.raises(InvalidStatus) as e:
            connect(f"ws://127.0.0.1:{port}/", origin="http://evil.example", subprotocols=proto, proxy=None, open_timeout=10)
        assert e.value.response.status_code == 403
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{port}/", additional_headers={"Host": "rebind.evil.example"}, subprotocols=proto,
                    proxy=None, open_timeout=10)
        with connect(f"ws://127.0.0.1:{port}/", origin=f"http://127.0.0.1:{port}", subprotocols=proto, proxy=None,
                     open_timeout=10) as ws:
            assert ws.recv(timeout=10)  # the UI's first messages arrive
        assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 200
        assert httpx.get(f"http://127.0.0.1:{port}/", headers={"Host": "evil.example"}).status_code == 403
    finally:
        server.stop()
    tok = Guard("0.0.0.0", token="t0ken-t0ken")
    with guard_viser(tok):
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    port = server.get_port()
    try:
        assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 401
        r = httpx.get(f"http://127.0.0.1:{port}/?token=t0ken-t0ken")
        assert r.status_code == 200 and "defwam_token=t0ken-t0ken" in r.headers["set-cookie"]
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{port}/", subprotocols=[f"viser-v{viser.__version__}"], proxy=None, open_timeout=10)
        with connect(f"ws://127.0.0.1:{port}/", subprotocols=[f"viser-v{viser.__version__}"], proxy=None, open_timeout=10,
                     additional_headers={"Cookie": "defwam_token=t0ken-t0ken"}) as ws:
            assert ws.recv(timeout=10)
    finally:
        server.stop()


def test_session_files_that_parse_but_hold_wrong_data_are_409_not_500(client, svc):
    import json as _json

    sid = _session(client, goal_preset="U")
    jid = client.post("/api/rollouts", json={"session_id": sid, "max_steps": 1}).json()["job_ids"][0]
    rid = _wait(client, jid)["rollout_id"]
    sj = svc.store.root / sid / "session.json"
    good = sj.read_text()
    meta = _json.loads(good)
    variants = {
        "unknown task": ({**meta, "task": "cloth"}, "unknown task"),
        "string seed": ({**meta, "seed": "3"}, "'seed'"),
        "string camera": ({**meta, "camera": "top"}, "'camera'"),
        "camera far away": ({**meta, "camera": {"position": [1e308, 0, 0], "look_at": [0, 0, 0], "fov": 50}}, "'camera'"),
        "bad obstacles": ({**meta, "obstacles": [1, 2]}, "'obstacles'"),
        "non-object rollout entry": ({**meta, "rollouts": ["r1"]}, "'rollouts'[0]"),
        "notes not a string": ({**meta, "notes": {"a": 1}}, "'notes'"),
    }
    routes = [("GET", f"/api/sessions/{sid}", None), ("GET", f"/api/sessions/{sid}/goal", None),
              ("PATCH", f"/api/sessions/{sid}", {"name": "x"}), ("POST", "/api/rollouts", {"session_id": sid}),
              ("GET", f"/api/sessions/{sid}/rollouts/{rid}", None), ("POST", "/api/screenshots", {"session_id": sid})]
    texts = {k: (_json.dumps(v), w) for k, (v, w) in variants.items()}
    texts["NaN"] = (good.replace('"seed": ', '"seed": NaN, "x": ', 1), "NaN")
    texts["Infinity"] = (good.replace('"created": ', '"created": Infinity, "y": ', 1), "Infinity")
    for label, (text, word) in texts.items():
        sj.write_text(text)
        for method, path, body in routes:
            r = client.request(method, path, json=body)
            assert r.status_code == 409 and "damaged" in r.json()["detail"] and word in r.json()["detail"], (
                label, method, path, r.status_code, r.text)
        listed = {s["id"]: s for s in client.get("/api/sessions").json()}
        assert listed[sid]["broken"] is True, label
    sj.write_text(good)  # repaired by hand: the session works again, nothing was lost
    assert client.get(f"/api/sessions/{sid}").status_code == 200
    assert client.get(f"/api/sessions/{sid}/rollouts/{rid}").status_code == 200


def test_the_store_never_writes_nan_into_session_json(svc):
    import json as _json

    from app.store import _no_constant

    sid = next(s["id"] for s in svc.store.list() if not s.get("broken"))
    svc.store.update_meta(sid, lambda m: m.update(probe=float("nan"), probe2=[1.0, float("inf")]))
    raw = (svc.store.root / sid / "session.json").read_text()
    back = _json.loads(raw, parse_constant=_no_constant)  # standard JSON: parses without NaN / Infinity
    assert back["probe"] is None and back["probe2"] == [1.0, None]


def test_ids_with_a_trailing_newline_and_far_cameras_are_refused(client, svc):
    from app.store import StoreError, check_id

    with pytest.raises(StoreError):
        check_id("abc\n")
    assert check_id("abc") == "abc"
    assert client.get("/api/sessions/abc%0A").status_code in (400, 404, 422)
    sid = _session(client)
    r = client.patch(f"/api/sessions/{sid}", json={"camera": {"position": [1e308, 0, 0], "look_at": [0.5, 0, 0]}})
    assert r.status_code in (400, 422) and "camera" in r.text, r.text
    r = client.patch(f"/api/sessions/{sid}", json={"camera": {"position": [1.0, -0.5, 0.5], "look_at": [0.5, 0, 0]}})
    assert r.status_code == 200


def test_openapi_bounds_are_json_schema_keywords():
    """Issue 29 item 8: field bounds appear as JSON Schema's minimum / maximum / exclusive*, never pydantic's
    ge / le / lt / gt (which no client understands)."""
    import json as _json
    import re
    import tempfile

    from app.api import create_app
    from app.service import Service

    svc = Service(tempfile.mkdtemp(), ROOT / "static" / "checkpoints", device="cpu", torch_threads=1)
    try:
        spec = _json.dumps(create_app(svc).openapi())
    finally:
        svc.shutdown()
    assert not re.findall(r'"(ge|le|lt|gt)":', spec)
    assert '"exclusiveMaximum": 2147483648' in spec  # the seed's bound, now visible to clients
    paths = _json.loads(spec)["paths"]  # binary downloads are declared with their content types
    goal = paths["/api/sessions/{sid}/goal"]["get"]["responses"]["200"]["content"]
    assert {"application/json", "application/octet-stream", "text/plain"} <= set(goal)
    rec = paths["/api/sessions/{sid}/rollouts/{rid}/{fname}"]["get"]["responses"]["200"]["content"]
    assert "application/octet-stream" in rec
