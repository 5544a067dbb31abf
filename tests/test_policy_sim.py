"""The closed loop in the real simulator: a real (tiny, random-init) DefWAM checkpoint end to end, IK
tracking of a scripted reachable motion through the env, steering against the real stand, the CLI."""

import json

import numpy as np
import pytest
import torch

from defwam.policy.factory import from_checkpoint
from defwam.policy.policy import DefWAMPolicy, PolicyConfig
from defwam.rollout import RolloutConfig, RolloutRecord, run_rollout
from defwam.policy.steering import SteeringConfig

from test_policy import DQ, ReachableMotion


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(path, DefWAM(DefWAMConfig(preset="tiny", horizon=4)),
                    extra={"data_config": {"num_scene_points": 64, "num_goal_points": 48, "val_fraction": 0.34}})
    return path


@pytest.fixture(scope="module")
def hang_env():
    from defwam.tasks import make_env

    return make_env("rope-hang")


def test_tiny_checkpoint_closed_loop_with_steering_writes_a_record_that_reloads(ckpt, hang_env, tmp_path):
    env = hang_env
    goal = env.reset(11).scene_points[0].copy()
    pol = from_checkpoint(ckpt).policy(env.robot, PolicyConfig(
        execute_steps=2, steer=True, steering=SteeringConfig(samples=3, depth=2, sigma=0.02, seed=1)))
    assert pol.cfg.num_scene_points == 64 and pol.cfg.num_goal_points == 48   # from the checkpoint's data config
    rec = run_rollout(env, pol, goal, task="rope-hang", cfg=RolloutConfig(max_steps=4, settle_steps=2), seed=3)
    a = rec.arrays
    T, P = 6, 2                                                   # 4 policy steps + 2 settle; replans every 2
    N_r, N_s = env.num_robot_points, env.num_scene_points
    assert a["robot_points"].shape == (T + 1, N_r, 3) and a["scene_points"].shape == (T + 1, N_s, 3)
    assert a["action_joints"].shape == (T, env.dof) and a["settling"].tolist() == [False] * 4 + [True] * 2
    assert a["pred_index"].tolist() == [0, 0, 1, 1, -1, -1] and a["plan_step"].tolist() == [0, 1, 0, 1, -1, -1]
    assert a["pred_robot"].shape == (P, 4, N_r, 3) and a["pred_scene"].shape == (P, 4, 64, 3)
    assert a["imagined_scene"].shape == (P, 3, 2, 4, 64, 3) and a["scene_collision"].shape == (P, 3, 2, 4, 64)
    assert a["goal_model"].shape == (48, 3) and a["obstacle_points"].shape == (env.num_obstacle_points, 3)
    # the executed actions are the plans' IK solutions
    assert np.allclose(a["action_joints"][1], a["ik_q"][0, 1]) and np.allclose(a["action_joints"][2], a["ik_q"][1, 0])
    # the first frame equals the reset state and the goal distance is the per-particle L2
    assert np.allclose(a["goal_distance"][0], np.linalg.norm(a["scene_points"][0] - goal, axis=1).mean(), atol=1e-6)
    s = rec.summary
    assert s["steps"] == 4 and s["settle_steps"] == 2 and s["num_predictions"] == 2
    assert s["success"] in (True, False) and "on_peg" in s["success_details"]
    assert set(s["final_metrics"]) >= {"l2", "chamfer", "emd", "hausdorff", "iou"}
    out = rec.save(tmp_path / "rec")
    back = RolloutRecord.load(out)
    assert back.config["policy"]["steering"]["samples"] == 3 and back.config["task"] == "rope-hang"
    assert back.summary == json.loads(json.dumps(rec.summary))
    for k, v in a.items():
        assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k


def test_executed_robot_points_track_the_predicted_robot_flow():
    """A scripted predictor emits a reachable joint-space motion as robot point flow; after IK and the env
    step, the observed robot points must match the predicted points of that step within 2 mm."""
    from defwam.tasks import make_env

    env = make_env("rope")
    obs = env.reset(0)
    pred = ReachableMotion(env.robot, DQ, horizon=4)
    pol = DefWAMPolicy(pred, env.robot, PolicyConfig(execute_steps=3))
    pol.reset(obs, obs.scene_points[0])
    errs = []
    for _ in range(6):
        action, info = pol.act(obs)
        plan, k = pol._plan, info["plan_step"]
        obs = env.step(action)
        errs.append(np.linalg.norm(obs.robot_points[0] - plan["pred_robot"][0, k], axis=1).mean())
    assert pred.calls == 2
    assert max(errs) < 2e-3, errs
    # and the motion was real: the robot moved several centimetres
    assert np.linalg.norm(obs.robot_points[0] - env.robot.fk_points(torch.as_tensor(env.home_q)[None]).numpy()[0], axis=1).mean() > 0.02


def test_steering_flags_the_real_stand(hang_env):
    """Against the env's own obstacle points: a robot motion straight into the peg collides for the
    unperturbed sample; the flags equal a brute-force distance check."""
    from defwam.policy.steering import steer

    env = hang_env
    obs = env.reset(5)
    peg = [o for o in env.obstacles[0] if o.name == "peg"][0]
    r = torch.from_numpy(obs.robot_points[0])
    s = torch.from_numpy(obs.scene_points[0])
    shift = torch.from_numpy(peg.position.astype(np.float32)) - r.mean(0)          # robot centre -> peg centre

    class IntoPeg:
        def predict(self, rh, sh, g):
            v = (rh[:, 1] - rh[:, 0]).mean(1)                                       # (B, 3) per-sample velocity
            h = torch.arange(1, 5, dtype=torch.float32).view(1, 4, 1, 1) / 4
            return (h * (shift + 4 * v)[:, None, None]).expand(-1, 4, rh.shape[2], 3).clone(), torch.zeros(sh.shape[0], 4, sh.shape[2], 3)

    cfg = SteeringConfig(samples=6, sigma=0.05, depth=1, robot_margin=0.01, scene_margin=0.005, seed=2)
    res = steer(IntoPeg(), torch.stack([r, r])[None], torch.stack([s, s])[None], s[None], [obs.obstacle_points[0]], cfg)
    assert int(res.collision_count[0, 0]) > 0
    pts = res.imagined_robot[0].reshape(-1, 3).numpy()
    d = np.linalg.norm(pts[:, None] - obs.obstacle_points[0][None], axis=-1).min(1)
    assert np.array_equal(res.robot_collision[0].reshape(-1).numpy(), d < 0.01)
    free = (res.collision_count[0] == 0).nonzero().flatten()
    if len(free):
        assert int(res.chosen[0]) == int(free[0]) and not bool(res.fallback[0])
    else:
        assert bool(res.fallback[0]) and int(res.chosen[0]) == int(torch.argmin(res.collision_count[0]))


def test_partial_views_run(ckpt):
    from defwam.tasks import make_env

    env = make_env("rope", partial=True)
    goal = env.reset(2).scene_points[0].copy()
    pol = from_checkpoint(ckpt).policy(env.robot, PolicyConfig(execute_steps=1, num_scene_points=32))
    rec = run_rollout(env, pol, goal, task="rope", cfg=RolloutConfig(max_steps=2), seed=0)  # seed 0: 2 beads hidden
    vis = rec["visible"]
    assert not vis.all()                                          # the camera hides some beads
    for p, t in enumerate(rec["pred_t"]):
        assert np.all(vis[t][rec["scene_index"][p]])              # model points are visible ones


def test_rollout_cli_prints_json_last_and_writes_the_record(ckpt, tmp_path, capsys):
    from defwam.cli import main
    from defwam.tasks import make_env

    goal = make_env("rope").reset(9).scene_points[0]
    np.save(tmp_path / "goal.npy", goal)
    out = tmp_path / "rec"
    rc = main(["rollout", "--task", "rope", "--checkpoint", str(ckpt), "--goal", str(tmp_path / "goal.npy"),
               "--max-steps", "3", "--seed", "1", "--out", str(out), "--steer", "--samples", "2", "--depth", "1"])
    assert rc == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["steps"] == 3 and last["record"] == str(out) and last["final_distance"] > 0
    rec = RolloutRecord.load(out)
    assert rec.steered and rec["imagined_robot"].shape[1:3] == (2, 1)
    # bad goals are refused with a clear error (exit code 2, no traceback)
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    assert main(["rollout", "--task", "rope", "--checkpoint", str(ckpt), "--goal", str(tmp_path / "bad.npy"),
                 "--out", str(tmp_path / "x")]) == 2
    assert "one point per particle" in capsys.readouterr().err


def test_granular_paddle_subsampled_points(tmp_path):
    """Granular: paddle robot (no grasp), the model sees a fixed seeded subset of the sand; the goal
    distance is the Chamfer distance of the full state."""
    from defwam.eval.metrics import chamfer
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
    from defwam.tasks import make_env

    torch.manual_seed(1)
    save_checkpoint(tmp_path / "g", DefWAM(DefWAMConfig(preset="tiny", horizon=3)))
    env = make_env("granular")
    goal = env.reset(1).scene_points[0][::3].copy()                # any point count is a valid sand goal
    pol = from_checkpoint(tmp_path / "g").policy(env.robot, PolicyConfig(execute_steps=2, num_scene_points=200,
                                                                               num_goal_points=150))
    rec = run_rollout(env, pol, goal, task="granular", cfg=RolloutConfig(max_steps=3), seed=2)
    a = rec.arrays
    assert a["pred_scene"].shape == (2, 3, 200, 3) and a["goal_model"].shape == (150, 3)
    assert np.array_equal(a["scene_index"][0], a["scene_index"][1])  # one fixed subset with full views
    assert len(np.unique(a["scene_index"][0])) == 200
    assert not a["action_grasp"].any() and np.isnan(a["pred_width"]).all()
    assert a["goal_distance"][-1] == pytest.approx(chamfer(a["scene_points"][-1], goal), rel=1e-5)
    assert rec.summary["success"] is None and "iou" in rec.summary["final_metrics"]


def test_replaying_a_play_episode_through_ik_and_grasp_extraction_reproduces_it(tmp_path):
    """Oracle check of action extraction: a predictor that returns the RECORDED future robot points of a
    play episode (as flow from the current, closed-loop robot points) must, through IK + the grasp read from
    the predicted finger width + the simulator, reproduce the episode with ``execute_steps=1``: robot within
    1 mm, the grasp command EQUAL to the data's at every step (close and release at the data's steps; the
    old width-threshold rule was two steps late and never released with execute_steps=1), the rope carried
    along within 2 mm, and the final state far closer to the goal than the start is."""
    from defwam.data import storage
    from defwam.data.generate import DatagenConfig, generate
    from defwam.eval.harness import TrialSpec, prepare_start
    from defwam.tasks import make_env

    root = tmp_path / "data"
    # seed 1: a firm grasp. The contact is chaotic where a bead is held marginally: seed 5's episode (since the
    # slow final approach) slips its bead by 8 mm during the carry on replay with the robot within 0.06 mm;
    # seeds 1-4 and 7 replay the rope within 0.03 mm
    generate(DatagenConfig(task="rope", episodes=1, steps=60, out=str(root), seed=1), progress=False)
    g = storage.open_episode(root, 0)
    rp = np.asarray(g["robot_points"][:], np.float32)
    sp = np.asarray(g["scene_points"][:], np.float32)
    grasp_data = np.asarray(g["action_grasp"][:], bool)
    assert grasp_data.any(), "this play episode should contain a grasp (seed 1, 60 steps)"
    H = 4

    class Replay:
        t = 0

        def predict(self, rh, sh, goal):
            idx = np.minimum(np.arange(self.t + 1, self.t + H + 1), len(rp) - 1)
            return torch.from_numpy(rp[idx][None]) - rh[:, 1:2], torch.zeros(sh.shape[0], H, sh.shape[2], 3)

    env = make_env("rope")
    spec = TrialSpec(0, int(g.attrs["seed"]), g.attrs.get("scene_config"), np.asarray(g["goal"][:], np.float32),
                     np.asarray(g["joints"][0], np.float32), sp[0])
    obs, mismatch = prepare_start(env, spec)
    assert mismatch < 1e-6
    pred = Replay()
    pol = DefWAMPolicy(pred, env.robot, PolicyConfig(execute_steps=1))

    def tick(step, o, info):
        pred.t = step + 1

    rec = run_rollout(env, pol, spec.goal, task="rope", start=obs,
                      cfg=RolloutConfig(max_steps=len(rp) - 1, patience=0), callback=tick)
    g_rep = rec["action_grasp"]
    release = int(len(grasp_data) - np.argmax(grasp_data[::-1]))  # first open step after the last close
    assert not grasp_data[release:].any() and grasp_data[release - 1]
    assert g_rep.tolist() == grasp_data.tolist()              # same step, every step: close and release
    rob_err = np.linalg.norm(rec["robot_points"] - rp, axis=-1).mean(-1)
    assert rob_err.max() < 1e-3, rob_err
    scene_err = np.linalg.norm(rec["scene_points"] - sp, axis=-1).mean(-1)
    assert scene_err[:release + 1].max() < 2e-3 and scene_err.max() < 5e-3, scene_err  # the drop is chaotic
    # the old rule on the same widths: the release is read late (a width-threshold predictor with
    # execute_steps=1 never sees its release at plan step 0)
    from defwam.policy.policy import grasp_commands
    w = torch.from_numpy(np.asarray([float(env.robot.gripper_width(torch.from_numpy(rp[i:i + 1]).double())) for i in range(len(rp))]))
    old = grasp_commands(w[None, 1:], w[:1], float(env.robot.cfg.grasp_threshold), "threshold")[0].numpy()
    new = grasp_commands(w[None, 1:], w[:1], float(env.robot.cfg.grasp_threshold), "width-change")[0].numpy()
    assert new.tolist() == grasp_data.tolist() and old.tolist() != grasp_data.tolist()
    s = rec.summary
    assert s["final_distance"] < 0.3 * s["initial_distance"], (s["initial_distance"], s["final_distance"])


class HoldPolicy:
    """Scripted baseline-style policy (the Policy interface without a model): hold the current joints."""

    def reset(self, observation, goal):
        self.goal_shape = np.asarray(goal).shape

    def act(self, observation):
        from defwam.sim.types import Action

        return Action(joint_targets=observation.joints.copy(), grasp=np.zeros(len(observation.joints), bool)), {}


def test_batched_rollouts_stop_per_env_and_match_single_runs():
    """run_rollouts on E = 2: env 0's rope lies at its goal (no improvement -> patience stop after 3 steps),
    env 1's rope starts 8 cm in the air above its goal and improves while it falls, so it stops later. Each
    record must equal the single-environment rollout of the same start (the rope simulator is per-env)."""
    from defwam.rollout import run_rollouts
    from defwam.tasks import make_env

    one = make_env("rope")
    rope0 = one.reset(0).scene_points[0].copy()
    rope1 = one.reset(1).scene_points[0].copy()
    air1 = rope1 + np.array([0, 0, 0.08], np.float32)
    cfg = RolloutConfig(max_steps=25, patience=3, min_improvement=1e-4)
    env2 = make_env("rope", num_envs=2)
    recs = run_rollouts(env2, HoldPolicy(), [rope0, rope1], task="rope", cfg=cfg, seeds=[0, 1],
                        scene_config={"particles": np.stack([rope0, air1])})
    assert recs[0].summary["steps"] == 3 and recs[0].summary["stop_reason"] == "patience"
    assert recs[1].summary["steps"] > 3
    assert recs[1].summary["final_distance"] < 0.5 * recs[1].summary["initial_distance"]
    for e, (start, goal) in enumerate([(rope0, rope0), (air1, rope1)]):
        single = run_rollout(one, HoldPolicy(), goal, task="rope", cfg=cfg, seed=e, scene_config={"particles": start})
        a, b = recs[e].arrays, single.arrays
        assert recs[e].summary["steps"] == single.summary["steps"]
        for k in ("scene_points", "robot_points", "goal_distance", "action_joints", "settling"):
            assert a[k].shape == b[k].shape and np.allclose(a[k], b[k], atol=1e-6), k
