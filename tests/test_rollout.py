"""defwam.rollout (issue 15): the per-env buffer, a loop that starts from a prepared observation, one trial
that both ``defwam rollout --data`` and ``defwam eval`` run, and numbers pinned from the loop before the split."""

import json

import numpy as np
import pytest

from defwam.rollout import EnvBuffer, RolloutConfig, run_rollout, run_rollouts
from defwam.sim.types import Observation

from test_eval import tiny_setup  # noqa: F401  (fixture: a 3-episode rope dataset and a tiny checkpoint)


def _obs(scene_z: float, E: int = 1) -> Observation:
    """A hand-made observation: E envs, 2 robot points, 3 particles at height scene_z, 8 joints."""
    return Observation(robot_points=np.zeros((E, 2, 3), np.float32), scene_points=np.full((E, 3, 3), scene_z, np.float32),
                       visible=np.ones((E, 3), bool), obstacle_points=np.zeros((E, 0, 3), np.float32),
                       joints=np.arange(E * 8, dtype=np.float32).reshape(E, 8), grasp=np.zeros(E, bool),
                       held=np.zeros((E, 3), bool), particle_vel=np.zeros((E, 3, 3), np.float32), t=0)


def _plan(H: int = 2) -> dict:
    return {"pred_robot": np.zeros((1, H, 2, 3), np.float32), "pred_scene": np.zeros((1, H, 3, 3), np.float32),
            "scene_index": np.arange(3)[None], "grasp": np.zeros((1, H), bool), "width": np.full((1, H), 0.08, np.float32),
            "q": np.zeros((1, H, 8), np.float32), "ik_error": np.zeros((1, H), np.float32), "predict_s": 0.01, "ik_s": 0.002}


def test_env_buffer_books_steps_stops_on_patience_then_settles():
    cfg = RolloutConfig(patience=2, min_improvement=0.01)
    b = EnvBuffer(goal=np.zeros((3, 3), np.float32), seed=4, settle_left=1)
    b.start(_obs(1.0), 0, 1.0)
    assert b.acting and not b.done and b.best == 1.0
    plans = [{"replanned": True, "plan": _plan(), "plan_step": 0}, {"replanned": False, "plan_step": 1},
             {"replanned": True, "plan": _plan(), "plan_step": 0}]
    for d, info in zip([0.5, 0.495, 0.49], plans):  # 0.5 improves; 0.495 and 0.49 by less than min_improvement
        b.step(_obs(d), 0, np.ones(8), True, d, info, cfg, max_steps=10)
    assert b.phase == "settle" and b.stop_reason == "patience" and b.policy_steps == 3 and b.final is None
    b.step(_obs(0.48), 0, np.zeros(8), False, 0.48, {}, cfg, max_steps=10)     # the settle step
    assert b.done and b.final.scene_points.shape == (1, 3, 3) and float(b.final.scene_points[0, 0, 0]) == pytest.approx(0.48)
    a = b.arrays(goal_model=np.zeros((2, 3)), record_imagined=True)
    assert a["scene_points"].shape == (5, 3, 3) and a["action_joints"].shape == (4, 8)
    assert a["goal_distance"].tolist() == pytest.approx([1.0, 0.5, 0.495, 0.49, 0.48])
    assert a["settling"].tolist() == [False, False, False, True] and a["action_grasp"].tolist() == [True] * 3 + [False]
    assert a["pred_index"].tolist() == [0, 0, 1, -1] and a["plan_step"].tolist() == [0, 1, 0, -1]
    assert a["pred_t"].tolist() == [0, 2] and a["pred_robot"].shape == (2, 2, 2, 3) and a["goal_model"].shape == (2, 3)
    # the step budget ends an episode too, straight to done without settle steps
    b2 = EnvBuffer(goal=np.zeros((3, 3), np.float32), seed=0, settle_left=0)
    b2.start(_obs(1.0), 0, 1.0)
    b2.step(_obs(0.2), 0, np.ones(8), False, 0.2, {}, cfg, max_steps=1)
    assert b2.done and b2.stop_reason == "max_steps"


class HoldPolicy:
    """Hold the current joints (the Policy interface without a model)."""

    def reset(self, observation, goal):
        pass

    def act(self, observation):
        from defwam.sim.types import Action

        return Action(joint_targets=observation.joints.copy(), grasp=np.zeros(len(observation.joints), bool)), {}


def test_the_loop_starts_from_a_prepared_observation_without_resetting():
    from defwam.tasks import make_env

    env = make_env("rope")
    on_table = env.reset(3).scene_points[0].copy()
    start = env.reset(3, {"particles": on_table + np.float32([0, 0, 0.05])})   # started elsewhere: 5 cm up
    rec = run_rollout(env, HoldPolicy(), on_table, task="rope", cfg=RolloutConfig(max_steps=2), seed=3, start=start)
    assert np.array_equal(rec["scene_points"][0], start.scene_points[0])       # frame 0 is the start, not reset(3)
    assert rec["goal_distance"][0] == pytest.approx(0.05, abs=1e-6) and rec.config["seed"] == 3
    assert rec.config["scene_config"] is None
    with pytest.raises(ValueError, match="environments"):
        run_rollouts(env, HoldPolicy(), [on_table, on_table], task="rope", start=start)


def test_defwam_rollout_with_data_is_trial_0_of_defwam_eval(tiny_setup, tmp_path, capsys):
    from defwam.cli import main
    from defwam.rollout import RolloutRecord

    common = ["--task", "rope", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"), "--max-steps", "3"]
    assert main(["rollout", *common, "--episode", "0", "--out", str(tmp_path / "one")]) == 0
    assert main(["eval", *common, "--trials", "1", "--out", str(tmp_path / "ev"), "--no-progress"]) == 0
    capsys.readouterr()
    one, trial = RolloutRecord.load(tmp_path / "one"), RolloutRecord.load(tmp_path / "ev" / "records" / "trial_000")
    assert one.config["start_mismatch"] < 1e-6 and one.config["command"] == "defwam rollout"
    assert one.config["episode_id"] == trial.config["episode_id"] and one.config["seed"] == trial.config["seed"]
    for k in ("scene_points", "robot_points", "goal", "goal_distance", "action_joints", "action_grasp", "pred_robot"):
        assert np.array_equal(one[k], trial[k].astype(one[k].dtype)), k
    assert one.summary["final_metrics"] == trial.summary["final_metrics"]


def test_rollout_numbers_are_those_of_the_loop_before_issue_15():
    """Pinned from the single-function loop of defwam/policy/rollout.py at 0d6590a (same checkpoints, seeds and
    settings; CPU): rope-hang with steering and settle steps, and a batched rope pair whose envs stop apart."""
    from defwam.policy.factory import from_checkpoint
    from defwam.tasks import make_env

    env = make_env("rope-hang")
    goal = env.reset(11).scene_points[0].copy()
    pol = from_checkpoint("tests/data/pinned/rope-hang-2026-12-13").policy(env.robot, {"seed": 1, "execute_steps": 2, "steer": True,
                                 "steering": {"samples": 2, "depth": 1, "seed": 1}})
    rec = run_rollout(env, pol, goal, task="rope-hang", cfg=RolloutConfig(max_steps=4, settle_steps=2), seed=3)
    s = rec.summary
    assert (s["steps"], s["stop_reason"], s["success"], rec.num_steps) == (4, "max_steps", False, 6)
    assert rec["goal_distance"].tolist() == pytest.approx([0.2800906300544739] + [0.28009143471717834] * 6, abs=1e-6)
    assert float(rec["action_joints"].astype(np.float64).sum()) == pytest.approx(5.29380680641043, abs=1e-4)
    assert rec["steer_chosen"].tolist() == [0, 0] and s["final_metrics"]["chamfer"] == pytest.approx(0.1629409790259591, abs=1e-6)

    one = make_env("rope")
    rope0, rope1 = one.reset(0).scene_points[0].copy(), one.reset(1).scene_points[0].copy()
    env2 = make_env("rope", num_envs=2)
    pol = from_checkpoint("tests/data/pinned/rope-2026-12-13").policy(env2.robot, {"seed": 5})  # the pinned model
    recs = run_rollouts(env2, pol, [rope0, rope1], task="rope", cfg=RolloutConfig(max_steps=12, patience=3), seeds=[0, 1],
                        scene_config={"particles": np.stack([rope0, rope1 + np.float32([0, 0, 0.08])])})
    pinned = [(3, [0.0, 1.128235635405872e-05, 1.1337017895129975e-05, 1.140317090175813e-05], 2.532294933393132),
              (5, [0.07999999821186066, 0.03090812638401985, 8.214436093112454e-06, 8.18027911009267e-06,
                   8.143295417539775e-06, 8.135630196193233e-06], 4.604506237315945)]
    for r, (steps, dist, qsum) in zip(recs, pinned):
        assert r.summary["steps"] == steps and r.summary["stop_reason"] == "patience"
        assert r["goal_distance"].tolist() == pytest.approx(dist, abs=1e-6)
        # 1e-3: the lifted rope's joint sum differs by 5e-4 between CPUs (4.60451 where it was pinned, 4.60504 on the
        # 2026-12-22 sandbox, at the pinned commit too): float rounding in 5 steps of XPBD + IK, not the loop
        assert float(r["action_joints"].astype(np.float64).sum()) == pytest.approx(qsum, abs=1e-3)
    json.dumps(recs[0].summary, allow_nan=True)  # summaries stay plain JSON
