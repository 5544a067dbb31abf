"""`defwam campaign` for methods other than DefWAM (issue 28): a GC-DP3 / SculptDiff campaign trains through the one
training loop via the method registry (real play data, real training), resumes exactly across slices and batch
sizes, evaluates with that method's policy in the closed loop, ships beside DefWAM's checkpoint and starts from
the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from defwam.campaign import Campaign, CampaignConfig, evaluate_checkpoint, make_policy, ship, status, work
from defwam.io import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
# 16-step episodes: samples for an 8-step action horizon; DP3's lr is the plan's default, here a tiny model's
SMALL = dict(task="rope", method="gc-dp3", train_episodes=2, heldout_episodes=1, episode_steps=16, target_samples=48,
             batch_size=4, lr=1e-3, eval_every_samples=24, slice_minutes=10.0, eval_train_pairs=1, eval_presets=False,
             rollout_steps=10, warmup_steps=2, execute_steps=8, model={"horizon": 8})


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def make(root: Path, name: str, **kw) -> Campaign:
    c = Campaign(name, root)
    c.dir.mkdir(parents=True)
    atomic_write_json(c.spec_path, CampaignConfig(name=name, **{**SMALL, **kw}).to_dict())
    return c


def weights(c: Campaign, name: str = "model.safetensors") -> dict:
    return load_file(str(c.state / "checkpoint_last" / name))


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def quiet(*_):
    pass


def test_baseline_campaign_trains_through_the_loop_resumes_exactly_and_rebatches(tmp_path):
    a, b = make(tmp_path, "a"), make(tmp_path, "b")
    pa = work(a, evaluate=False, log=quiet)
    assert pa["status"] == "finished" and pa["samples_seen"] == 48 and pa["step"] == 12
    info = json.loads((a.state / "checkpoint_last" / "config.json").read_text())
    assert info["format"] == "defwam-baseline-checkpoint" and info["method"] == "gc-dp3" and info["task"] == "rope"
    assert info["model_config"]["horizon"] == 8 and info["model_config"]["dof"] == 8  # the joint dimension of the data
    assert info["train_config"]["lr"] == 1e-3 and info["train_config"]["ema"] and info["step"] == 12
    assert (a.state / "checkpoint_last" / "train_state.safetensors").is_file()
    # stopped at the 24-sample mark (a slice), resumed: the same run bit for bit (EMA weights, raw weights, Adam)
    pb = work(b, evaluate=False, max_slices=1, log=quiet)
    assert pb["status"] == "stopped" and pb["samples_seen"] == 24 and pb["step"] == 6
    pb = work(b, evaluate=False, log=quiet)
    assert pb["samples_seen"] == 48 and len(pb["segments"]) == 1
    assert same(weights(a), weights(b)) and same(weights(a, "train_state.safetensors"), weights(b, "train_state.safetensors"))
    # negative control: another seed is another run
    d = make(tmp_path, "d", seed=1)
    work(d, evaluate=False, log=quiet)
    assert not same(weights(a), weights(d))
    # another batch size: a new segment carrying the sample count on, the lr scaled by sqrt(8 / 4)
    e = make(tmp_path, "e", target_samples=96)
    work(e, evaluate=False, max_slices=1, log=quiet)
    pe = work(e, batch_size=8, evaluate=False, log=quiet)
    assert [g["batch_size"] for g in pe["segments"]] == [4, 8] and pe["segments"][1]["start_samples"] == 24
    assert pe["status"] == "finished" and pe["samples_seen"] == 96
    te = json.loads((e.state / "checkpoint_last" / "config.json").read_text())["train_config"]
    assert te["batch_size"] == 8 and abs(te["lr"] - 1e-3 * 2 ** 0.5) < 1e-15
    assert status(e)["method"] == "gc-dp3"


def test_baseline_campaign_evaluates_with_its_policy_and_ships_beside_defwam(tmp_path, monkeypatch):
    from defwam.baselines.policy import DiffusionPolicy
    from defwam.policy.factory import CheckpointInfo, from_checkpoint
    from defwam.policy.policy import DefWAMPolicy

    c = make(tmp_path, "s", target_samples=24)
    work(c, evaluate=False, log=quiet)
    acts = []
    real_act = DiffusionPolicy.act
    monkeypatch.setattr(DiffusionPolicy, "act", lambda self, *a, **k: acts.append(self.cfg.execute_steps) or real_act(self, *a, **k))
    monkeypatch.setattr(DefWAMPolicy, "act", lambda *a, **k: pytest.fail("a GC-DP3 campaign rolled out DefWAM"))
    row = evaluate_checkpoint(c, c.state / "checkpoint_last", 24)
    assert acts and set(acts) == {8}  # the diffusion policy, 8 of its 8-step plans executed per sample
    assert row["samples"] == 24 and row["step"] == 6 and len(row["heldout"]["pairs"]) == 1 and "train" in row
    assert row["heldout"]["pairs"][0]["class"] in ("no_grasp", "held", "released")
    assert "rest_direction" not in row  # a probe of flow predictions: GC-DP3 predicts none
    assert c.evals()[-1]["heldout"]["median"] == row["heldout"]["median"]
    monkeypatch.undo()
    out = ship(c, log=quiet)  # nothing shipped for this method yet: ships, to static/checkpoints/rope-gc-dp3
    target = tmp_path / "static" / "checkpoints" / "rope-gc-dp3"
    assert out["shipped"] and out["old"] is None and out["target"] == str(target)
    assert not (tmp_path / "static" / "checkpoints" / "rope").exists()  # DefWAM's shipped model is not touched
    assert {p.name for p in target.iterdir()} == {"config.json", "model.safetensors"}
    info = CheckpointInfo.load(target)
    assert info.method == "gc-dp3" and info.execute_steps == 8 and info.robot_num_points == 96 and info.task == "rope"
    assert info.eval["samples_seen"] == 24
    from defwam.tasks import make_env

    pol = from_checkpoint(target).policy(make_env("rope", robot_num_points=96).robot)
    assert type(pol) is DiffusionPolicy and pol.cfg.execute_steps == 8
    assert not ship(c, log=quiet)["shipped"]  # the same state does not beat itself (evaluated with its own policy)
    # the campaign's policy builder follows the method
    robot = make_env("rope", robot_num_points=96).robot
    model, _ = c.config().method_spec().load(target)
    assert type(make_policy(model, robot, c.config())) is DiffusionPolicy


def test_sculptdiff_campaign_pretrains_once_and_a_fresh_machine_resumes_within_the_cap(tmp_path):
    import shutil

    kw = dict(method="sculptdiff", train={"pretrain_steps": 3, "pretrain_batch_size": 4}, commit_cap_mb=8.0)
    c = make(tmp_path, "sd", **kw)
    p = work(c, evaluate=False, max_slices=1, log=quiet)
    assert p["samples_seen"] == 24 and (c.data / "run" / "pretrain" / "encoder.safetensors").is_file()
    info = json.loads((c.state / "checkpoint_last" / "config.json").read_text())
    assert info["method"] == "sculptdiff" and info["pretrain"]["steps"] == 3
    # over the cap: the committed copy drops the optimizer tensors (kept beside the raw weights) and goes fp16
    assert p["committed_state"] == {"optimizer": False, "dtype": "float16"}
    assert c.commit_bytes() <= 8 * 2**20  # ~28 MB in full: EMA + raw weights + two Adam moments of ~7 MB each
    ts = weights(c, "train_state.safetensors")
    assert ts and not any(k.startswith("opt.") for k in ts) and all(v.dtype == torch.float16 for v in ts.values() if v.is_floating_point())
    shutil.rmtree(c.data / "run")  # a fresh machine: only the committed state (and the play data)
    p = work(c, evaluate=False, log=quiet)
    assert p["status"] == "finished" and p["samples_seen"] == 48
    assert json.loads((c.state / "checkpoint_last" / "config.json").read_text())["step"] == 12
    row = evaluate_checkpoint(c, c.state / "checkpoint_last", 48)
    assert len(row["heldout"]["pairs"]) == 1 and "rest_direction" not in row


def test_baseline_campaign_input_is_checked_against_the_method():
    with pytest.raises(ValueError, match="unknown method"):
        CampaignConfig(name="x", method="dp2")
    with pytest.raises(ValueError, match="partial"):
        CampaignConfig(name="x", method="defwam-partial")
    with pytest.raises(ValueError, match="augment"):
        CampaignConfig(name="x", method="gc-dp3", augment=True)
    with pytest.raises(ValueError, match="ema_decay"):
        CampaignConfig(name="x", method="gc-dp3", ema_decay=0.9)
    with pytest.raises(ValueError, match=r"train: fields \['bogus'\]"):
        CampaignConfig(name="x", method="gc-dp3", train={"bogus": 1})
    with pytest.raises(ValueError, match=r"train: fields \['lr'\]"):
        CampaignConfig(name="x", train={"lr": 1.0})  # set by the campaign, not in ``train``
    with pytest.raises(ValueError, match="model.method"):
        CampaignConfig(name="x", method="gc-dp3", model={"method": "sculptdiff"})
    # DefWAM-grip: DefWAM's plan with the method's flag on the model
    assert CampaignConfig(name="x", method="defwam-grip").model_config().robot_only_loss
    assert not CampaignConfig(name="x").model_config().robot_only_loss
    # campaign.json written before methods existed is DefWAM's
    old = {k: v for k, v in CampaignConfig(name="x").to_dict().items() if k not in ("method", "train")}
    assert CampaignConfig.from_dict(old).method == "defwam"


def test_cli_start_with_a_method_fills_its_defaults_and_the_worker_finishes(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cli = [sys.executable, "-m", "defwam.cli", "campaign"]
    args = ["start", "dp3", "--task", "rope", "--method", "gc-dp3", "--train-episodes", "2", "--heldout-episodes", "1",
            "--target-samples", "16", "--batch-size", "4", "--eval-every-samples", "16",
            "--model", '{"horizon": 8}', "--train", '{"ema_power": 0.5}']
    r = subprocess.run(cli + args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    c = Campaign("dp3", tmp_path)
    cfg = c.config()
    assert cfg.method == "gc-dp3" and cfg.lr == 1e-4 and cfg.execute_steps == 8 and cfg.min_lr_ratio == 0.0
    assert cfg.train == {"ema_power": 0.5}
    deadline = time.time() + 480
    while time.time() < deadline and not (c.progress().get("status") == "finished" and c.evals()):
        time.sleep(2)
    s = status(c)
    assert s["status"] == "finished" and s["samples_seen"] == 16 and s["method"] == "gc-dp3", s
    assert c.evals()[0]["samples"] == 16 and "rest_direction" not in c.evals()[0]
    info = json.loads((c.state / "checkpoint_last" / "config.json").read_text())
    assert info["method"] == "gc-dp3" and info["train_config"]["ema_power"] == 0.5 and info["train_config"]["lr"] == 1e-4
    text = subprocess.run(cli + ["status", "dp3"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert "(rope, gc-dp3): finished" in text.stdout
    bad = subprocess.run(cli + ["start", "x", "--method", "dp2"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "unknown method 'dp2'" in bad.stderr
