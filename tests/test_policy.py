"""DefWAMPolicy action extraction (IK + grasp) with the real robot model, record round trip, tasks."""

import json

import numpy as np
import pytest
import torch

from defwam.policy.factory import CheckpointInfo
from defwam.policy.policy import DefWAMPolicy, PolicyConfig, select_indices
from defwam.rollout import RolloutRecord
from defwam.policy.steering import SteeringConfig
from defwam.tasks import Peg, find_peg, get_task, rope_hang_success, validate_goal


@pytest.fixture(scope="module")
def robot():
    from defwam.robot import RobotConfig, RobotModel

    return RobotModel(RobotConfig(kind="gripper"))


class ReachableMotion:
    """Scripted predictor: the robot follows q(h) = q_cur + h * dq (reachable by construction), the finger
    closes by ``close_rate`` per step; scene points do not move. q_cur is recovered from the current robot
    points by IK (warm-started from the last value), so it works inside a closed loop too."""

    def __init__(self, robot, dq, horizon=4, close_rate=0.0):
        from defwam.robot import DLSIK

        self.robot, self.H = robot, horizon
        self.dq = torch.as_tensor(dq, dtype=torch.float32)
        self.close_rate = close_rate
        self.ik = DLSIK(robot)
        self.q = robot.home_q[None].clone()
        self.calls = 0

    def predict(self, robot_hist, scene_hist, goal):
        self.calls += 1
        B = robot_hist.shape[0]
        cur = robot_hist[:, 1]
        self.q = self.ik.solve(cur, self.q.expand(B, -1)).q[:, 0]
        h = torch.arange(1, self.H + 1, dtype=torch.float32).view(1, self.H, 1)
        qs = self.q[:, None] + h * self.dq
        qs[..., -1] = self.q[:, None, -1] - h[..., 0] * self.close_rate
        qs = self.robot.clamp(qs.reshape(B * self.H, -1))
        pts = self.robot.fk_points(qs).reshape(B, self.H, -1, 3)
        return pts - cur[:, None], torch.zeros(B, self.H, *scene_hist.shape[2:])


def _obs(robot, q, n_scene=40, seed=0):
    from defwam.sim.types import Observation

    rng = np.random.default_rng(seed)
    q = torch.as_tensor(q, dtype=torch.float32).reshape(1, -1)
    scene = (np.array([0.5, 0.0, 0.01]) + rng.normal(0, 0.02, (1, n_scene, 3))).astype(np.float32)
    return Observation(
        robot_points=robot.fk_points(q).numpy(), scene_points=scene, visible=np.ones((1, n_scene), bool),
        obstacle_points=np.zeros((1, 0, 3), np.float32), joints=q.numpy(), grasp=np.zeros(1, bool),
        held=np.zeros((1, n_scene), bool), particle_vel=np.zeros((1, n_scene, 3), np.float32), t=0)


DQ = [0.02, 0.03, -0.02, 0.03, 0.01, 0.02, 0.01, 0.0]


def test_ik_targets_track_a_reachable_predicted_motion_and_grasp_follows_the_width(robot):
    pred = ReachableMotion(robot, DQ, horizon=6, close_rate=0.008)   # width 0.08 -> 0.08 - 2*0.008*h
    pol = DefWAMPolicy(pred, robot, PolicyConfig(execute_steps=3))
    q0 = robot.home_q.clone()
    obs = _obs(robot, q0)
    pol.reset(obs, obs.scene_points[0] + 0.05)
    action, info = pol.act(obs)
    plan = info["plan"]
    assert info["replanned"] and plan["q"].shape == (1, 6, robot.dof)
    fk = robot.fk_points(torch.from_numpy(plan["q"][0])).numpy()       # (H, N_r, 3)
    err = np.linalg.norm(fk - plan["pred_robot"][0], axis=-1).mean(-1)
    assert err.max() < 1e-3, err                                         # IK matches targets within 1 mm
    assert np.allclose(plan["ik_error"][0], err, atol=1e-4)
    # predicted width 0.08 - 0.016 h: below the 0.04 m threshold from h = 3 on
    expect_w = np.clip(0.08 - 0.016 * np.arange(1, 7), 0.0, None)   # finger joint limit
    assert np.allclose(plan["width"][0], expect_w, atol=1e-3)
    # the width falls 1.6 cm per step (> grasp_change_eps): every step's command is "close", from step 0 on
    # (the old threshold rule read it from h = 3 on, two steps late)
    assert plan["grasp"][0].tolist() == [True] * 6
    assert np.array_equal(action.joint_targets[0], plan["q"][0, 0]) and action.grasp[0]
    # receding horizon: steps 1, 2 of the plan, then a new prediction
    a1, i1 = pol.act(obs)
    a2, i2 = pol.act(obs)
    assert not i1["replanned"] and not i2["replanned"] and i2["plan_step"] == 2
    assert np.array_equal(a2.joint_targets[0], plan["q"][0, 2])
    _, i3 = pol.act(obs)
    assert i3["replanned"] and pred.calls == 2


def test_history_is_previous_and_current_frame(robot):
    seen = []

    class Spy:
        def predict(self, r, s, g):
            seen.append((r.clone(), s.clone(), g.clone()))
            return torch.zeros(r.shape[0], 2, *r.shape[2:]), torch.zeros(s.shape[0], 2, *s.shape[2:])

    pol = DefWAMPolicy(Spy(), robot, PolicyConfig(execute_steps=1, num_scene_points=16, num_goal_points=10))
    o0 = _obs(robot, robot.home_q, seed=0)
    goal = np.random.default_rng(5).uniform(0.3, 0.6, (40, 3)).astype(np.float32)
    pol.reset(o0, goal)
    pol.act(o0)
    o1 = _obs(robot, robot.home_q + 0.01, seed=1)
    pol.act(o1)
    r0, s0, g0 = seen[0]
    r1, s1, g1 = seen[1]
    assert torch.equal(r0[0, 0], r0[0, 1])                                  # first step: reset frame twice
    assert np.allclose(r1[0, 0].numpy(), o0.robot_points[0]) and np.allclose(r1[0, 1].numpy(), o1.robot_points[0])
    idx = pol._full_index[0]
    assert s1.shape == (1, 2, 16, 3) and np.allclose(s1[0, 0].numpy(), o0.scene_points[0, idx])
    assert np.allclose(s1[0, 1].numpy(), o1.scene_points[0, idx])
    assert g0.shape == (1, 10, 3) and torch.equal(g0, g1)
    assert {tuple(p) for p in g0[0].numpy().tolist()} <= {tuple(p) for p in goal.tolist()}
    # partial views: points drawn among the visible ones at t, same particles at t-1
    o2 = _obs(robot, robot.home_q, seed=2)
    o2.visible[0, 20:] = False
    pol.act(o2)
    _, s2, _ = seen[2]
    assert np.all(pol._scene_index(o2)[0] < 20)
    pts = {tuple(p) for p in o2.scene_points[0, :20].tolist()}
    assert all(tuple(p) in pts for p in s2[0, 1].numpy().tolist())


def test_policy_steering_info_and_config(robot):
    pred = ReachableMotion(robot, DQ, horizon=3)
    pol = DefWAMPolicy(pred, robot, steering=SteeringConfig(samples=3, depth=2, sigma=0.01))
    assert pol.cfg.steer and pol.cfg.steering.samples == 3
    obs = _obs(robot, robot.home_q)
    pol.reset(obs, obs.scene_points[0])
    _, info = pol.act(obs)
    st = info["steering"]
    assert st["imagined_robot"].shape == (3, 2, 3, robot.num_points, 3)
    assert st["chosen"] == 0 and not st["fallback"]                     # no obstacles
    assert pred.calls == 2                                               # D forwards
    assert info["robot_flow"].shape == (1, 3, robot.num_points, 3)
    assert PolicyConfig.from_dict(pol.cfg.to_dict()) == pol.cfg
    with pytest.raises(ValueError):
        PolicyConfig(execute_steps=0)
    with pytest.raises(ValueError):
        PolicyConfig(device="tpu")
    with pytest.raises(ValueError):
        pol.reset(obs, np.full((5, 3), np.nan))
    # a checkpoint's point counts come from its typed info (data_config), not from a search of its JSON
    assert CheckpointInfo.from_config({"a": 1, "data_config": {"num_scene_points": 512}}, "ck").num_scene_points == 512
    assert CheckpointInfo.from_config({"data_config": {"num_scene_points": None}}, "ck").num_scene_points is None
    rng = np.random.default_rng(0)
    assert len(select_indices(rng, np.arange(5), 8)) == 8 and set(select_indices(rng, np.arange(5), 8)) == set(range(5))


def test_record_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {
        "robot_points": rng.normal(size=(6, 10, 3)).astype(np.float32),
        "action_grasp": rng.uniform(size=5) > 0.5,
        "pred_index": np.arange(5, dtype=np.int64),
        "imagined_robot": rng.normal(size=(2, 3, 2, 4, 10, 3)).astype(np.float32),
        "robot_collision": rng.uniform(size=(2, 3, 2, 4, 10)) > 0.7,
        "action_joints": rng.normal(size=(5, 8)).astype(np.float32),
    }
    rec = RolloutRecord(config={"task": "rope", "nested": {"k": [1, 2]}, "seed": 3},
                        summary={"final_distance": 0.0123, "success": None, "timings": {"a": 1.5}}, arrays=arrays)
    rec_nan = RolloutRecord(summary={"x": float("nan"), "y": np.float32(2.5), "z": [np.inf]}, arrays={"a": np.zeros(2)})
    assert RolloutRecord.load(rec_nan.save(tmp_path / "nan")).summary == {"x": None, "y": 2.5, "z": [None]}
    out = rec.save(tmp_path / "rec")
    assert sorted(p.name for p in out.iterdir()) == ["record.json", "record.npz"]
    back = RolloutRecord.load(out)
    assert back.config == rec.config and back.summary == rec.summary
    assert set(back.arrays) == set(arrays)
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k
    assert back.num_steps == 5
    meta = json.loads((out / "record.json").read_text())
    assert meta["format"] == "defwam-rollout" and meta["arrays"]["imagined_robot"]["shape"] == [2, 3, 2, 4, 10, 3]
    # float16 option: loads exactly the stored half values
    out16 = rec.save(tmp_path / "rec16", imagined_float16=True)
    b16 = RolloutRecord.load(out16 / "record.json")
    assert b16["imagined_robot"].dtype == np.float16
    assert np.array_equal(b16["imagined_robot"], arrays["imagined_robot"].astype(np.float16))
    with pytest.raises(FileNotFoundError):
        RolloutRecord.load(tmp_path / "missing")
    with pytest.raises(ValueError):
        RolloutRecord(arrays={"bad": np.array([object()])}).save(tmp_path / "bad")


def _draped(peg: Peg, r=0.005, n=61, drop=0.12):
    """A rope over a peg along y at height z0: up one side, over the top, down the other side."""
    c = peg.center
    top = [np.array([c[0] + (peg.radius + r) * np.sin(a), c[1], c[2] + (peg.radius + r) * np.cos(a)])
           for a in np.linspace(-np.pi / 2, np.pi / 2, 21)]
    left = [np.array([c[0] - peg.radius - r, c[1], c[2] - d]) for d in np.linspace(drop, 0.005, 20)]
    right = [np.array([c[0] + peg.radius + r, c[1], c[2] - d]) for d in np.linspace(0.005, drop, 20)]
    return np.array(left + top + right)


def test_rope_hang_success_check():
    peg = Peg(center=[0.5, 0.1, 0.2], axis=[0, 1, 0], radius=0.008, half_length=0.06)
    rope = _draped(peg)
    ok, det = rope_hang_success(rope, peg, 0.005)
    assert ok, det
    # lying on the table under the peg: both sides but not on the peg
    flat = rope.copy()
    flat[:, 2] = 0.005
    assert not rope_hang_success(flat, peg, 0.005)[0]
    # hanging on one side only (up the left side, ending on the peg top)
    one = rope[:31]
    ok1, d1 = rope_hang_success(one, peg, 0.005)
    assert not ok1 and d1["on_peg"] and not d1["both_sides"]
    # pushed through the peg: a segment crosses its interior
    through = rope.copy()
    through[20:41, 2] -= peg.radius + 0.005 + 0.002
    ok2, d2 = rope_hang_success(through, peg, 0.005)
    assert not ok2 and not d2["no_penetration"]
    # still held
    held = np.zeros(len(rope), bool)
    held[5] = True
    assert not rope_hang_success(rope, peg, 0.005, held=held)[0]
    # peg lookup from obstacle descriptions
    from defwam.sim.obstacles import Obstacle

    obs = [Obstacle("box", [0.5, 0.1, 0.1], [1, 0, 0, 0], [0.02, 0.02, 0.1], name="stand"),
           Obstacle("cylinder", [0.5, 0.1, 0.2], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0], [0.008, 0.06, 0], name="peg")]
    p2 = find_peg(obs)
    assert np.allclose(np.abs(p2.axis), [0, 1, 0], atol=1e-9) and p2.radius == pytest.approx(0.008)
    assert find_peg([o.to_dict() for o in obs]).half_length == pytest.approx(0.06)
    with pytest.raises(ValueError):
        find_peg([obs[0]])


def test_goal_validation():
    g = np.zeros((80, 3), np.float32) + 0.4
    assert validate_goal(g, "rope", 80).shape == (80, 3)
    with pytest.raises(ValueError, match="one point per particle"):
        validate_goal(g[:70], "rope", 80)
    assert validate_goal(g[:70], "granular", 4000).shape == (70, 3)
    bad = g.copy()
    bad[3, 1] = np.inf
    for b in (bad, g[:, :2], g.reshape(-1), g * 100):
        with pytest.raises(ValueError):
            validate_goal(b, "rope", 80)
    with pytest.raises(ValueError):
        get_task("cloth")
