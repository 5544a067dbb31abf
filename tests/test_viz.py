"""defwam.viz: one palette for recordings (defwam sim --record), the inspector's scene and its screenshots.

A real .viser recording written by `defwam sim --record` is decoded and compared, kind by kind, with what
app.scene.SceneView draws for the same episode on a viser server."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

viser = pytest.importorskip("viser")

from defwam import viz  # noqa: E402


def read_viser(path) -> list[tuple[float, dict]]:
    """(time, message) pairs of a .viser recording (decoded by ``app.testing.read_viser``), binary placeholders
    replaced by flat numpy arrays."""
    from app.testing import read_viser as decode

    rec = decode(open(path, "rb").read())

    def fill(v):
        if isinstance(v, dict) and "__binary_index" in v and "dtype" in v:
            return np.frombuffer(rec["buffers"][v["__binary_index"]], dtype=np.dtype(v["dtype"]))
        if isinstance(v, dict):
            return {k: fill(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fill(x) for x in v]
        return v

    return [(t, fill(msg)) for t, msg in rec["messages"]]


def _first(messages, name: str, type_: str) -> dict:
    hits = [msg for _, msg in messages if msg.get("name") == name and msg["type"] == type_]
    assert hits, f"no {type_} for {name} in the recording"
    return hits[0]


def _rgb_rows(colors, n: int) -> np.ndarray:
    """(n, 3) uint8 from a point cloud's colours (viser stores a uniform colour as one (3,) row)."""
    c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    return np.broadcast_to(c, (n, 3)) if len(c) == 1 else c


@pytest.fixture
def server():
    from app.testing import free_port

    s = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield s
    s.stop()


def test_a_recording_and_the_inspector_draw_the_same_kinds_in_the_same_colours(tmp_path, server):
    from app.scene import SceneView
    from defwam.sim import WORKSPACE
    from defwam.tasks import cli
    from defwam.tasks import make_env

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    out = tmp_path / "hang.viser"
    assert cli.run(p.parse_args(["--task", "rope-hang", "--seed", "0", "--steps", "2", "--record", str(out)])) == 0
    rec = read_viser(out)

    # the same episode start, drawn by the inspector's SceneView (robot as points, as in a recording)
    env = make_env("rope-hang")
    obs = env.reset(0)
    v = SceneView(server.scene, root="/ui", robot_meshes=False)
    v.setup("rope-hang", [o.to_dict() for o in env.obstacles[0]], np.asarray(WORKSPACE).T, env.scene_point_radius)
    v.show_particles(obs.scene_points[0])
    v.show_robot("gripper", None, obs.robot_points[0])
    v.show_obstacle_points(obs.obstacle_points[0], visible=False)

    # particles: the rope in the rope colour, the same point size
    ns, nr = obs.scene_points.shape[1], env.num_robot_points
    pc = _first(rec, "/scene", "PointCloudMessage")["props"]
    ui = v._nodes["particles"]
    assert (_rgb_rows(pc["colors"], ns) == viz.ROPE_RGB).all() and (_rgb_rows(ui.colors, ns) == viz.ROPE_RGB).all()
    assert pc["point_size"] == pytest.approx(ui.point_size)
    # robot points: the robot colour (the recording marks the gripper's fingers)
    pc = _first(rec, "/robot", "PointCloudMessage")["props"]
    fingers = env.robot.finger_mask.numpy()
    assert fingers.any() and (_rgb_rows(pc["colors"], nr)[fingers] == viz.FINGER_RGB).all()
    assert (_rgb_rows(pc["colors"], nr)[~fingers] == _rgb_rows(v._nodes["robot_points"].colors, nr)[~fingers]).all()
    assert (_rgb_rows(v._nodes["robot_points"].colors, nr) == viz.ROBOT_RGB).all()
    assert pc["point_size"] == pytest.approx(v._nodes["robot_points"].point_size)
    # obstacle points
    pc = _first(rec, "/obstacle_points", "PointCloudMessage")["props"]
    no = obs.obstacle_points.shape[1]
    assert (_rgb_rows(pc["colors"], no) == _rgb_rows(v._nodes["obstacle_points"].colors, no)).all()
    assert (_rgb_rows(pc["colors"], no) == viz.OBSTACLE_POINTS_RGB).all()
    # obstacles: the same shapes in the obstacle colour
    names = [msg["name"] for _, msg in rec if msg["type"] in ("BoxMessage", "CylinderMessage")]
    assert len(names) == len(env.obstacles[0]) >= 3
    for i, name in enumerate(names):
        msg = _first(rec, name, "BoxMessage" if env.obstacles[0][i].kind == "box" else "CylinderMessage")
        ui = v._nodes[f"obstacle/{i}"]
        assert tuple(msg["props"]["color"]) == tuple(ui.color) == viz.OBSTACLE_RGB
        assert np.allclose(_first(rec, name, "SetPositionMessage")["position"], ui.position)
    # table and workspace outline
    grid = _first(rec, "/table", "GridMessage")["props"]
    ui = v._nodes["grid"]
    assert (grid["width"], grid["cell_size"], grid["section_size"]) == (ui.width, ui.cell_size, ui.section_size)
    ws = _first(rec, "/workspace", "LineSegmentsMessage")["props"]
    assert (_rgb_rows(ws["colors"], 8) == viz.WORKSPACE_RGB).all()
    assert np.allclose(ws["points"].reshape(-1, 3), np.asarray(v._nodes["workspace"].points).reshape(-1, 3))


def test_the_palette_is_the_inspector_palette(server):
    from app import scene
    from app.scene import SceneView

    assert viz.GOAL_RGB == (230, 30, 200) and viz.COLLIDE_RGB == (235, 30, 30)
    assert dict(scene.LEGEND)["goal"] == viz.PALETTE["goal"]
    assert len(set(viz.PALETTE.values())) == len(viz.PALETTE)  # one colour, one kind
    v = SceneView(server.scene, root="/s", robot_meshes=False)
    v.setup("granular", [], np.array([[0.3, -0.3, 0], [0.7, 0.3, 0.4]]), 0.004)
    v.show_particles(np.zeros((5, 3)))
    assert (_rgb_rows(v._nodes["particles"].colors, 5) == viz.particle_rgb("sand")).all()
    col = viz.particle_colors(4, "rope", held=[True, False, False, False], hidden=[False, True, False, False])
    assert [tuple(c) for c in col] == [viz.HELD_RGB, viz.HIDDEN_RGB, viz.ROPE_RGB, viz.ROPE_RGB]
    with pytest.raises(ValueError, match="unknown material"):
        viz.particle_rgb("water")
