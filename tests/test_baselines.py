"""Diffusion baselines (GC-DP3, SculptDiff), the checkpoint factory and the comparison: real training on real
play data from the rope simulator, save / load, closed-loop rollouts, DDIM determinism."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


class ListDataset(torch.utils.data.Dataset):
    def __init__(self, items):
        self.items = items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    """3 rope play episodes of 40 steps (real simulator + scripted play, ~4 s)."""
    from defwam.data.generate import DatagenConfig, generate

    out = tmp_path_factory.mktemp("blplay") / "ds"
    res = generate(DatagenConfig(task="rope", episodes=3, out=str(out), seed=3, steps=40, batch=3,
                                 env_overrides={"robot_num_points": 64}), progress=False)
    assert res["written"] == 3
    return out


def _tiny_cfg(method="gc-dp3", **kw):
    from defwam.baselines.model import DiffusionConfig
    from defwam.baselines.train import BaselineTrainConfig

    base = dict(model=DiffusionConfig(method=method, preset="tiny", dof=8), steps=80, batch_size=8, lr=1e-3,
                warmup_steps=5, val_every=0, log_every=10, progress=False, val_sample_count=8, ema=False)
    base.update(kw)
    return BaselineTrainConfig(**base)


@pytest.fixture(scope="module")
def dp3_run(play, tmp_path_factory):
    """A tiny GC-DP3 trained for 80 steps on 8 real samples (with grasps) of the play data."""
    from defwam.baselines.model import GoalDiffusionPolicy
    from defwam.baselines.train import evaluate, train_baseline
    from defwam.data import PlayDataset

    ds = PlayDataset(play, "all", horizon=16, seed=0)
    grasping = [i for i in range(len(ds)) if float(ds[i]["action_grasp"].max()) > 0]
    idx = sorted(set(grasping[::max(1, len(grasping) // 4)][:4] + list(range(0, len(ds), max(1, len(ds) // 4)))[:4]))
    items = ListDataset([ds[i] for i in idx])
    cfg = _tiny_cfg()
    torch.manual_seed(cfg.seed)
    untrained = GoalDiffusionPolicy(cfg.model)
    from defwam.baselines.train import action_ranges

    untrained.set_normalizer(*action_ranges(items))
    before = evaluate(untrained, items, cfg, "cpu")
    out = tmp_path_factory.mktemp("dp3") / "run"
    model, summary = train_baseline(cfg, items, items, out, task="rope", data_config={"val_fraction": 0.34, "split_seed": 0})
    return {"out": out, "items": items, "before": before, "summary": summary, "model": model, "cfg": cfg}


def _log(out):
    with open(out / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_gc_dp3_training_loss_decreases_and_sampled_actions_approach_the_data(dp3_run):
    rows = _log(dp3_run["out"])
    losses = [float(r["loss"]) for r in rows]
    assert len(losses) == 8
    assert np.mean(losses[-2:]) < 0.6 * np.mean(losses[:2]), losses
    # DDIM samples of the trained model are much closer to the demonstrated joint targets than untrained ones
    before, after = dp3_run["before"], dp3_run["summary"]["val"]
    assert after["joint_err"] < 0.6 * before["joint_err"], (before, after)
    info = json.loads((dp3_run["out"] / "checkpoint_best" / "config.json").read_text())
    assert info["method"] == "gc-dp3" and info["task"] == "rope" and info["format"] == "defwam-baseline-checkpoint"
    for f in ("model.safetensors", "train_state.safetensors", "optimizer.json"):
        assert (dp3_run["out"] / "checkpoint_last" / f).is_file()
    assert (dp3_run["out"] / "curves.png").stat().st_size > 1000


def test_ddim_sampling_is_deterministic_given_a_seed(dp3_run):
    model = dp3_run["model"]
    b = {k: torch.stack([dp3_run["items"][i][k] for i in range(2)]) for k in
         ("robot_hist", "scene_hist", "goal", "joints_hist", "grasp_hist")}
    calls = []
    h = model.unet.register_forward_hook(lambda *a: calls.append(1))
    x1 = model.sample(b, torch.Generator().manual_seed(7))
    h.remove()
    assert len(calls) == model.cfg.num_inference_steps == 10          # DDIM: 10 denoiser calls, not 100
    x2 = model.sample(b, torch.Generator().manual_seed(7))
    x3 = model.sample(b, torch.Generator().manual_seed(8))
    assert torch.equal(x1, x2)
    assert not torch.allclose(x1, x3)
    assert x1.shape == (2, 16, 9) and float(x1.abs().max()) <= 1.0 + 1e-6   # clipped normalised actions
    x4 = model.sample(b, torch.Generator().manual_seed(7), num_inference_steps=4)
    assert not torch.allclose(x1, x4)


def _reset_obs(play):
    from defwam.eval.harness import prepare_start, trial_specs
    from defwam.tasks import make_env

    env = make_env("rope", robot_num_points=64)
    spec = trial_specs(play, 0.34, 0, task="rope")[0]
    obs, _ = prepare_start(env, spec)
    return env, obs, spec


def test_save_load_round_trip_gives_identical_actions(dp3_run, play):
    from defwam.baselines.checkpoint import load_baseline_checkpoint
    from defwam.baselines.policy import DiffusionPolicy, DiffusionPolicyConfig
    from defwam.policy.factory import from_checkpoint

    env, obs, spec = _reset_obs(play)
    ck = dp3_run["out"] / "checkpoint_last"
    mem = DiffusionPolicy(dp3_run["model"], env.robot, DiffusionPolicyConfig(seed=5))
    loaded = from_checkpoint(ck).policy(env.robot, {"seed": 5})
    again = from_checkpoint(ck / "model.safetensors").policy(env.robot, {"seed": 5})
    actions = []
    for pol in (mem, loaded, again):
        pol.reset(obs, spec.goal)
        a, info = pol.act(obs)
        assert info["replanned"] and info["plan"]["q"].shape == (1, 16, 8)
        actions.append((a.joint_targets.copy(), a.grasp.copy(), info["plan"]["q"].copy()))
    for a in actions[1:]:
        assert np.array_equal(a[0], actions[0][0]) and np.array_equal(a[1], actions[0][1]) and np.array_equal(a[2], actions[0][2])
    m2, info = load_baseline_checkpoint(ck)
    sd, sd2 = dp3_run["model"].state_dict(), m2.state_dict()
    assert all(torch.equal(sd[k], sd2[k]) for k in sd)                # incl. the action normaliser buffers
    other = from_checkpoint(ck).policy(env.robot, {"seed": 6})
    other.reset(obs, spec.goal)
    assert not np.array_equal(other.act(obs)[1]["plan"]["q"], actions[0][2])  # another seed, another sample


def test_factory_dispatches_on_the_method(dp3_run, play, tmp_path):
    from defwam.baselines.policy import DiffusionPolicy
    from defwam.baselines.train import train_baseline
    from defwam.data import PlayDataset
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
    from defwam.policy.factory import CheckpointInfo, TaskMismatch, from_checkpoint, stamp_method
    from defwam.policy.policy import DefWAMPolicy
    from defwam.tasks import make_env

    robot = make_env("rope", robot_num_points=64).robot
    # SculptDiff: masked-point pretraining of its PointBERT encoder, then a few policy steps
    ds = PlayDataset(play, "all", horizon=16, num_scene_points=48, num_goal_points=48)
    items = ListDataset([ds[i] for i in range(0, len(ds), 6)])
    _, s = train_baseline(_tiny_cfg("sculptdiff", steps=3, batch_size=4, pretrain_steps=12, pretrain_batch_size=8,
                                    log_every=1), items, None, tmp_path / "sd", task="rope")
    assert s["pretrain"]["final_loss"] < s["pretrain"]["first_loss"]
    assert (tmp_path / "sd" / "pretrain" / "encoder.safetensors").is_file()
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "dw", DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra={"data_config": {"task": "rope"}})
    save_checkpoint(tmp_path / "grip", DefWAM(DefWAMConfig(preset="tiny", horizon=4, robot_only_loss=True)))
    save_checkpoint(tmp_path / "part", DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra={"data_config": {"visible_only": True}})
    expect = {dp3_run["out"] / "checkpoint_best": ("gc-dp3", DiffusionPolicy), tmp_path / "sd" / "checkpoint_best": ("sculptdiff", DiffusionPolicy),
              tmp_path / "dw": ("defwam", DefWAMPolicy), tmp_path / "grip": ("defwam-grip", DefWAMPolicy),
              tmp_path / "part": ("defwam-partial", DefWAMPolicy)}
    for path, (method, cls) in expect.items():
        info = CheckpointInfo.load(path)
        assert info.method == method, path
        pol = from_checkpoint(path).policy(robot)
        assert type(pol) is cls and pol.checkpoint.method == method
    assert CheckpointInfo.load(tmp_path / "sd" / "checkpoint_best").num_scene_points is None  # no data_config passed
    # a DefWAM PolicyConfig given for a baseline passes only the shared fields (not DefWAM's execute_steps=2)
    from defwam.policy.policy import PolicyConfig

    pol = from_checkpoint(dp3_run["out"] / "checkpoint_best").policy(robot, PolicyConfig(execute_steps=2, seed=3))
    assert pol.cfg.execute_steps == 8 and pol.cfg.seed == 3
    assert from_checkpoint(dp3_run["out"] / "checkpoint_best").policy(robot, {"execute_steps": 4}).cfg.execute_steps == 4
    # the stamped method wins over the inference; the DefWAM loader still reads the checkpoint
    assert stamp_method(tmp_path / "dw", "defwam-partial")
    assert CheckpointInfo.load(tmp_path / "dw").method == "defwam-partial"
    assert type(from_checkpoint(tmp_path / "dw").policy(robot)) is DefWAMPolicy
    # clear errors: unknown method, steering a baseline, another task's checkpoint
    raw = json.loads((tmp_path / "grip" / "config.json").read_text())
    (tmp_path / "grip" / "config.json").write_text(json.dumps({**raw, "method": "cloth-diffusion"}))
    with pytest.raises(ValueError, match="unknown method"):
        CheckpointInfo.load(tmp_path / "grip")
    with pytest.raises(ValueError, match="steering"):
        from_checkpoint(dp3_run["out"] / "checkpoint_best").policy(robot, {"steer": True})
    info = from_checkpoint(dp3_run["out"] / "checkpoint_best").info
    with pytest.raises(TaskMismatch, match="trained on 'rope'"):
        info.check_task("granular")
    info.check_task("rope-hang")                                      # rope checkpoints may drive rope-hang
    with pytest.raises(FileNotFoundError):
        CheckpointInfo.load(tmp_path / "missing")


def test_closed_loop_rollout_in_the_rope_simulator(dp3_run, play):
    from defwam.policy.factory import from_checkpoint
    from defwam.rollout import RolloutConfig, RolloutRecord, run_rollout
    from defwam.tasks import make_env

    env, obs, spec = _reset_obs(play)
    pol = from_checkpoint(dp3_run["out"] / "checkpoint_best").policy(env.robot, {"seed": 1})
    rec = run_rollout(env, pol, spec.goal, task="rope", cfg=RolloutConfig(max_steps=12, patience=0), seed=spec.env_seed,
                      scene_config={**(spec.scene_config or {}), "particles": spec.start_scene.astype(np.float64),
                                    "q": spec.start_joints.astype(np.float64)})
    assert rec.summary["steps"] == 12
    assert list(rec["pred_t"]) == [0, 8]                              # 8 of 16 executed per sample (DP3)
    for i in range(12):                                               # every executed action is its plan's step
        p, k = rec["pred_index"][i], rec["plan_step"][i]
        assert k == i % 8 and np.allclose(rec["action_joints"][i], rec["ik_q"][p, k])
    assert np.abs(rec["joints"][-1] - rec["joints"][0]).max() > 0.01   # the arm really moved
    # the plan's display points are the FK of its joints
    fk = env.robot.fk_points(torch.as_tensor(rec["ik_q"][0], dtype=torch.float64)).numpy()
    assert np.allclose(rec["pred_robot"][0], fk, atol=1e-4)
    assert rec.config["policy"]["execute_steps"] == 8
    # partial views: the model points are visible particles
    penv = make_env("rope", partial=True, robot_num_points=64)
    ppol = from_checkpoint(dp3_run["out"] / "checkpoint_best").policy(penv.robot, {"seed": 1, "num_scene_points": 40})
    prec = run_rollout(penv, ppol, spec.goal, task="rope", cfg=RolloutConfig(max_steps=9, patience=0), seed=0)
    assert not prec["visible"].all()
    for p, t in enumerate(prec["pred_t"]):
        assert np.all(prec["visible"][t][prec["scene_index"][p]])


def test_cli_train_eval_and_compare(play, dp3_run, tmp_path, capsys):
    from defwam.baselines.compare import CompareConfig, MethodSpec, compare, parse_methods  # noqa: F401
    from defwam.cli import main
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint

    out = tmp_path / "cli"
    rc = main(["train", "--method", "gc-dp3", "--data", str(play), "--out", str(out), "--preset", "tiny", "--steps", "3",
               "--batch-size", "4", "--val-every", "3", "--log-every", "1", "--no-progress", "--num-scene-points", "40"])
    assert rc == 0
    info = json.loads((out / "checkpoint_last" / "config.json").read_text())
    assert info["method"] == "gc-dp3" and info["task"] == "rope" and info["step"] == 3
    assert info["model_config"]["horizon"] == 16 and info["data_config"]["num_scene_points"] == 40
    assert [int(r["step"]) for r in _log(out)] == [1, 2, 3]
    capsys.readouterr()
    ev = tmp_path / "ev"
    assert main(["eval", "--task", "rope", "--checkpoint", str(out / "checkpoint_best"), "--data", str(play), "--trials", "1",
                 "--max-steps", "3", "--out", str(ev), "--no-progress", "--val-fraction", "0.34"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["trials"] == 1
    assert (ev / "results.md").read_text().startswith("## GC-DP3 on rope")
    assert main(["eval", "--task", "rope", "--checkpoint", str(out / "checkpoint_best"), "--data", str(play), "--trials", "1",
                 "--out", str(tmp_path / "ev2"), "--no-progress", "--steer"]) == 2        # baselines cannot steer
    # the comparison: the same pairs and seeds for every method, one table
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "dw", DefWAM(DefWAMConfig(preset="tiny", horizon=4)),
                    extra={"data_config": {"val_fraction": 0.34, "split_seed": 0}})
    methods = [MethodSpec("DefWAM", str(tmp_path / "dw")), MethodSpec("GC-DP3", str(dp3_run["out"] / "checkpoint_best"))]
    import argparse

    from defwam.baselines import compare as cmp_cli

    parser = argparse.ArgumentParser()
    cmp_cli.add_arguments(parser)
    capsys.readouterr()
    assert cmp_cli.run(parser.parse_args(["--task", "rope", "--data", str(play), "--trials", "2", "--max-steps", "3",
                                          "--out", str(tmp_path / "cmp"), "--no-progress", "--methods",
                                          f"DefWAM={tmp_path / 'dw'},GC-DP3={dp3_run['out'] / 'checkpoint_best'}"])) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last["methods"]) == {"DefWAM", "GC-DP3"} and last["trials"] == 2
    rep = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert rep["same_pairs_and_seeds"] and set(rep["methods"]) == {"DefWAM", "GC-DP3"}
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert "| DefWAM |" in md and "| GC-DP3 |" in md and "Init L2" in md
    with open(tmp_path / "cmp" / "compare.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["defwam", "gc-dp3"] and all(r["trials"] == "2" for r in rows)
    assert (tmp_path / "cmp" / "compare_box.png").stat().st_size > 2000
    assert float(rows[0]["init_l2_mean"]) == pytest.approx(rep["methods"]["GC-DP3"]["init_l2"]["mean"], rel=1e-5)
    specs = parse_methods(f"{tmp_path / 'dw'}:steer,X={dp3_run['out'] / 'checkpoint_best'}")
    assert specs[0].label == "DefWAM + steering" and specs[0].steer and specs[1].label == "X"
    with pytest.raises(ValueError, match="unique"):
        compare(methods + [methods[0]], CompareConfig(task="rope", data=str(play), trials=1), tmp_path / "dup", progress=False)


def test_action_frames_round_trip_and_normalise_to_the_data_range():
    from defwam.baselines.model import DiffusionConfig, GoalDiffusionPolicy

    g = torch.Generator().manual_seed(0)
    q_now = torch.rand(3, 8, generator=g) * 2 - 1
    q = q_now[:, None] + 0.05 * (torch.rand(3, 16, 8, generator=g) * 2 - 1)
    grasp = (torch.rand(3, 16, generator=g) > 0.5).float()
    for frame in ("absolute", "relative"):
        m = GoalDiffusionPolicy(DiffusionConfig(method="gc-dp3", preset="tiny", action_frame=frame))
        m.set_normalizer(q.reshape(-1, 8).min(0).values, q.reshape(-1, 8).max(0).values,
                         (q - q_now[:, None]).reshape(-1, 8).min(0).values, (q - q_now[:, None]).reshape(-1, 8).max(0).values)
        x = m.actions_to_model(q, grasp, q_now)
        assert float(x.abs().max()) <= 1.0                            # inside the clipped sampling range
        back, gb = m.model_to_actions(x, q_now)
        torch.testing.assert_close(back, q, atol=1e-5, rtol=0)
        assert torch.equal(gb, grasp > 0.5)
    # the relative frame spends the [-1, 1] range on the offsets: 16x finer here than the absolute one
    rel = GoalDiffusionPolicy(DiffusionConfig(method="gc-dp3", preset="tiny", action_frame="relative"))
    rel.set_normalizer(-torch.ones(8), torch.ones(8), -0.05 * torch.ones(8), 0.05 * torch.ones(8))
    assert float((rel.delta_hi - rel.delta_lo).max()) < float((rel.joint_hi - rel.joint_lo).min()) / 10
    with pytest.raises(ValueError, match="action_frame"):
        DiffusionConfig(action_frame="polar")


def test_train_method_flag_sets_the_ablations_and_stamps_the_checkpoint(tmp_path):
    import argparse

    from defwam.baselines.train import dispatch_method, stamp_checkpoints
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
    from defwam.policy.factory import CheckpointInfo
    from defwam.train import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    for method, flag in (("defwam-grip", "robot_only_loss"), ("defwam-partial", "visible_only")):
        args = p.parse_args(["--data", "d", "--out", str(tmp_path / method), "--method", method])
        assert not getattr(args, flag)
        assert dispatch_method(args) is None and getattr(args, flag)       # DefWAM training goes on, flag set
        save_checkpoint(tmp_path / method / "checkpoint_last", DefWAM(DefWAMConfig(preset="tiny", horizon=4)))
        stamp_checkpoints(tmp_path / method, args)
        assert CheckpointInfo.load(tmp_path / method / "checkpoint_last").method == method
    with pytest.raises(SystemExit):
        p.parse_args(["--data", "d", "--out", "o", "--method", "dp2"])
    # DefWAM-partial on play data without camera visibility is refused
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "meta.json").write_text(json.dumps({"env_config": {"partial": False}}))
    with pytest.raises(ValueError, match="datagen --partial"):
        dispatch_method(p.parse_args(["--data", str(tmp_path / "full"), "--out", "o", "--method", "defwam-partial"]))
