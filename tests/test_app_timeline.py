"""Unit tests of app.timeline: which executed frame and which imagined future the inspector shows."""

from __future__ import annotations

import numpy as np

from app import timeline


def _record(steered: bool = True):
    """A record in the defwam.rollout.RolloutRecord layout: T=5 steps, plans at steps 0, 2, 4 (k=2), then 1 settle
    step; K=3 samples, D=2, H=2, N_s=4 scene points, N_r=2 robot points. Values encode their indices."""
    T, P, K, D, H, N, R = 6, 3, 3, 2, 2, 4, 2
    a = {
        "scene_points": np.arange(T + 1, dtype=np.float32)[:, None, None] * np.ones((1, N, 3), np.float32),
        "robot_points": np.zeros((T + 1, R, 3), np.float32),
        "joints": np.zeros((T + 1, 8), np.float32),
        "goal_distance": np.linspace(1.0, 0.5, T + 1).astype(np.float32),
        "pred_index": np.array([0, 0, 1, 1, 2, -1]),
        "pred_t": np.array([0, 2, 4]),
        "pred_scene": np.zeros((P, H, N, 3), np.float32),
        "pred_robot": np.zeros((P, H, R, 3), np.float32),
    }
    # pred_scene[p, h] = 100p + h
    a["pred_scene"] += (100 * np.arange(P)[:, None] + np.arange(H)[None])[..., None, None]
    if steered:
        p_, k_, d_, h_ = np.meshgrid(np.arange(P), np.arange(K), np.arange(D), np.arange(H), indexing="ij")
        code = (1000 * p_ + 100 * k_ + 10 * d_ + h_).astype(np.float32)
        a["imagined_scene"] = np.broadcast_to(code[..., None, None], (P, K, D, H, N, 3)).astype(np.float16)
        a["imagined_robot"] = np.zeros((P, K, D, H, R, 3), np.float16)
        sc = np.zeros((P, K, D, H, N), bool)
        sc[1, 2, 1, 0, :2] = True
        a["scene_collision"] = sc
        a["steer_chosen"] = np.array([0, 1, 0])
        a["steer_fallback"] = np.array([False, False, True])
        a["steer_collision_count"] = sc.reshape(P, K, -1).sum(-1)
    return a


def test_frame_and_plan_lookup():
    a = _record()
    assert timeline.num_frames(a) == 7
    fr = timeline.frame(a, 3)
    assert fr["t"] == 3 and fr["scene"][0, 0] == 3 and fr["distance"] == a["goal_distance"][3]
    assert timeline.frame(a, 99)["t"] == 6  # clamped
    assert [timeline.plan_at(a, t) for t in range(7)] == [0, 0, 1, 1, 2, 2, 2]  # settle / final frame: last plan
    assert timeline.imagination_frames(a) == 4


def test_futures_index_depth_and_horizon():
    a = _record()
    f = timeline.futures(a, t=3, f=2)  # plan 1, frame 2 -> depth 1, horizon step 0
    assert f.plan == 1 and f.made_at == 2 and f.num_frames == 4 and f.frame == 2
    assert f.scene.shape == (3, 4, 3)
    assert np.allclose(f.scene[:, 0, 0], [1010, 1110, 1210])
    assert f.chosen == 1 and not f.fallback
    assert f.collide[2, :2].all() and f.collide.sum() == 2
    assert timeline.futures(a, t=4, f=9).frame == 3  # clamped imagination frame
    assert timeline.futures(a, t=4, f=0).fallback


def test_unsteered_record_shows_the_plain_prediction():
    a = _record(steered=False)
    f = timeline.futures(a, t=2, f=1)
    assert f.scene.shape == (1, 4, 3) and np.allclose(f.scene, 101) and f.chosen == 0 and not f.collide.any()
    assert timeline.imagination_frames(a) == 2
    del a["pred_index"]
    assert timeline.futures(a, 0, 0) is None


def test_preview_futures_from_steering_info():
    info = {"imagined_scene": np.arange(2 * 3 * 2 * 4 * 3, dtype=np.float32).reshape(2, 3, 2, 4, 3),
            "imagined_robot": np.zeros((2, 3, 2, 1, 3)), "scene_collision": np.zeros((2, 3, 2, 4), bool),
            "chosen": 1, "fallback": False, "collision_count": np.array([0, 0])}
    f = timeline.preview_futures(info, 5)  # depth 2, h 1
    assert f.num_frames == 6 and np.array_equal(f.scene, info["imagined_scene"][:, 2, 1]) and f.chosen == 1


def test_signals_on_the_step_axis():
    a = _record()
    a["joints"][:, -1] = np.linspace(0.04, 0.01, 7)  # the finger joint closes
    a["action_grasp"] = np.array([0, 0, 1, 1, 0, 0], bool)
    a["grasp_state"] = np.array([0, 0, 0, 1, 1, 0, 0], bool)
    s = timeline.signals(a, "gripper")
    assert s.num_steps == 7 and s.steps.tolist() == list(range(7))
    np.testing.assert_allclose(s.width, 2 * a["joints"][:, -1])
    assert s.grasp_command[:6].tolist() == [0, 0, 1, 1, 0, 0] and np.isnan(s.grasp_command[6])
    assert s.joint_names[-1] == "finger" and s.joints.shape == (7, 8)
    # the plan behind each step: steps 2, 3 -> plan 1 (sample 2 collides twice), the settle step keeps plan 2
    assert s.collisions.shape == (7, 3)
    assert s.collisions[:, 2].tolist() == [0, 0, 2, 2, 0, 0, 0]
    assert s.chosen.tolist() == [0, 0, 1, 1, 0, 0, 0] and s.fallback.tolist() == [False] * 4 + [True] * 3
    assert s.policy_steps == 6  # no settle steps recorded
    a["settling"] = np.array([0, 0, 0, 0, 0, 1], bool)  # the last action settles (rope-hang)
    s = timeline.signals(a, "gripper")
    assert s.policy_steps == 5 and s.settling.tolist() == [False] * 5 + [True, False]
    assert (5, "policy stops: settle steps (gripper open, arm held)") in timeline.events(s)
    assert timeline.signals(a, "paddle").width is None  # no fingers
    plain = timeline.signals(_record(steered=False), "gripper")
    assert plain.collisions is None and (plain.chosen == -1).all()


def test_events_to_jump_to():
    a = _record()
    a["action_grasp"] = np.array([0, 0, 1, 1, 0, 0], bool)
    ev = timeline.events(timeline.signals(a, "gripper"))
    steps = dict((lab.split(" (")[0], t) for t, lab in ev)
    assert steps["start"] == 0 and steps["end"] == 6
    assert steps["grasp closes"] == 2 and steps["grasp opens"] == 4
    assert steps["closest to the goal"] == 6  # the distance falls to the end
    assert steps["first imagined collision"] == 2 and steps["most imagined collisions"] == 2
    assert steps["every sample collides"] == 4
    assert [t for t, _ in ev] == sorted(t for t, _ in ev)
