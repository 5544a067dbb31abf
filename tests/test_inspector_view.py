"""Pure parts of the inspector's camera (issue 26, item 2), no browser: the default view that keeps the arm off
the rope / sand, the near-plane cut applied to a scene for captures (mesh slicing, point culling), the PNG
export's size."""

from __future__ import annotations

import numpy as np
import pytest

from app.scene import (VIEW_AZIMUTHS_DEG, VIEW_ELEVATIONS_DEG, _frame_from,
                       arm_surface_points, clip_mesh, default_view, look_at_wxyz, view_obstruction)
from app.testing import ROOT


def _demo_state(name):
    import json

    d = ROOT / "sessions" / name
    if not (d / "session.json").exists():
        pytest.skip(f"no shipped {name} session")
    meta = json.loads((d / "session.json").read_text())
    st = np.load(d / "state.npz")
    goal = np.load(d / "goal.npz")
    g = goal[goal.files[0]]
    return meta, st, g


@pytest.mark.parametrize("name", ["demo-rope", "demo-rope-hang", "demo-granular", "demo-rope-play"])
def test_default_view_frames_the_scene_with_the_arm_out_of_the_way(name):
    from app.service import camera_default

    meta, st, goal = _demo_state(name)
    pts = np.concatenate([st["scene_points"], goal]).astype(np.float64)
    arm = arm_surface_points(meta["robot"]["kind"], st["joints"])
    v = default_view(pts, arm)
    assert v["hidden"] <= 0.02 and v["covered"] <= 0.1
    p, c = np.asarray(v["position"]), np.asarray(v["look_at"])
    fwd = (c - p) / np.linalg.norm(c - p)
    ang = np.degrees(np.arccos(((pts - p) / np.linalg.norm(pts - p, axis=1, keepdims=True)) @ fwd))
    assert ang.max() < 25.0 and ang.max() > 8.0  # every point in view, and the view not a far-away speck
    assert p[0] > c[0]  # from the side facing the robot base: the arm reaches away from the camera
    stock = view_obstruction(camera_default(meta["task"]), pts, arm)
    assert v["covered"] < stock[1]  # the arm covers less of the picture than from the old stock camera


def test_view_obstruction_sees_an_occluder_in_front_and_not_one_behind():
    pts = np.stack(np.meshgrid(np.linspace(0.4, 0.6, 10), np.linspace(-0.1, 0.1, 10), [0.0]), -1).reshape(-1, 3)
    cam = {"position": [0.5, 0.0, 1.0], "look_at": [0.5, 0.0, 0.0]}
    slab = np.stack(np.meshgrid(np.linspace(0.35, 0.65, 60), np.linspace(-0.15, 0.15, 60), [0.4]), -1).reshape(-1, 3)
    hid, cov = view_obstruction(cam, pts, slab)
    assert hid == 1.0 and cov > 0.1
    hid, _ = view_obstruction(cam, pts, slab - [0, 0, 0.8])  # under the table: behind every point
    assert hid == 0.0
    assert view_obstruction({"position": [3.0, 0, 0.5], "look_at": [4.0, 0, 0.5]}, pts, slab)[0] == 1.0  # out of view
    # default_view moves off a direction an occluder blocks: a blob halfway along its first choice's line of sight
    e, az = np.radians(VIEW_ELEVATIONS_DEG[0]), np.radians(VIEW_AZIMUTHS_DEG[0])
    first = _frame_from(np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]), pts, 50.0, 1.4)
    rng = np.random.default_rng(0)
    ball = rng.normal(size=(3000, 3))
    ball = 0.06 * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    blob = ball + 0.5 * (np.asarray(first["position"]) + np.asarray(first["look_at"]))
    assert view_obstruction(first, pts, blob)[0] > 0.2
    v = default_view(pts, blob)
    assert v["hidden"] <= 0.02 and not np.allclose(v["position"], first["position"])
    assert np.allclose(default_view(pts, blob - [0, 0, 2.0])["position"], first["position"])  # nothing in the way


def test_clip_mesh_keeps_the_far_side_of_the_plane():
    import trimesh

    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    v, f = clip_mesh(m.vertices, m.faces, origin=(0, 0, 0.2), normal=(0, 0, -1))  # keep z <= 0.2
    assert v[:, 2].max() == pytest.approx(0.2, abs=1e-6) and v[:, 2].min() == pytest.approx(-0.5)
    assert len(f) > 0
    assert clip_mesh(m.vertices, m.faces, origin=(0, 0, -0.6), normal=(0, 0, -1)) is None  # wholly cut away
    v2, f2 = clip_mesh(m.vertices, m.faces, origin=(0, 0, 0.6), normal=(0, 0, -1))
    assert len(v2) == len(m.vertices) and len(f2) == len(m.faces)


@pytest.fixture(scope="module")
def scene():
    import viser

    from app.testing import free_port

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield server.scene
    server.stop()


def test_near_clipped_cuts_points_and_meshes_for_a_capture_and_restores_them(scene):
    import viser

    from app.scene import SceneView

    meta, st, goal = _demo_state("demo-rope-hang")
    v = SceneView(scene, root="/clip")
    v.setup("rope-hang", meta["obstacles"], np.array([[0.3, -0.3, 0], [0.7, 0.3, 0.4]]), 0.005)
    v.show_robot("gripper", st["joints"], st["robot_points"])
    v.show_particles(st["scene_points"])
    v.show_goal(goal)  # the rope-hang goal reaches up to the peg (z ~ 0.17)
    pos, look = np.array([0.55, 0.0, 1.0]), np.array([0.55, 0.0, 0.0])
    wxyz = look_at_wxyz(pos, look)
    near = 0.9  # the plane at z = 0.1: the arm and the top of the goal and the peg are cut
    before = v.visible_nodes()
    with v.near_clipped(pos, wxyz, near):
        vis = v.visible_nodes()
        assert not vis["goal"] and vis["particles"]  # the rope (z = 5 mm) is wholly beyond the plane
        assert not any(vis[f"robot/{k}"] for k in v._link_frames)  # every link reaches above z = 0.1 or is cut
        temps = list(v.clip_nodes)
        gp = [np.asarray(h.points, np.float32) for h in temps if isinstance(h, viser.PointCloudHandle)]
        assert len(gp) == 1 and 0 < len(gp[0]) < len(goal) and gp[0][:, 2].max() <= 0.1 + 1e-3
        assert len(gp[0]) == int((goal[:, 2] <= 0.1).sum())
        meshes = [h for h in temps if isinstance(h, viser.MeshHandle)]
        assert meshes and all(np.asarray(h.vertices)[:, 2].max() <= 0.1 + 1e-4 for h in meshes)
    assert v.visible_nodes() == before and not v.clip_nodes
    assert temps and all(h._impl.removed for h in temps)  # the clipped copies are gone from the scene
    with v.near_clipped(pos, wxyz, 0.01):  # viser's own near plane: nothing to do
        assert v.visible_nodes() == before and not v.clip_nodes



def test_export_size_keeps_the_view_aspect():
    from app.ui import export_size

    assert export_size(1000, 500) == (1280, 640)
    assert export_size(600, 900) == (853, 1280)
    assert export_size(0, 0) == (1280, 720) and export_size(None, 3) == (1280, 720)
