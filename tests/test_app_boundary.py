"""Issue 15, the app boundary and a checkpoint's typed identity: the one Steering schema (1:1 with
``SteeringConfig``), checkpoints of any method through ``defwam.policy.from_checkpoint`` (baselines in the
picker), a checkpoint of another task refused by every face (CLI: message + exit 2; REST: 422 with the reason),
the policy's own preview of imagined futures, the sketch-to-goal route over HTTP, and ``defwam serve`` living in
``app/``. Real FastAPI app (TestClient) over a real Service, real simulator resets, tiny random-init checkpoints."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from app.testing import ROOT, tiny_baseline_checkpoint, tiny_checkpoint
from test_api_hardening import _wait

torch.set_num_threads(1)
BASE = "http://127.0.0.1"


@pytest.fixture(scope="module")
def svc(tmp_path_factory, request):
    """A Service over a DefWAM rope checkpoint (drives rope-hang too), a granular one, a GC-DP3 baseline (the
    newest) and a directory whose config.json cannot be read."""
    from app.service import Service

    root = tmp_path_factory.mktemp("boundary")
    ck = root / "ck"
    tiny_checkpoint(ck)
    tiny_checkpoint(ck, name="tiny-granular", task="granular")
    tiny_baseline_checkpoint(ck, name="tiny-dp3", task="rope")
    (ck / "unreadable").mkdir()
    (ck / "unreadable" / "config.json").write_text("{not json")
    (ck / "unreadable" / "model.safetensors").write_bytes(b"\0" * 8)
    service = Service(root / "sessions", ck)
    request.addfinalizer(lambda: service.shutdown(timeout=5))
    return service


@pytest.fixture(scope="module")
def client(svc):
    from app.api import create_app

    c = TestClient(create_app(svc), base_url=BASE)
    with c:
        yield c


# ---------------------------------------------------------------------------------------------- steering
def test_steering_schema_maps_one_to_one_onto_steering_config():
    from app.schemas import Steering
    from defwam.policy.steering import SteeringConfig

    cfg_fields = {f.name: f.default for f in dataclasses.fields(SteeringConfig)}
    schema = Steering().model_dump()
    assert set(schema) - {"enabled"} == set(cfg_fields) - {"seed"}           # same names, nothing renamed
    assert all(schema[k] == cfg_fields[k] for k in schema if k != "enabled")  # same defaults
    st = Steering.parse({"enabled": True, "num_samples": 3, "depth": 1})      # the old REST name is accepted
    assert st.samples == 3 and "num_samples" not in st.model_dump()
    assert SteeringConfig(**st.config_kwargs(), seed=4) == SteeringConfig(samples=3, depth=1, seed=4)
    for bad, word in (({"samples": 0}, "samples"), ({"check_robot": False, "check_scene": False}, "check"),
                      ({"sigma": True}, "sigma"), ({"unknown": 1}, "unknown")):
        with pytest.raises(ValueError, match=word):
            Steering.parse(bad)


# ---------------------------------------------------------------------------------------------- checkpoints
def test_checkpoint_info_and_find_checkpoints(svc):
    from defwam.policy.factory import CheckpointInfo, TaskMismatch, find_checkpoints

    ck = svc.checkpoint_dir
    rope = CheckpointInfo.load(ck / "tiny-rope")
    assert rope.method == "defwam" and rope.task == "rope" and rope.tasks == ("rope", "rope-hang")
    assert rope.accepts_task("rope-hang") and not rope.accepts_task("granular") and rope.predicts_scene
    with pytest.raises(TaskMismatch, match="trained on 'rope', not 'granular'"):
        rope.check_task("granular")
    dp3 = CheckpointInfo.load(ck / "tiny-dp3" / "model.safetensors")
    assert dp3.method == "gc-dp3" and dp3.label == "GC-DP3" and not dp3.predicts_scene and dp3.task == "rope"
    assert CheckpointInfo.from_config({"model_config": {}}, "x").accepts_task("granular")  # names no task: unchecked
    # the shipped checkpoints keep their task in the dataset's meta
    shipped = ROOT / "static" / "checkpoints"
    if (shipped / "granular" / "config.json").exists():
        g = CheckpointInfo.load(shipped / "granular")
        assert g.task == "granular" and g.num_scene_points == 1024 and g.preset == "tiny"
    names = [i.path.name for i in find_checkpoints(ck, "rope-hang")]
    assert set(names) == {"tiny-rope", "tiny-dp3"}                      # no granular, no unreadable config
    assert [i.path.name for i in find_checkpoints(ck, "granular")] == ["tiny-granular"]
    assert "unreadable" not in [i.path.name for i in find_checkpoints(ck)]


def test_baselines_in_the_picker_and_run_through_the_factory(client):
    cks = client.get("/api/checkpoints", params={"task": "rope"}).json()
    assert [c["name"] for c in cks] == ["tiny-rope", "tiny-dp3"]          # DefWAM first: the default steers
    dp3 = cks[1]
    assert dp3["method"] == "gc-dp3" and dp3["label"] == "GC-DP3" and dp3["predicts_scene"] is False
    sid = client.post("/api/sessions", json={"task": "rope", "seed": 1}).json()["id"]
    r = client.post("/api/rollouts", json={"session_id": sid, "checkpoint": "tiny-dp3", "max_steps": 2,
                                           "steering": {"enabled": True, "samples": 2}})
    assert r.status_code == 422 and "GC-DP3" in r.json()["detail"] and "steering" in r.json()["detail"], r.text
    r = client.post("/api/rollouts", json={"session_id": sid, "checkpoint": "tiny-dp3", "max_steps": 2})
    assert r.status_code == 202, r.text
    j = _wait(client, r.json()["job_ids"][0], timeout=120.0)
    assert j["status"] == "done", j["error"]
    rec = client.get(f"/api/sessions/{sid}/rollouts/{j['rollout_id']}").json()
    assert rec["checkpoint"] == "tiny-dp3" and rec["config"]["policy"]["execute_steps"] == 8  # DiffusionPolicy's
    # steering with the old field name still works, and records say `samples`
    r = client.post("/api/rollouts", json={"session_id": sid, "max_steps": 2,
                                           "steering": {"enabled": True, "num_samples": 2, "depth": 1}})
    j = _wait(client, r.json()["job_ids"][0], timeout=120.0)
    assert j["status"] == "done" and j["steering"]["samples"] == 2 and j["checkpoint"] == "tiny-rope", j
    assert client.get("/api/jobs", params={"session_id": sid, "limit": 1}).json()[0]["id"] == j["id"]
    assert client.get(f"/api/sessions/{sid}").json()["rollouts"][-1]["steering"]["samples"] == 2


def test_checkpoint_of_another_task_is_a_422_with_the_reason(client):
    sid = client.post("/api/sessions", json={"task": "granular", "seed": 0}).json()["id"]
    for name in ("tiny-rope", "tiny-dp3"):
        r = client.post("/api/rollouts", json={"session_id": sid, "checkpoint": name, "max_steps": 1})
        assert r.status_code == 422, r.text
        assert "trained for task 'rope'" in r.json()["detail"] and "'granular'" in r.json()["detail"]
    r = client.post("/api/rollouts", json={"session_id": sid, "checkpoint": "unreadable", "max_steps": 1})
    assert r.status_code == 422 and "config.json" in r.json()["detail"]


def test_preview_is_the_policys_own_call(svc):
    """Service.imagine == DefWAMPolicy.preview after reset (same subsampling, history, offsets) == a steered
    policy's first plan's imagined futures."""
    from app.schemas import Steering
    from defwam.policy.factory import from_checkpoint
    from defwam.policy.steering import SteeringConfig
    from defwam.tasks import make_env

    env = make_env("rope")
    obs = env.reset(5)
    goal = make_env("rope").reset(6).scene_points[0]
    state = {"scene_points": obs.scene_points[0], "robot_points": obs.robot_points[0],
             "obstacle_points": obs.obstacle_points[0], "joints": obs.joints[0]}
    got = svc.imagine("rope", state, goal, Steering(samples=3, depth=2, sigma=0.02), checkpoint="tiny-rope")
    pol = from_checkpoint(svc.checkpoint_dir / "tiny-rope").policy(
        svc.backend.robot("gripper"), {"steer": True, "seed": 0, "steering": SteeringConfig(samples=3, depth=2, sigma=0.02).to_dict()})
    pol.reset(obs, goal)
    want = pol.preview(obs)[0]
    _, info = pol.act(obs)
    assert got["imagined_scene"].shape == (3, 2, 4, 80, 3)
    for k in ("imagined_scene", "imagined_robot", "deltas", "scene_index"):
        assert np.allclose(got[k], want[k], atol=1e-6), k
        if k != "scene_index":
            assert np.allclose(want[k], info["steering"][k], atol=1e-6), k
    assert got["chosen"] == want["chosen"] == info["steering"]["chosen"]
    with pytest.raises(Exception, match="predicts no scene"):
        svc.imagine("rope", state, goal, None, checkpoint="tiny-dp3")


# ---------------------------------------------------------------------------------------------- sketch route
def test_sketch_to_goal_over_http(client):
    rope = client.post("/api/sessions", json={"task": "rope", "seed": 2}).json()["id"]
    stroke = [[0.4, -0.15], [0.6, -0.15], [0.6, 0.15]]
    r = client.post(f"/api/sessions/{rope}/goal/sketch", json={"points": stroke})
    assert r.status_code == 200, r.text
    pts = np.asarray(r.json()["points"])
    assert pts.shape == (80, 3) and r.json()["saved"] is False
    assert np.allclose(pts[0, :2], stroke[0], atol=1e-6)                  # the rope starts where the stroke does
    assert client.get(f"/api/sessions/{rope}").json()["goal_name"] != "sketch"  # not saved
    r = client.post(f"/api/sessions/{rope}/goal/sketch", json={"points": stroke, "save": True})
    assert r.status_code == 200 and client.get(f"/api/sessions/{rope}").json()["goal_name"] == "sketch"
    assert np.allclose(client.get(f"/api/sessions/{rope}/goal").json()["points"], r.json()["points"], atol=1e-6)
    sand = client.post("/api/sessions", json={"task": "granular", "seed": 0}).json()["id"]
    square = [[0.45, -0.05], [0.55, -0.05], [0.55, 0.05], [0.45, 0.05]]
    r = client.post(f"/api/sessions/{sand}/goal/sketch", json={"points": square, "height": 0.03})
    assert r.status_code == 200, r.text
    g = np.asarray(r.json()["points"])
    assert g[:, 0].min() >= 0.45 - 1e-6 and g[:, 0].max() <= 0.55 + 1e-6 and g[:, 2].max() > 0.02
    bad = [({"points": [[0.5, 0.0]]}, "points"), ({"points": [[0.5, 0.0], [0.6, 0.0, 0.0]]}, "all be"),
           ({"points": [[0.5, 0.0], [9.0, 0.0]]}, "workspace"), ({"points": stroke, "height": 0}, "height"),
           ({"points": stroke, "extra": 1}, "extra"), ({"points": [[0.5, 0.0], [0.6, "a"]]}, "points")]
    for body, word in bad:
        r = client.post(f"/api/sessions/{rope}/goal/sketch", json=body)
        assert r.status_code == 422 and word in r.json()["detail"], (body, r.text)
    r = client.post(f"/api/sessions/{sand}/goal/sketch", json={"points": stroke[:2]})
    assert r.status_code == 422 and "sketch" in r.json()["detail"]        # a footprint needs 3 corners
    assert client.post("/api/sessions/nosuch/goal/sketch", json={"points": stroke}).status_code == 404
    assert "/api/sessions/{sid}/goal/sketch" in client.get("/openapi.json").json()["paths"]


# ---------------------------------------------------------------------------------------------- CLI
def test_cli_refuses_another_tasks_checkpoint(svc, tmp_path, capsys):
    from defwam.cli import main

    np.save(tmp_path / "goal.npy", np.zeros((80, 3), np.float32) + [0.5, 0.0, 0.005])
    for cmd in (["rollout", "--goal", str(tmp_path / "goal.npy")], ["eval", "--data", str(tmp_path / "nodata")]):
        rc = main([*cmd, "--task", "rope", "--checkpoint", str(svc.checkpoint_dir / "tiny-granular"),
                   "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert rc == 2 and f"defwam {cmd[0]}: error:" in err and "trained on 'granular', not 'rope'" in err, err
        assert not (tmp_path / "out").exists()


def test_serve_lives_in_app_and_defwam_imports_no_app():
    import ast

    for path in (ROOT / "defwam").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                   [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            assert not any(m == "app" or m.startswith("app.") for m in mods), f"{path} imports {mods}"
    from defwam.cli import COMMANDS

    assert COMMANDS["serve"][0] == "app.cli"
    out = subprocess.run([sys.executable, "-m", "defwam.cli", "serve", "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--checkpoint-dir" in out.stdout and "usage: defwam serve" in out.stdout
    out = subprocess.run([sys.executable, "-m", "app.cli", "--port", "0"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "--port must be in 1..65535" in out.stderr
