"""Unit tests: goal presets, goal editing (transform, sculpt, pick, undo/redo, files) and the session store."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from app import goal_edit as ge
from app.store import SessionStore, StoreError, check_id
from defwam.tasks import get_task, presets

BOX = presets.workspace()
SAND_BOX = np.array([[0.38, -0.12, 0.0], [0.62, 0.12, 0.4]])
PEG = {"name": "peg", "type": "cylinder", "position": [0.5, 0.05, 0.15], "quat_wxyz": [0.7071, 0, 0.7071, 0],
       "radius": 0.008, "half_length": 0.05, "axis": [1.0, 0.0, 0.0]}


def test_hang_preset_drapes_rope_over_the_peg():
    n, r = 80, 0.005
    p = get_task("rope-hang").make_preset("hang", n, obstacles=[PEG], rope_length=0.5, bead_radius=r)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert seg.sum() == pytest.approx(0.5, rel=0.02)
    top = p[np.argmax(p[:, 2])]
    assert top[2] == pytest.approx(0.15 + 0.008 + r, abs=2e-3)  # resting on the peg's top
    # no bead inside the peg (distance to its axis line >= peg radius)
    d_axis = np.linalg.norm((p - PEG["position"])[:, 1:], axis=1)
    assert d_axis.min() >= 0.008 - 1e-4
    assert p[0, 2] == pytest.approx(r) and p[-1, 2] == pytest.approx(r)  # both ends on the table
    assert np.sign(p[0, 1] - 0.05) != np.sign(p[-1, 1] - 0.05)  # one end on each side of the peg
    with pytest.raises(ValueError, match="peg"):
        get_task("rope-hang").make_preset("hang", n, obstacles=[])


@pytest.mark.parametrize("task,n", [("rope", 80), ("rope-hang", 37), ("granular", 3000)])
def test_every_preset_has_exact_count_above_table_inside_workspace(task, n):
    kw = {"box": SAND_BOX, "size": 0.22, "center": (0.5, 0.0)} if task == "granular" else {"rope_length": 0.5, "bead_radius": 0.005}
    box = SAND_BOX if task == "granular" else BOX
    names = get_task(task).preset_names()
    assert {"line", "letter-S"} <= set(names)
    assert ({"U", "S", "circle"} if task != "granular" else {"mound", "ring"}) <= set(names)
    for name in names:
        p = get_task(task).make_preset(name, n, obstacles=[PEG] if name == "hang" else None, **kw)
        assert p.shape == (n, 3) and p.dtype == np.float32, name
        assert np.isfinite(p).all(), name
        assert (p[:, 2] > 0).all(), name
        assert (p >= box[0] - 1e-6).all() and (p <= box[1] + 1e-6).all(), name
        assert np.ptp(p[:, 0]) + np.ptp(p[:, 1]) > 0.05, f"{name} collapsed"


def test_rope_presets_keep_rope_length_and_shape():
    n, L = 80, 0.5
    line = presets.rope_preset("line", n, rope_length=L, bead_radius=0.005)
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    assert seg.sum() == pytest.approx(L, rel=1e-3)
    assert np.allclose(seg, seg.mean(), rtol=1e-3)  # equal spacing by arc length
    circ = presets.rope_preset("circle", n, rope_length=L)
    r = np.linalg.norm(circ[:, :2] - circ[:, :2].mean(0), axis=1)
    assert np.allclose(r, L / (2 * np.pi), rtol=0.01)
    u = presets.rope_preset("U", n, rope_length=L)
    # both ends of the U are at the top (max y), the middle at the bottom
    assert u[0, 1] > u[n // 2, 1] + 0.05 and u[-1, 1] > u[n // 2, 1] + 0.05
    with pytest.raises(ValueError, match="unknown preset"):
        get_task("rope").make_preset("triangle", n)


def test_sand_preset_volume_profile_and_determinism():
    a = presets.sand_preset("mound", 2000, box=SAND_BOX, size=0.2, seed=3)
    b = presets.sand_preset("mound", 2000, box=SAND_BOX, size=0.2, seed=3)
    assert np.array_equal(a, b)
    c = get_task("granular").make_preset("ring", 2000, box=SAND_BOX, size=0.2)
    ctr = np.array([0.5, 0.0])
    # a mound is densest (and tallest) near the centre, a ring has a hole there
    ra = np.linalg.norm(a[:, :2] - ctr, axis=1)
    rc = np.linalg.norm(c[:, :2] - ctr, axis=1)
    assert (ra < 0.03).sum() > 50 and (rc < 0.03).sum() == 0
    assert a[ra < 0.03, 2].max() > a[ra > 0.07, 2].max()


def test_validate_points_rejects_bad_clouds_with_messages():
    good = np.tile([[0.5, 0.0, 0.01]], (10, 1))
    assert ge.validate_points(good, expected_n=10, box=BOX).shape == (10, 3)
    cases = [
        (np.zeros((10, 2)), "shape"),
        (np.zeros((0, 3)), "empty"),
        (np.tile([[0.5, 0, 0.01]], (11, 1)), "expected 10"),
        (np.where(np.arange(30).reshape(10, 3) == 4, np.nan, good), "NaN"),
        (np.where(np.arange(30).reshape(10, 3) == 4, np.inf, good), "inf"),
        (good + [5.0, 0, 0], "outside the workspace"),
        ([["a", "b", "c"]], "numbers"),
    ]
    for pts, msg in cases:
        with pytest.raises(ge.GoalError, match=msg):
            ge.validate_points(pts, expected_n=10, box=BOX)
    with pytest.raises(ge.GoalError, match="too many"):
        ge.validate_points(np.zeros((101, 3)), max_points=100)


def test_transform_translate_rotate_scale():
    p = presets.rope_preset("line", 40, rope_length=0.4)
    c = p.mean(0)
    t = ge.transform(p, translation=(0.05, -0.02, 0.0))
    assert np.allclose(t - p, [0.05, -0.02, 0.0], atol=1e-6)
    r = ge.transform(p, yaw=np.pi / 2)
    assert np.allclose(r.mean(0), c, atol=1e-6)
    # a line along y turned 90 deg about z lies along x, same length
    assert np.ptp(r[:, 0]) == pytest.approx(np.ptp(p[:, 1]), rel=1e-5) and np.ptp(r[:, 1]) < 1e-5
    s = ge.transform(p, scale=0.5)
    assert np.ptp(s[:, 1]) == pytest.approx(0.5 * np.ptp(p[:, 1]), rel=1e-5)
    assert np.allclose(s[:, 2], p[:, 2])  # stays on the table
    with pytest.raises(ge.GoalError):
        ge.transform(p, scale=0.0)


def test_sculpt_falloff_is_smooth_and_local():
    p = np.stack([np.linspace(0.3, 0.7, 81), np.zeros(81), np.full(81, 0.01)], axis=1)
    out = ge.sculpt(p, center=p[40], displacement=(0, 0.05, 0), radius=0.05)
    dy = out[:, 1] - p[:, 1]
    assert dy[40] == pytest.approx(0.05, rel=1e-5)
    d = np.abs(p[:, 0] - p[40, 0])
    assert np.all(dy[d >= 0.05] == 0)  # nothing beyond the brush moves
    inside = d < 0.0499
    # monotone decreasing with distance, strictly between 0 and full inside
    order = np.argsort(d[inside])
    assert np.all(np.diff(dy[inside][order]) <= 1e-9)
    assert np.all(dy[inside & (d > 0)] < 0.05) and np.all(dy[inside] > 0)
    assert np.allclose(out[:, [0, 2]], p[:, [0, 2]])
    assert ge.falloff(np.array([0.0, 0.05, 0.1]), 0.05).tolist() == [1.0, 0.0, 0.0]


def test_pick_on_ray_and_plane():
    p = np.array([[0.5, 0.0, 0.0], [0.5, 0.1, 0.0], [0.5, 0.0, 0.2]])
    # ray straight down through x=0.5,y=0.1 hits point 1
    assert ge.pick_on_ray(p, (0.5, 0.1, 1.0), (0, 0, -1)) == 1
    # ray through x=0.5,y=0: two points on it, the nearer to the origin (z=0.2) wins
    assert ge.pick_on_ray(p, (0.5, 0.0, 1.0), (0, 0, -2)) == 2
    assert ge.pick_on_ray(p, (0.9, 0.9, 1.0), (0, 0, -1)) is None
    assert ge.pick_on_ray(p, (0.5, 0.1, 1.0), (0, 0, 1)) is None  # pointing away
    hit = ge.ray_plane_z((0.5, 0.0, 1.0), (0.1, 0.0, -1.0), 0.0)
    assert np.allclose(hit, [0.6, 0.0, 0.0])


def test_history_undo_redo_and_branching():
    h = ge.GoalHistory(np.zeros((3, 3)), limit=4)
    assert not h.can_undo and not h.can_redo
    for i in range(1, 4):
        h.push(np.full((3, 3), i), f"e{i}")
    assert h.current[0, 0] == 3 and h.label == "e3"
    assert h.undo()[0, 0] == 2 and h.undo()[0, 0] == 1
    assert h.redo()[0, 0] == 2
    h.push(np.full((3, 3), 9))  # drops the redo branch
    assert not h.can_redo and h.undo()[0, 0] == 2
    for i in range(10):
        h.push(np.full((3, 3), 10 + i))
    for _ in range(10):
        h.undo()
    assert h.current[0, 0] == 16  # only `limit` states kept
    cur = h.current
    cur[:] = -1
    assert h.current[0, 0] == 16  # returned arrays are copies


def test_points_files_roundtrip_and_errors():
    p = np.random.default_rng(0).random((20, 3)).astype(np.float32)
    assert np.allclose(ge.load_points_file("g.npy", ge.to_npy(p)), p)
    assert np.allclose(ge.load_points_file("g.PLY", ge.to_ply(p)), p, atol=1e-6)
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 20\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nend_header\n"
    rec = np.zeros(20, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    rec["x"], rec["y"], rec["z"] = p.T
    assert np.allclose(ge.load_points_file("b.ply", head + rec.tobytes()), p)
    with pytest.raises(ge.GoalError, match="unsupported"):
        ge.load_points_file("g.txt", b"1 2 3")
    with pytest.raises(ge.GoalError, match="PLY"):
        ge.load_points_file("g.ply", b"not a ply")
    obj = np.array([{"a": 1}], dtype=object)
    import io

    buf = io.BytesIO()
    np.save(buf, obj, allow_pickle=True)
    with pytest.raises(ge.GoalError):  # pickles are never loaded
        ge.load_points_file("evil.npy", buf.getvalue())


def test_store_ids_atomic_create_and_roundtrip(tmp_path):
    st = SessionStore(tmp_path / "sessions")
    for bad in ["../x", "a/b", "", ".hidden", "A" * 3 + "/", "x" * 65, "..", "a b"]:
        with pytest.raises(StoreError):
            check_id(bad)
        with pytest.raises(StoreError):
            st.session_dir(bad)
    goal = np.ones((5, 3), np.float32)
    sid = st.create({"task": "rope"}, {"scene_points": np.zeros((5, 3))}, goal)
    assert st.exists(sid) and st.meta(sid)["task"] == "rope"
    assert np.array_equal(st.goal(sid), goal)
    assert [m["id"] for m in st.list()] == [sid]
    with pytest.raises(StoreError, match="exists"):
        st.create({"task": "rope"}, {}, goal, sid=sid)
    # a failed create leaves nothing behind
    with pytest.raises(TypeError):
        st.create({"task": object()}, {"scene_points": np.zeros((5, 3))}, goal, sid="broken")
    assert not st.exists("broken") and [p.name for p in (tmp_path / "sessions").iterdir()] == [sid]
    with pytest.raises(RuntimeError):  # a rollout whose writing fails leaves nothing listed or on disk
        st.save_rollout(sid, "r0", lambda d: (_ for _ in ()).throw(RuntimeError("disk full")), {"steps": 1})
    assert st.meta(sid)["rollouts"] == [] and not (tmp_path / "sessions" / sid / "rollouts" / "r0").exists()
    st.save_rollout(sid, "r1", lambda d: (d / "record.json").write_text('{"steps": 2}'), {"steps": 2, "metrics": {"chamfer": 0.1}})
    m = st.meta(sid)
    assert m["rollouts"][0]["id"] == "r1" and m["rollouts"][0]["metrics"]["chamfer"] == 0.1
    assert json.loads(st.rollout_files(sid, "r1")[1].read_text())["steps"] == 2
    assert [p.name for p in (tmp_path / "sessions" / sid / "rollouts").iterdir()] == ["r1"]
    assert not [f for f in os.listdir(tmp_path / "sessions" / sid) if f.endswith(".tmp")]
    st.delete(sid)
    assert not st.exists(sid) and st.list() == []
