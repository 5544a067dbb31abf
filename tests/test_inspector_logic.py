"""Pure-python parts of the inspector (issue 17): collision counts per frame and per sample, chosen/rejected
reasons, plot axis ranges whose ticks differ, camera presets, the default rollout, the scene layers and
future colours on a real viser scene (no browser), and the ghosted robot's IK against known joints."""

from __future__ import annotations

import numpy as np
import pytest

from app import timeline
from app.scene import CHOSEN_RGB, COLLIDE_RGB, FUTURE_RGB, camera_preset


def _steered_record():
    """P=2 plans, K=3 samples, D=2, H=2, N_s=4 scene points, N_r=5 robot points; sample 1 of plan 0 has robot
    collisions at frames 1 and 3, sample 2 scene collisions at frame 2; plan 1 all collide (fallback)."""
    P, K, D, H, N, R, T = 2, 3, 2, 2, 4, 5, 4
    rc = np.zeros((P, K, D, H, R), bool)
    sc = np.zeros((P, K, D, H, N), bool)
    rc[0, 1, 0, 1, :2] = True   # frame 1: 2 robot points
    rc[0, 1, 1, 1, 4] = True    # frame 3: 1 robot point
    sc[0, 2, 1, 0, :3] = True   # frame 2: 3 scene points
    rc[1, :, 0, 0, 0] = True    # plan 1: every sample collides at frame 0
    rc[1, 0, 0, 0, 1] = True
    a = {
        "scene_points": np.zeros((T + 1, N, 3), np.float32), "robot_points": np.zeros((T + 1, R, 3), np.float32),
        "joints": np.zeros((T + 1, 8), np.float32), "goal_distance": np.full(T + 1, 0.1665, np.float32),
        "pred_index": np.array([0, 0, 1, 1]), "pred_t": np.array([0, 2]),
        "pred_scene": np.zeros((P, H, N, 3), np.float32), "pred_robot": np.zeros((P, H, R, 3), np.float32),
        "ik_q": np.arange(P * H * 8, dtype=np.float32).reshape(P, H, 8),
        "imagined_scene": np.zeros((P, K, D, H, N, 3), np.float16), "imagined_robot": np.zeros((P, K, D, H, R, 3), np.float16),
        "robot_collision": rc, "scene_collision": sc,
        "steer_collision_count": rc.reshape(P, K, -1).sum(-1) + sc.reshape(P, K, -1).sum(-1),
        "steer_chosen": np.array([0, 1]), "steer_fallback": np.array([False, True]),
    }
    return a


def test_collision_counts_per_frame_agree_with_the_per_sample_totals():
    a = _steered_record()
    for f in range(4):
        fut = timeline.futures(a, t=0, f=f)
        d, h = divmod(f, 2)
        want = a["robot_collision"][0][:, d, h].sum(-1) + a["scene_collision"][0][:, d, h].sum(-1)
        assert np.array_equal(fut.frame_counts, want), f
        assert np.array_equal(fut.robot_collide, a["robot_collision"][0][:, d, h])
        assert np.array_equal(fut.counts_per_frame.sum(1), a["steer_collision_count"][0])
        assert np.array_equal(fut.colliding, want > 0)
    fut = timeline.futures(a, t=0, f=1)
    assert fut.frame_counts.tolist() == [0, 2, 0] and fut.collision_count.tolist() == [0, 3, 3]
    assert fut.first_collision_frame(1) == 1 and fut.first_collision_frame(2) == 2 and fut.first_collision_frame(0) is None
    # the executed plan's IK solution is known for the chosen sample at the first imagination depth only
    assert np.array_equal(timeline.futures(a, 0, 1).q, a["ik_q"][0][1]) and timeline.futures(a, 0, 2).q is None


def test_chosen_and_rejected_reasons():
    a = _steered_record()
    fut = timeline.futures(a, t=0, f=0)
    assert fut.reason(0) == "chosen: first collision-free sample"
    assert fut.reason(1) == "rejected: 3 collisions" and fut.reason(2) == "rejected: 3 collisions"
    fb = timeline.futures(a, t=2, f=0)  # plan 1: everything collides, sample 1 (1 collision) is the least
    assert fb.fallback and fb.chosen == 1
    assert fb.reason(1).startswith("chosen (fallback)") and fb.reason(0) == "rejected: 2 collisions"
    a["steer_collision_count"][0] = [0, 0, 3]
    assert timeline.futures(a, 0, 0).reason(1) == "rejected: collision-free, but sample 0 comes first"


def test_preview_futures_count_robot_collisions():
    K, D, H, N, R = 2, 2, 1, 3, 4
    rc = np.zeros((K, D, H, R), bool)
    rc[1, 1, 0, :3] = True
    info = {"imagined_scene": np.zeros((K, D, H, N, 3)), "imagined_robot": np.zeros((K, D, H, R, 3)),
            "scene_collision": np.zeros((K, D, H, N), bool), "robot_collision": rc, "chosen": 0, "fallback": False,
            "collision_count": np.array([0, 3])}
    f = timeline.preview_futures(info, 1)
    assert f.frame_counts.tolist() == [0, 3] and f.robot_collide[1, :3].all() and f.colliding.tolist() == [False, True]


def test_axis_range_gives_distinct_ticks_for_a_flat_series():
    flat = np.array([0.16649, 0.16650, 0.16651, 0.16650])
    lo, hi = timeline.axis_range(flat)
    assert hi - lo >= 0.004 and lo < flat.min() and hi > flat.max()
    ticks = timeline.axis_ticks(lo, hi)
    labels = timeline.tick_labels(ticks)
    assert len(ticks) >= 3 and len(set(labels)) == len(labels), labels
    lo2, hi2 = timeline.axis_range(np.linspace(0.05, 0.3, 20))
    assert lo2 <= 0.05 and hi2 >= 0.3 and hi2 - lo2 < 0.4
    assert timeline.axis_range([np.nan]) == (0.0, 1.0)
    assert timeline.collision_marks(_steered_record()) == [0, 2]


def test_camera_presets_frame_the_points():
    pts = np.array([[0.35, -0.2, 0.0], [0.65, 0.25, 0.05], [0.5, 0.0, 0.1]])
    top = camera_preset("top", pts)
    p, c = np.array(top["position"]), np.array(top["look_at"])
    assert p[2] - c[2] > 0.3 and np.linalg.norm((p - c)[:2]) < 0.01
    assert (p - c)[1] < 0 and abs((p - c)[0]) < 1e-12  # off vertical towards -y: the picture's up is +y (letters upright)
    # the near plane clips everything more than ~6 cm above the highest point (the arm), nothing below it
    assert p[2] - top["near"] == pytest.approx(pts[:, 2].max() + 0.06, abs=1e-6)
    side = camera_preset("side", pts)
    assert abs(side["position"][2] - side["look_at"][2]) < 0.05 and side["position"][1] < side["look_at"][1] - 0.3
    fr = camera_preset("frame", pts, fov_deg=50.0)
    p, c = np.array(fr["position"]), np.array(fr["look_at"])
    fwd = (c - p) / np.linalg.norm(c - p)
    ang = np.degrees(np.arccos(((pts - p) / np.linalg.norm(pts - p, axis=1, keepdims=True)) @ fwd))
    assert ang.max() < 25.0  # every point inside the vertical half-angle
    g = camera_preset("gripper", pts, tcp=(0.5, 0.0, 0.2))
    assert np.allclose(g["look_at"], [0.5, 0.0, 0.2]) and np.linalg.norm(np.subtract(g["position"], g["look_at"])) < 0.8
    with pytest.raises(ValueError, match="tcp"):
        camera_preset("gripper", pts)
    with pytest.raises(ValueError, match="unknown camera preset"):
        camera_preset("fisheye", pts)


def test_default_rollout_and_badges():
    from app.ui import default_rollout, outcome_badge

    rolls = [{"id": "ra", "steering": {"enabled": True, "num_samples": 8}}, {"id": "rb", "steering": {"enabled": False}},
             {"id": "rc", "steering": {"enabled": True, "num_samples": 1}}]
    assert default_rollout(rolls) == "ra"  # the steered K > 1 rollout, not the newest
    assert default_rollout(rolls[1:]) == "rc" and default_rollout([]) is None
    assert "fail" in outcome_badge({"success": False, "final_distance": 0.2})
    assert "success" in outcome_badge({"success": True})
    assert "improved" in outcome_badge({"success": None, "final_distance": 0.1, "initial_distance": 0.2})
    assert "not improved" in outcome_badge({"final_distance": 0.3, "initial_distance": 0.2})


@pytest.fixture(scope="module")
def scene():
    import viser

    from app.testing import free_port

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield server.scene
    server.stop()


def test_layers_and_future_colours_on_a_viser_scene(scene):
    from app.scene import SceneView

    v = SceneView(scene, root="/t", robot_meshes=False)
    v.setup("rope", [{"type": "box", "half_extents": [0.01, 0.01, 0.01], "position": [0.5, 0, 0.1]}], np.array([[0.3, -0.3, 0], [0.7, 0.3, 0.4]]), 0.005)
    v.show_particles(np.zeros((4, 3)))
    K, N, R = 3, 4, 5
    rc = np.zeros((K, R), bool)
    rc[2, 1:3] = True
    sc = np.zeros((K, N), bool)
    sc[1, 0] = True
    v.show_futures(np.zeros((K, N, 3)), sc, 0, np.zeros((K, R, 3)), robot_collide=rc, robot_points="all")
    col = np.asarray(v._nodes["future/robot_2"].colors)
    assert (col[1:3] == COLLIDE_RGB).all() and (col[[0, 3, 4]] == FUTURE_RGB).all()
    assert (np.asarray(v._nodes["future/robot_0"].colors) == CHOSEN_RGB).all()
    assert (np.asarray(v._nodes["future/scene_1"].colors)[0] == COLLIDE_RGB).all()
    # "colliding" mode (with the ghost): only the colliding robot points, all red
    v.show_futures(np.zeros((K, N, 3)), sc, 0, np.zeros((K, R, 3)), robot_collide=rc, robot_points="colliding")
    assert "future/robot_0" not in v._nodes and len(v._nodes["future/robot_2"].points) == 2
    v.show_futures(np.zeros((K, N, 3)), sc, 0, np.zeros((K, R, 3)), robot_collide=rc, isolate=1)
    assert [k for k in v._nodes if k.startswith("future/scene")] == ["future/scene_1"]
    # layers: hidden now and for nodes made later; other layers untouched
    v.set_layer("futures", False)
    assert not v.visible_nodes()["future/scene_1"] and v.visible_nodes()["particles"]
    v.show_futures(np.zeros((K, N, 3)), sc, 0)
    assert not any(vis for k, vis in v.visible_nodes().items() if k.startswith("future/"))
    v.set_layer("obstacles", False)
    assert not v.visible_nodes()["obstacle/0"]
    v.set_layer("futures", True)
    assert all(vis for k, vis in v.visible_nodes().items() if k.startswith("future/"))
    with pytest.raises(ValueError, match="unknown layer"):
        v.set_layer("sky", False)


def test_ghost_ik_recovers_known_joints_and_draws_batched_meshes(scene):
    import torch

    from app import ghost
    from app.scene import SceneView

    gs = ghost.solver("gripper")
    home = gs.model.home_q.numpy()
    q_true = np.stack([home + d for d in (np.zeros(8), np.r_[0.1, -0.05, 0.05, 0.08, 0, 0.1, 0, 0.0])]).astype(np.float32)
    with torch.no_grad():
        pts = gs.model.fk_points(torch.as_tensor(q_true)).numpy()
    q = gs.solve(pts, home, key="t")
    assert np.abs(gs.fk_points(q) - pts).max() < 2e-3
    assert gs.solve(pts + 1.0, home, key="t") is q  # cached by key
    with pytest.raises(ValueError, match="points must be"):
        gs.solve(pts[:, :10], home)
    poses = gs.link_poses(q)
    v = SceneView(scene, root="/g")
    v.show_ghost("gripper", {"panda_hand": poses["panda_hand"], "panda_link3": poses["panda_link3"][:1]},
                 {"panda_hand": np.array([COLLIDE_RGB, CHOSEN_RGB], np.uint8)})
    h = v._nodes["ghost/panda_hand"]
    assert h.batched_positions.shape == (2, 3) and np.allclose(h.batched_positions, poses["panda_hand"][:, :3, 3], atol=1e-5)
    assert tuple(h.batched_colors[0]) == COLLIDE_RGB and h.opacity < 1
    # the red instance nearly opaque (its red reads as red), the other as translucent as a ghost
    from app.scene import COLLIDE_GHOST_OPACITY, GHOST_OPACITY

    eff = h.opacity * np.asarray(h.batched_opacities)
    assert eff[0] == pytest.approx(COLLIDE_GHOST_OPACITY) and eff[1] == pytest.approx(GHOST_OPACITY)
    v.show_ghost("gripper", {"panda_hand": poses["panda_hand"][:1]})
    assert "ghost/panda_link3" not in v._nodes and len(v._nodes["ghost/panda_hand"].batched_positions) == 1
    v.show_ghost("gripper", None)
    assert not any(k.startswith("ghost/") for k in v._nodes)


def test_checkpoint_card_reads_the_shipped_checkpoint(tmp_path):
    from app.service import Service
    from app.testing import ROOT

    ck = ROOT / "static" / "checkpoints"
    if not (ck / "rope-hang" / "config.json").exists():
        pytest.skip("no shipped rope-hang checkpoint")
    svc = Service(tmp_path / "sessions", ck)
    try:
        card = svc.checkpoint_card("rope-hang")
        import json

        cfg = json.loads((ck / card["name"] / "config.json").read_text())
        assert card["task"] == "rope-hang" and card["step"] == cfg["step"]
        if cfg.get("val"):  # a checkpoint trained with validation (defwam train) shows its losses
            assert card["val"]["robot_l2"] == pytest.approx(cfg["val"]["robot_l2"])
        else:  # a campaign's shipped checkpoint shows its closed-loop numbers
            assert card["val"] is None
            assert card["eval"]["heldout_final_over_init_median"] == pytest.approx(
                cfg["eval"]["heldout_final_over_init_median"]) and card["eval"]["samples_seen"] == cfg["eval"]["samples_seen"]
        assert svc.checkpoint_card("rope-hang", "no-such-checkpoint") is None
        assert svc.session_jobs("nothing") == []
    finally:
        svc.shutdown()


def test_rope_from_stroke_lays_the_rope_along_the_stroke():
    from app import sketch

    stroke = np.array([[0.4, -0.1, 0.0], [0.6, -0.1, 0.0], [0.6, 0.1, 0.0]])  # an L, 0.4 m long
    n = 41
    g = sketch.rope_from_stroke(stroke, n, length=0.4, z=0.005)
    assert g.shape == (n, 3) and g.dtype == np.float32 and np.allclose(g[:, 2], 0.005)
    assert np.allclose(g[0], [0.4, -0.1, 0.005]) and np.allclose(g[-1], [0.6, 0.1, 0.005], atol=1e-6)
    assert np.allclose(g[20], [0.6, -0.1, 0.005], atol=1e-6)  # the corner at half the length
    step = np.linalg.norm(np.diff(g, axis=0), axis=1)
    assert np.allclose(step, 0.01, atol=1e-6)  # straight legs: the rope's spacing exactly
    # a short stroke is continued straight; a long one is cut
    short = sketch.rope_from_stroke(stroke[:2], n, length=0.4, z=0.0)
    assert np.allclose(short[-1], [0.8, -0.1, 0.0], atol=1e-6)
    cut = sketch.rope_from_stroke(stroke, 11, length=0.1, z=0.0)
    assert np.allclose(cut[-1], [0.5, -0.1, 0.0], atol=1e-6)
    assert sketch.rope_length(g) == pytest.approx(0.4, abs=1e-5)
    hit = sketch.stroke_point((0.5, 0.0, 1.0), (0.0, 0.0, -1.0), 0.005)
    assert np.allclose(hit, [0.5, 0.0, 0.005]) and sketch.stroke_point((0, 0, 1), (0, 0, 1), 0.0) is None
    with pytest.raises(ValueError, match="2 distinct"):
        sketch.rope_from_stroke(stroke[:1].repeat(3, 0), n, 0.4, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        sketch.rope_from_stroke(np.array([[0, 0, 0], [np.nan, 0, 0]]), n, 0.4, 0.0)


def test_shape_from_text():
    """The "Goal from text" field: a preset name wins, anything else is a word (tests/test_text_goal.py draws it)."""
    from app import sketch
    from defwam.tasks import get_task

    names = get_task("rope").preset_names()
    assert sketch.preset_or_text("w", names) == ("text", "w")  # a bare letter is written (the preset's own W glyph)
    assert sketch.preset_or_text(" Letter  z ", names) == ("preset", "letter-Z")
    assert sketch.preset_or_text("CIRCLE", names) == ("preset", "circle")
    assert sketch.preset_or_text("U", names) == ("preset", "U")  # the preset U, not the letter
    assert sketch.preset_or_text("Q", names) == ("text", "Q")  # no longer refused: Q is in the font
    with pytest.raises(ValueError, match="type a goal"):
        sketch.preset_or_text("  ", names)


def test_sand_from_footprint_fills_the_polygon():
    from app import sketch

    tri = np.array([[0.4, -0.1], [0.6, -0.1], [0.5, 0.1]])
    g = sketch.sand_from_footprint(tri, 500, height=0.03, z0=0.005, seed=1)
    assert g.shape == (500, 3) and g.dtype == np.float32
    assert sketch.inside_polygon(g[:, :2], tri).all()
    assert g[:, 2].min() >= 0.005 and g[:, 2].max() <= 0.035
    assert np.array_equal(g, sketch.sand_from_footprint(tri, 500, 0.03, 0.005, seed=1))  # seeded
    assert abs(g[:, 0].mean() - 0.5) < 0.01  # uniform over the triangle: centroid (0.5, -0.033)
    assert abs(g[:, 1].mean() + 0.1 / 3) < 0.01
    assert sketch.inside_polygon(np.array([[0.5, 0.0], [0.45, 0.05]]), tri).tolist() == [True, False]
    with pytest.raises(ValueError, match="larger area"):
        sketch.sand_from_footprint(np.array([[0.4, 0], [0.5, 0], [0.6, 0]]), 10, 0.03, 0.0)
    with pytest.raises(ValueError, match="M >= 3"):
        sketch.sand_from_footprint(tri[:2], 10, 0.03, 0.0)


def test_service_goal_from_sketch(tmp_path):
    import shutil

    from app.service import Service, ServiceError
    from app.testing import ROOT

    for sid in ("demo-rope-hang", "demo-granular"):
        if not (ROOT / "sessions" / sid / "session.json").exists():
            pytest.skip(f"no shipped {sid} session")
        shutil.copytree(ROOT / "sessions" / sid, tmp_path / "sessions" / sid)
    svc = Service(tmp_path / "sessions", tmp_path / "ck")
    try:
        g = svc.goal_from_sketch("demo-rope-hang", [[0.4, -0.1], [0.6, -0.1], [0.6, 0.15]])
        n = len(svc.session_arrays("demo-rope-hang")["scene_points"])
        assert g.shape == (n, 3) and np.allclose(g[0, :2], [0.4, -0.1], atol=1e-6)
        s = svc.goal_from_sketch("demo-granular", [[0.45, -0.05], [0.55, -0.05], [0.55, 0.05], [0.45, 0.05]], height=0.02)
        assert s.shape == svc.session_arrays("demo-granular")["scene_points"].shape
        for bad, msg in (([[0.4, 0.0]], "2 <= M"), ([[0.4, 0.0], [np.nan, 0.0]], "NaN"), ([[0.4, 0.0], [2.0, 0.0]], "workspace"),
                         ("nope", "numbers"), ([1.0, 2.0, 3.0], "shape")):
            with pytest.raises(ServiceError, match=msg):
                svc.goal_from_sketch("demo-rope-hang", bad)
        with pytest.raises(ServiceError, match="larger area"):
            svc.goal_from_sketch("demo-granular", [[0.4, 0.0], [0.5, 0.0], [0.6, 0.0]])
    finally:
        svc.shutdown()


# --- issue 26, item 4: red where it is drawn, at the frame it happens -------------------------------------------
def test_a_rejected_sample_opens_at_its_first_colliding_frame():
    a = _steered_record()
    fut = timeline.futures(a, t=0, f=0)  # the default frame: nothing collides here
    assert fut.frame_counts.tolist() == [0, 0, 0]
    assert fut.preselect_frame(1) == 1 and fut.preselect_frame(2) == 2
    assert fut.preselect_frame(0) is None  # the chosen sample: the frame stays
    assert fut.preselect_frame(7) is None
    # at the preselected frame the sample is red (its counts here are non-zero)
    assert timeline.futures(a, 0, fut.preselect_frame(1)).frame_counts[1] == 2
    assert timeline.futures(a, 0, fut.preselect_frame(2)).collide[2].sum() == 3
    fb = timeline.futures(a, t=2, f=1)  # plan 1: every sample collides, sample 1 the fallback choice
    assert fb.preselect_frame(0) == 0 and fb.preselect_frame(2) == 0 and fb.preselect_frame(1) is None


def test_ghost_links_are_red_where_their_own_points_collide():
    import torch

    from app import ghost

    gs = ghost.solver("gripper")
    m = gs.model
    home = m.home_q.numpy()
    q = np.stack([home, home + np.r_[0.05, 0, 0, 0, 0, 0, 0, 0]]).astype(np.float32)
    with torch.no_grad():
        pts = m.fk_points(torch.as_tensor(q)).numpy()
    owner = m.point_link.numpy()
    left = m.link_names.index("panda_leftfinger")
    rc = np.zeros((2, m.num_points), bool)
    rc[1, np.flatnonzero(owner == left)[:3]] = True  # three points of sample 1's left finger
    fut = timeline.Futures(scene=np.zeros((2, 4, 3), np.float32), collide=np.zeros((2, 4), bool), robot=pts, chosen=0,
                           fallback=False, num_frames=1, frame=0, plan=0, made_at=0, collision_count=np.array([0, 3]),
                           robot_collide=rc)
    hit = gs.link_collisions(rc)
    assert hit["panda_leftfinger"].tolist() == [False, True] and not hit["panda_hand"].any()
    with pytest.raises(ValueError, match="robot_collide"):
        gs.link_collisions(rc[:, :10])
    poses, cols, err = ghost.ghost_instances("gripper", fut, home, shown=[0, 1], main=1)
    assert err < 0.01
    assert [tuple(c) for c in cols["panda_leftfinger"]] == [CHOSEN_RGB, COLLIDE_RGB]
    assert [tuple(c) for c in cols["panda_hand"]] == [CHOSEN_RGB, FUTURE_RGB]  # the hand's points do not collide
    assert [tuple(c) for c in cols["panda_rightfinger"]] == [CHOSEN_RGB, FUTURE_RGB]
    assert [tuple(c) for c in cols["panda_link3"]] == [FUTURE_RGB]  # the arm: only for the main sample, its colour
    assert len(poses["panda_link3"]) == 1 and len(poses["panda_leftfinger"]) == 2
