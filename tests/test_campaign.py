"""`defwam campaign`: detached, resumable training campaigns (real play data, real training, real closed loop)."""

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

from defwam.campaign import MAX_COMMIT_BYTES, Campaign, CampaignConfig, status, work
from defwam.io import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(task="rope", train_episodes=2, heldout_episodes=1, episode_steps=12, target_samples=48, batch_size=4,
             eval_every_samples=24, slice_minutes=10.0, eval_train_pairs=1, eval_presets=False, rollout_steps=4,
             warmup_steps=2, model={"horizon": 4})


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def make(root: Path, name: str, **kw) -> Campaign:
    c = Campaign(name, root)
    c.dir.mkdir(parents=True)
    atomic_write_json(c.spec_path, CampaignConfig(name=name, **{**SMALL, **kw}).to_dict())
    return c


def weights(c: Campaign) -> dict:
    return load_file(str(c.state / "checkpoint_last" / "model.safetensors"))


def test_resumed_campaign_equals_uninterrupted_and_a_new_batch_starts_a_segment(tmp_path):
    a, b = make(tmp_path, "a"), make(tmp_path, "b")
    pa = work(a, evaluate=False, log=lambda *_: None)
    assert pa["status"] == "finished" and pa["samples_seen"] == 48 and pa["step"] == 12
    pb = work(b, evaluate=False, max_slices=1, log=lambda *_: None)  # a slice ends at the 24-sample mark
    assert pb["status"] == "stopped" and pb["samples_seen"] == 24
    pb = work(b, evaluate=False, log=lambda *_: None)
    assert pb["samples_seen"] == 48 and len(pb["segments"]) == 1
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    # negative control: a campaign that is not the same run (another seed) ends elsewhere
    d = make(tmp_path, "d", seed=1)
    work(d, evaluate=False, log=lambda *_: None)
    assert any(not torch.equal(wa[k], weights(d)[k]) for k in wa)
    # "GPU continuation" dry run on the CPU: another batch size is a new segment that carries the sample count on
    e = make(tmp_path, "e", target_samples=96)
    work(e, evaluate=False, max_slices=1, log=lambda *_: None)
    pe = work(e, batch_size=8, evaluate=False, log=lambda *_: None)
    segs = pe["segments"]
    assert [g["batch_size"] for g in segs] == [4, 8] and segs[1]["start_samples"] == 24 and segs[1]["start_step"] == 3
    assert pe["samples_seen"] == 96 and pe["status"] == "finished"
    info = json.loads((e.state / "checkpoint_last" / "config.json").read_text())
    assert info["train_config"]["batch_size"] == 8 and abs(info["train_config"]["lr"] - 2e-3 * 2 ** 0.5) < 1e-12
    assert 0 < e.commit_bytes() <= MAX_COMMIT_BYTES


def test_detached_campaign_outlives_its_shell_evaluates_and_stops(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cli = [sys.executable, "-m", "defwam.cli", "campaign"]
    spec = {k: v for k, v in SMALL.items()}
    c = make(tmp_path, "live", **{**spec, "target_samples": 400, "eval_every_samples": 40})
    # the shell that starts the worker exits at once; the worker (its own session) goes on
    sh = subprocess.run(["bash", "-c", " ".join(cli + ["resume", "live"]) + " && exit 0"], cwd=tmp_path, env=env,
                        capture_output=True, text=True, timeout=120)
    assert sh.returncode == 0, sh.stderr
    deadline = time.time() + 400
    while time.time() < deadline and not c.evals():
        time.sleep(1)
    s = status(c)
    assert s["alive"] and s["status"] == "running" and s["samples_seen"] >= 40, s
    ev = c.evals()[0]
    assert ev["samples"] == 40 and len(ev["heldout"]["pairs"]) == 1 and ev["heldout"]["pairs"][0]["class"] in (
        "no_grasp", "held", "released")
    out = subprocess.run(cli + ["status", "live", "--json"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=60)
    js = json.loads(out.stdout)
    assert js["alive"] and js["evals"][0]["samples"] == 40 and js["target_samples"] == 400
    stop = subprocess.run(cli + ["stop", "live"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert stop.returncode == 0 and "stopped" in stop.stdout, stop.stdout + stop.stderr
    s = status(c)
    assert not s["alive"] and s["status"] == "stopped" and (c.state / "checkpoint_last" / "optimizer.safetensors").is_file()
    step = json.loads((c.state / "checkpoint_last" / "config.json").read_text())["step"]
    assert s["samples_seen"] == step * 4
    text = subprocess.run(cli + ["status", "live"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert "stopped" in text.stdout and "held-out med" in text.stdout


def test_bad_campaign_input_is_refused_with_the_field():
    with pytest.raises(ValueError, match="name"):
        CampaignConfig(name="../x")
    with pytest.raises(ValueError, match="target_samples"):
        CampaignConfig(name="x", target_samples=0)
    with pytest.raises(ValueError, match="samples: unknown"):
        CampaignConfig(name="x", samples={"nope": 1})
    with pytest.raises(ValueError):
        CampaignConfig(name="x", model={"head": "nope"})


def test_campaign_play_data_takes_datagen_fields_and_episode_length(tmp_path):
    """rope-hang needs longer episodes and more peg programs than the defaults (40-step episodes end before the
    rope hangs): `start --episode-steps 80 --datagen '{"hang_share": 1.0}'` reaches the generated data."""
    import argparse

    from defwam.campaign import add_arguments, ensure_data

    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args(["start", "x", "--task", "rope-hang", "--episode-steps", "80", "--rollout-steps", "90",
                      "--datagen", '{"hang_share": 1.0}'])
    assert (a.episode_steps, a.rollout_steps, json.loads(a.datagen)) == (80, 90, {"hang_share": 1.0})
    with pytest.raises(ValueError, match="datagen"):
        CampaignConfig(name="x", task="rope-hang", datagen={"steps": 3})
    with pytest.raises(ValueError, match="hang_share"):
        CampaignConfig(name="x", task="rope-hang", datagen={"hang_share": 2.0})
    c = make(tmp_path, "hang", task="rope-hang", train_episodes=1, heldout_episodes=1, episode_steps=10,
             datagen={"hang_share": 1.0})
    packs = ensure_data(c, CampaignConfig.from_dict(json.loads(c.spec_path.read_text())), progress=lambda *_: None)
    meta = json.loads((c.data / "train" / "meta.json").read_text())
    assert meta["steps"] == 10 and meta["datagen"]["hang_share"] == 1.0 and meta["task"] == "rope-hang"
    assert set(packs) == {"train", "heldout"} and all(Path(v).is_file() for v in packs.values())


def test_committed_campaigns_fit_the_size_cap():
    base = ROOT / "campaigns"
    for d in (base.iterdir() if base.is_dir() else []):
        if (d / "campaign.json").is_file():
            c = Campaign(d.name, ROOT)
            assert c.commit_bytes() <= MAX_COMMIT_BYTES, (d.name, c.commit_bytes())
            assert not (d / "state" / "checkpoint_best").exists()  # old / extra states are not kept


def test_ship_replaces_the_shipped_checkpoint_only_when_it_beats_it(tmp_path):
    from defwam.campaign import ship
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
    from defwam.policy.factory import CheckpointInfo

    c = make(tmp_path, "s", target_samples=24, eval_every_samples=24)
    work(c, evaluate=False, log=lambda *_: None)
    target = tmp_path / "static" / "checkpoints" / "rope"
    out = ship(c, log=lambda *_: None)  # nothing shipped yet: ships
    assert out["shipped"] and out["old"] is None
    info = CheckpointInfo.load(target)
    assert info.robot_num_points == 96 and info.execute_steps == 3 and info.task == "rope"
    assert info.eval["samples_seen"] == 24 and info.raw["campaign"]["name"] == "s"
    assert not (target / "optimizer.safetensors").exists()
    from app.demo import model_statement  # the demo texts say what the shipped model does, from these numbers

    text = model_statement(info)
    assert "24 training samples" in text and f"median {info.eval['heldout_final_over_init_median']:.2f}" in text
    bare = tmp_path / "bare"
    save_checkpoint(bare, DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra={"data_config": {"task": "rope"}})
    assert "without a closed-loop evaluation" in model_statement(CheckpointInfo.load(bare))
    before = (target / "model.safetensors").read_bytes()
    # the same state again does not beat itself: refused, the shipped checkpoint is untouched
    out = ship(c, log=lambda *_: None)
    assert not out["better"] and not out["shipped"] and (target / "model.safetensors").read_bytes() == before
    assert ship(c, force=True, log=lambda *_: None)["shipped"]
    # a shipped checkpoint observing the env default (256 robot points) is evaluated with its own points
    torch.manual_seed(0)
    save_checkpoint(target, DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra={"data_config": {"task": "rope"}})
    out = ship(c, log=lambda *_: None)
    assert out["old"] is not None and out["shipped"] == out["better"]


def test_state_over_the_cap_drops_optimizer_then_fp16_and_a_fresh_machine_resumes_it(tmp_path):
    import shutil

    c = make(tmp_path, "cap", commit_cap_mb=1.5, ema_decay=0.9)
    p = work(c, evaluate=False, max_slices=1, log=lambda *_: None)
    assert p["committed_state"] == {"optimizer": False, "dtype": "float16"}
    assert c.commit_bytes() <= 1.5 * 2**20 and not list((c.state / "checkpoint_last").glob("optimizer*"))
    w = load_file(str(c.state / "checkpoint_ema" / "model.safetensors"))
    assert all(v.dtype == torch.float16 for v in w.values() if v.is_floating_point())
    shutil.rmtree(c.data / "run")  # a fresh machine: only the committed campaign (and the play data) is there
    p = work(c, evaluate=False, log=lambda *_: None)
    assert p["status"] == "finished" and p["samples_seen"] == 48
    from defwam.campaign import deployed

    assert deployed(c.state).name == "checkpoint_ema"


def test_adopt_makes_a_run_trained_elsewhere_the_first_segment_and_resume_continues_it(tmp_path):
    from defwam.campaign import adopt

    src = make(tmp_path, "src", augment=True, ema_decay=0.9, samples={"history_dropout": 0.3})
    work(src, evaluate=False, max_slices=1, log=lambda *_: None)  # 24 samples at batch 4: "the GPU run"
    run = src.run_dir
    over = {k: v for k, v in SMALL.items() if k not in ("model",)}
    c = Campaign("adopted", tmp_path)
    p = adopt(c, run, over, log=lambda *_: None)
    assert p["samples_seen"] == 24 and p["step"] == 6 and p["status"] == "stopped"
    seg = p["segments"][0]
    assert seg["batch_size"] == 4 and seg["device"] == "cpu" and seg["adopted_from"] == str(run)
    cfg = c.config()  # the recipe is the run's: augmentation, EMA, sample settings, model
    assert cfg.augment and cfg.ema_decay == 0.9 and cfg.dataset_kwargs()["history_dropout"] == 0.3
    assert cfg.model_config().to_dict() == src.config().model_config().to_dict()
    w_run = load_file(str(run / "checkpoint_last" / "model.safetensors"))
    assert all(torch.equal(w_run[k], weights(c)[k]) for k in w_run)
    assert (c.state / "checkpoint_ema" / "config.json").is_file()
    # resumed at another batch size: a second segment that carries the sample count on
    q = work(c, batch_size=8, evaluate=False, log=lambda *_: None)
    assert q["status"] == "finished" and q["samples_seen"] == 48
    assert [g["batch_size"] for g in q["segments"]] == [4, 8] and q["segments"][1]["start_samples"] == 24
    assert any(not torch.equal(w_run[k], weights(c)[k]) for k in w_run)
    # refusals: an existing campaign, a folder without a checkpoint, a run past the target
    with pytest.raises(ValueError, match="exists"):
        adopt(c, run, over, log=lambda *_: None)
    with pytest.raises(FileNotFoundError, match="checkpoint_last"):
        adopt(Campaign("nothing", tmp_path), tmp_path / "nope", over, log=lambda *_: None)
    with pytest.raises(ValueError, match="target_samples"):
        adopt(Campaign("small", tmp_path), run, {**over, "target_samples": 24}, log=lambda *_: None)
    assert not Campaign("small", tmp_path).exists()


def test_eval_and_ship_can_choose_the_last_weights_over_the_ema(tmp_path):
    from defwam.campaign import _weights_of, evaluate_checkpoint, ship, weights_dir

    c = make(tmp_path, "w", target_samples=24, eval_every_samples=24, ema_decay=0.9)
    work(c, evaluate=False, log=lambda *_: None)
    assert _weights_of(c.state / "checkpoint_ema") == "ema" and _weights_of(c.state / "checkpoint_last") == "last"
    ev = evaluate_checkpoint(c, weights_dir(c.state, "last"), 24)
    assert ev["weights"] == "last" and c.evals()[-1]["weights"] == "last"
    target = tmp_path / "static" / "checkpoints" / "rope"
    out = ship(c, log=lambda *_: None, weights="last")  # the "last" row above is reused, not re-evaluated
    assert out["shipped"] and len(c.evals()) == 1
    shipped = load_file(str(target / "model.safetensors"))
    last = load_file(str(c.state / "checkpoint_last" / "model.safetensors"))
    ema = load_file(str(c.state / "checkpoint_ema" / "model.safetensors"))
    assert all(torch.equal(shipped[k], last[k]) for k in last) and any(not torch.equal(last[k], ema[k]) for k in last)
    assert json.loads((target / "config.json").read_text())["campaign"]["weights"] == "last"
    ship(c, log=lambda *_: None, force=True)  # the deployed (EMA) weights have no row at this step: evaluated first
    assert [e["weights"] for e in c.evals()] == ["last", "ema"]
    with pytest.raises(ValueError, match="weights"):
        weights_dir(c.state, "best")


def test_eval_marks_are_hit_where_the_batch_does_not_divide_them():
    """rope-hang-80 (batch 64, every 250,000) never evaluated: slices stop at 250,048, not 250,000. The rule: the
    first state past each mark, once; a mark passed while stopped is evaluated at the next slice's end."""
    from defwam.campaign import eval_due

    every = 250_000
    assert not eval_due(249_984, every, [])
    assert eval_due(250_048, every, [])  # batch 64: the first step past the mark
    assert not eval_due(256_000, every, [250_048])  # the same mark, later: once
    assert eval_due(329_600, every, [])  # a mark passed without an evaluation: caught up
    assert not eval_due(400_000, every, [329_600])
    assert eval_due(500_032, every, [250_048]) and eval_due(500_000, every, [250_000])
    assert eval_due(100_000, 100_000, []) and not eval_due(100_000, 100_000, [100_000])  # exact marks as before
