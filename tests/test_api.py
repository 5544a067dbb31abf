"""REST API against a real `defwam serve` (uvicorn + viser) subprocess over HTTP, real simulator and a tiny
random-init DefWAM checkpoint: sessions, batch rollouts, bad inputs, worker failures, restart survival."""

from __future__ import annotations

import io
import json
import math
import time

import numpy as np
import pytest

from app.testing import Server, broken_checkpoint, tiny_checkpoint


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    ck = root / "checkpoints"
    tiny_checkpoint(ck)
    broken_checkpoint(ck)
    return root / "sessions", ck


@pytest.fixture(scope="module")
def server(dirs):
    s = Server(*dirs)
    yield s
    s.stop()


def _create(server, **kw):
    r = server.api.post("/api/sessions", json={"task": "rope", "seed": 0, "goal_preset": "U", **kw})
    assert r.status_code == 201, r.text
    return r.json()


def test_health_tasks_presets_docs(server):
    h = server.api.get("/api/health").json()
    assert h["status"] == "ok" and h["renderer"] is False
    tasks = {t["name"]: t for t in server.api.get("/api/tasks").json()}
    assert set(tasks) == {"rope", "rope-hang", "granular"}
    assert tasks["rope"]["num_particles"] > 0 and "U" in tasks["rope"]["presets"]
    assert any(c["name"] == "tiny-rope" for c in tasks["rope"]["checkpoints"])
    pr = server.api.get("/api/presets").json()
    assert "hang" in pr["rope-hang"] and "mound" in pr["granular"]
    pts = np.array(server.api.get("/api/presets/rope/circle").json()["points"])
    assert pts.shape == (tasks["rope"]["num_particles"], 3) and (pts[:, 2] > 0).all()
    assert server.api.get("/docs").status_code == 200
    assert "/api/rollouts" in server.api.get("/openapi.json").json()["paths"]


def test_session_batch_rollouts_and_results(server):
    meta = _create(server, name="batch")
    sid = meta["id"]
    assert meta["task"] == "rope" and meta["goal_name"] == "U"
    assert sid in [s["id"] for s in server.api.get("/api/sessions").json()]
    full = server.api.get(f"/api/sessions/{sid}", params={"arrays": True}).json()
    n = len(full["arrays"]["goal"])
    assert np.array(full["arrays"]["scene_points"]).shape == (n, 3)
    body = {"session_id": sid, "goals": [{"session": True}, {"preset": "line"}], "seeds": [0, 1], "max_steps": 4,
            "steering": {"enabled": True, "num_samples": 3, "depth": 1}}
    r = server.api.post("/api/rollouts", json=body)
    assert r.status_code == 202, r.text
    ids = r.json()["job_ids"]
    assert len(ids) == 4
    results = [server.wait_job(j) for j in ids]
    assert all(j["status"] == "done" for j in results), [j["error"] for j in results]
    assert sorted((j["goal_name"], j["seed"]) for j in results) == [("U", 0), ("U", 1), ("line", 0), ("line", 1)]
    for j in results:
        assert j["progress"] == 1.0 and j["step"] == 4
        assert math.isfinite(j["metrics"]["chamfer"]) and math.isfinite(j["metrics"]["final_distance"])
        ro = server.api.get(j["rollout"]).json()
        assert ro["steps"] == 4 and ro["summary"]["steps"] == 4
        assert ro["arrays_shapes"]["scene_points"] == [5, n, 3]
        assert ro["arrays_shapes"]["imagined_scene"][:2] == [ro["summary"]["num_predictions"], 3]
        npz = server.api.get(ro["download"]["npz"])
        assert npz.status_code == 200
        with np.load(io.BytesIO(npz.content), allow_pickle=False) as z:
            assert z["scene_points"].shape == (5, n, 3) and "steer_chosen" in z.files
    # different seeds start from different states; different goals give different distances
    d = {(j["goal_name"], j["seed"]): j["metrics"]["initial_distance"] for j in results}
    assert d[("U", 0)] != d[("U", 1)] and d[("U", 0)] != d[("line", 0)]
    assert len(server.api.get(f"/api/sessions/{sid}").json()["rollouts"]) == 4


def test_bad_inputs_are_4xx_with_messages_and_write_nothing(server):
    sid = _create(server, name="bad")["id"]
    n = len(server.api.get(f"/api/sessions/{sid}/goal").json()["points"])
    goal_before = server.api.get(f"/api/sessions/{sid}/goal").json()["points"]
    sessions_before = {s["id"] for s in server.api.get("/api/sessions").json()}
    ok = [[0.5, 0.0, 0.01]] * n

    def put(points, raw=None):
        if raw is not None:
            return server.api.put(f"/api/sessions/{sid}/goal", content=raw, headers={"content-type": "application/json"})
        return server.api.put(f"/api/sessions/{sid}/goal", json={"points": points})

    cases = {
        "wrong shape": (put([[0.5, 0.0]] * n), "3"),
        "nan": (put(None, raw='{"points": [[NaN, 0.0, 0.01]' + ", [0.5, 0.0, 0.01]" * (n - 1) + "]}"), "NaN or inf"),
        "inf": (put(None, raw='{"points": [[Infinity, 0.0, 0.01]' + ", [0.5, 0.0, 0.01]" * (n - 1) + "]}"), "NaN or inf"),
        "empty": (put([]), "empty"),
        "too many": (put(None, raw=json.dumps({"points": [[0.5, 0.0, 0.01]] * 200_001})), "too many"),
        "wrong count": (put(ok[:-1]), f"expected {n} points"),
        "outside workspace": (put([[2.0, 0.0, 0.01]] + ok[1:]), "outside the workspace"),
        "below table": (put([[0.5, 0.0, -0.5]] + ok[1:]), "outside the workspace"),
    }
    for name, (r, msg) in cases.items():
        assert 400 <= r.status_code < 500, (name, r.status_code, r.text)
        assert msg in r.json()["detail"], (name, r.json()["detail"])
    assert server.api.get(f"/api/sessions/{sid}/goal").json()["points"] == goal_before  # nothing half-written

    bad_posts = [
        ("/api/sessions", {"task": "cloth"}, "task"),
        ("/api/sessions", {"task": "rope", "goal_preset": "triangle"}, "unknown preset"),
        ("/api/sessions", {"task": "rope", "goal": [[0.5, 0, 0.01]] * (n + 1)}, f"expected {n} points"),
        ("/api/sessions", {"task": "rope", "seed": -1}, "seed"),
        ("/api/sessions", {"task": "rope", "unexpected": 1}, "unexpected"),
        ("/api/rollouts", {"session_id": sid, "seeds": []}, "seeds"),
        ("/api/rollouts", {"session_id": sid, "max_steps": 0}, "max_steps"),
        ("/api/rollouts", {"session_id": sid, "steering": {"num_samples": 0}}, "num_samples"),
        ("/api/rollouts", {"session_id": sid, "goals": [{"preset": "nope"}]}, "unknown preset"),
        ("/api/rollouts", {"session_id": sid, "goals": [{"preset": "U", "points": ok}]}, "exactly one"),
        ("/api/rollouts", {"session_id": sid, "goals": [{"points": [[0.5, 0, 9.0]] * n}]}, "outside the workspace"),
        ("/api/rollouts", {"session_id": sid, "checkpoint": "../etc"}, "checkpoint"),
        ("/api/rollouts", {"session_id": sid, "checkpoint": "missing"}, "not found"),
        ("/api/rollouts", {"session_id": "../../etc"}, "invalid session id"),
        ("/api/rollouts", {"session_id": "nosuchsession"}, "not found"),
        ("/api/screenshots", {"session_id": sid, "width": 10}, "width"),
    ]
    for path, body, msg in bad_posts:
        r = server.api.post(path, json=body)
        assert 400 <= r.status_code < 500, (path, body, r.status_code, r.text)
        assert msg in r.text, (path, body, r.text)
    assert {s["id"] for s in server.api.get("/api/sessions").json()} == sessions_before
    assert len(server.api.get(f"/api/sessions/{sid}").json()["rollouts"]) == 0
    for bad in ("..%2F..%2Fetc", "UPPER", "a%20b"):
        assert 400 <= server.api.get(f"/api/sessions/{bad}").status_code < 500
    assert server.api.get("/api/jobs/nojob").status_code == 404
    # uploads: .npy and .ply accepted when valid, refused with a message otherwise
    buf = io.BytesIO()
    np.save(buf, np.array(ok, np.float32) + [0.0, 0.05, 0.0])
    r = server.api.post(f"/api/sessions/{sid}/goal/upload", files={"file": ("g.npy", buf.getvalue())})
    assert r.status_code == 200, r.text
    assert np.allclose(server.api.get(f"/api/sessions/{sid}/goal").json()["points"][0], [0.5, 0.05, 0.01])
    for fname, data, msg in [("g.txt", b"1 2 3", "unsupported"), ("g.npy", b"garbage", "npy"),
                             ("g.ply", b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n2\n", "x, y, z")]:
        r = server.api.post(f"/api/sessions/{sid}/goal/upload", files={"file": (fname, data)})
        assert r.status_code == 422 and msg in r.json()["detail"], (fname, r.text)
    ply = server.api.get(f"/api/sessions/{sid}/goal", params={"format": "ply"})
    assert ply.status_code == 200 and ply.text.startswith("ply") and f"element vertex {n}" in ply.text
    # no renderer in this server: screenshots answer 503 with a message
    r = server.api.post("/api/screenshots", json={"session_id": sid})
    assert r.status_code == 503 and "renderer" in r.json()["detail"]


def test_failing_rollout_leaves_server_healthy(server):
    sid = _create(server, name="fail")["id"]
    r = server.api.post("/api/rollouts", json={"session_id": sid, "checkpoint": "broken", "max_steps": 2})
    assert r.status_code == 202, r.text
    j = server.wait_job(r.json()["job_ids"][0])
    assert j["status"] == "failed" and j["error"] and j["rollout_id"] is None
    assert server.api.get("/api/health").json()["status"] == "ok"
    assert server.api.get("/api/health").json()["jobs"]["failed"] >= 1
    # the pool still works after the failure; cancelling a queued job works too
    r = server.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 2, "seeds": [0, 1, 2]})
    ids = r.json()["job_ids"]
    c = server.api.post(f"/api/jobs/{ids[-1]}/cancel").json()
    assert c["status"] in ("cancelled", "running", "done")
    final = [server.wait_job(i)["status"] for i in ids]
    assert final[0] == final[1] == "done" and final[2] in ("cancelled", "done")
    assert len(server.api.get(f"/api/sessions/{sid}").json()["rollouts"]) == final.count("done")


def test_cancel_running_rollout(server):
    sid = _create(server, name="cancel")["id"]
    jid = server.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 500}).json()["job_ids"][0]
    t0 = time.time()
    while server.api.get(f"/api/jobs/{jid}").json()["step"] < 2:
        assert time.time() - t0 < 60
    c = server.api.post(f"/api/jobs/{jid}/cancel")
    assert c.status_code == 200
    j = server.wait_job(jid)
    assert j["status"] == "cancelled" and 2 <= j["step"] < 500 and j["rollout_id"] is None
    assert server.api.get(f"/api/sessions/{sid}").json()["rollouts"] == []  # nothing half-written


def test_sessions_survive_restart(dirs, server):
    sid = _create(server, name="persist", notes="keep me")["id"]
    goal = server.api.get(f"/api/sessions/{sid}/goal").json()["points"]
    r = server.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 2})
    rid = server.wait_job(r.json()["job_ids"][0])["rollout_id"]
    server.stop()
    s2 = Server(*dirs)
    try:
        m = s2.api.get(f"/api/sessions/{sid}").json()
        assert m["name"] == "persist" and m["notes"] == "keep me" and [x["id"] for x in m["rollouts"]] == [rid]
        assert s2.api.get(f"/api/sessions/{sid}/goal").json()["points"] == goal
        assert s2.api.get(f"/api/sessions/{sid}/rollouts/{rid}").json()["steps"] == 2
        assert s2.api.delete(f"/api/sessions/{sid}").status_code == 204
        assert s2.api.get(f"/api/sessions/{sid}").status_code == 404
    finally:
        s2.stop()
