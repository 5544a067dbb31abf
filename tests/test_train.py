"""`defwam train`: overfitting (synthetic and real PlayDataset samples), exact resumption, CLI outputs, augmentation."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from defwam.model import DefWAMConfig, load_checkpoint
from defwam.train import TrainConfig, augment_batch, lr_at, train

from test_model_defwam import collate, rope_samples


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


def _rows(out):
    with open(out / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(model=DefWAMConfig(preset="tiny", horizon=4), steps=100, batch_size=6, lr=3e-3, warmup_steps=10,
                val_every=50, log_every=5, augment=False, progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


def test_tiny_model_overfits_synthetic_samples(tmp_path):
    ds = ListDataset(rope_samples(6, seed=11))
    _, summary = train(tiny_cfg(), ds, ds, tmp_path / "run")
    rows = _rows(tmp_path / "run")
    first, last = float(rows[0]["loss"]), float(rows[-1]["loss"])
    assert last < first / 10, (first, last)
    assert summary["val"]["loss"] < first / 10
    assert summary["val"]["robot_l2"] < 0.005  # metres, mean over h and points


def _write_play_episodes(root, n_eps=3, T=14, n_r=24, n_s=48, seed=0):
    """Episodes through defwam.data's storage: a gripper box moves to the rope, drags a stretch of it, lets go."""
    from defwam.data import storage
    from defwam.data.storage import EpisodeData

    rng = np.random.default_rng(seed)
    root = storage.ensure_root(root)
    for e in range(n_eps):
        s = np.linspace(-0.15, 0.15, n_s)
        ang = rng.uniform(0, np.pi)
        rope0 = np.stack([0.5 + s * np.cos(ang), s * np.sin(ang), np.full(n_s, 0.01)], 1)
        k = rng.integers(8, n_s - 8)
        box = rng.uniform(-0.5, 0.5, (n_r, 3)) * np.array([0.02, 0.06, 0.04])
        v = np.array([*rng.uniform(-0.02, 0.02, 2), 0.0])
        att = (np.linalg.norm(rope0[:, :2] - rope0[k, :2], axis=1) < 0.05)[:, None]
        robot, scene = [], []
        pos = rope0[k] + np.array([0.0, 0.0, 0.08])
        rope = rope0.copy()
        for t in range(T):
            if t < 4:  # descend
                pos = pos + np.array([0.0, 0.0, -0.015])
            elif t < 11:  # drag
                pos = pos + v
                rope = rope + att * v
            else:  # lift off
                pos = pos + np.array([0.0, 0.0, 0.02])
            robot.append(pos + box)
            scene.append(rope.copy())
        robot, scene = np.asarray(robot, np.float32), np.asarray(scene, np.float32)
        ep = EpisodeData(joints=np.zeros((T, 8), np.float32), grasp=np.zeros(T, bool),
                         action_joints=np.zeros((T - 1, 8), np.float32), action_grasp=np.zeros(T - 1, bool),
                         robot_points=robot, scene_points=scene, visible=np.ones((T, n_s), bool),
                         obstacle_points=np.zeros((0, 3), np.float32), held=np.zeros((T, n_s), bool),
                         phase=np.zeros(T - 1, np.int8), attrs={"seed": seed + e, "task": "rope"})
        storage.write_episode(root, e, ep)
    storage.write_meta(root, {"task": "rope", "note": "test episodes"})
    return root


@pytest.fixture(scope="module")
def sim_rope_dataset(tmp_path_factory):
    """Real play data: 2 rope episodes of 40 steps from the simulator through defwam.data (~5 s)."""
    from defwam.data.generate import DatagenConfig, generate

    out = tmp_path_factory.mktemp("simrope") / "ds"
    res = generate(DatagenConfig(task="rope", episodes=2, out=str(out), seed=3, steps=40, batch=2,
                                 env_overrides={"robot_num_points": 64}), progress=False)
    assert res["written"] == 2
    return out


def test_tiny_model_overfits_real_play_dataset_samples(sim_rope_dataset, tmp_path):
    from defwam.data import PlayDataset

    ds = PlayDataset(sim_rope_dataset, "all", horizon=4, num_scene_points=40, num_goal_points=40, seed=0)
    # a handful of real samples, preferring ones where the rope moves (grasp / drag phases)
    motion = [float(ds[i]["scene_flow"].abs().max()) for i in range(len(ds))]
    moving = [i for i in np.argsort(motion)[::-1][:12].tolist()]
    idx = sorted(moving[::3] + [0, len(ds) // 2])[:6]
    items = ListDataset([ds[i] for i in idx])
    assert items[0]["robot_hist"].shape == (2, 64, 3) and items[0]["scene_flow"].shape == (4, 40, 3)
    assert max(float(it["scene_flow"].abs().max()) for it in items.items) > 0.02  # the rope really moves
    _, summary = train(tiny_cfg(steps=100), items, items, tmp_path / "run")
    rows = _rows(tmp_path / "run")
    first, last = float(rows[0]["loss"]), float(rows[-1]["loss"])
    assert last < first / 10, (first, last)
    assert summary["val"]["loss_scene"] < float(rows[0]["loss_scene"]) / 5


def test_resume_continues_and_equals_uninterrupted(tmp_path):
    ds = ListDataset(rope_samples(5, seed=2))
    model_cfg = DefWAMConfig(preset="tiny", horizon=4, drop_path=0.2)  # drop path + order shuffles use the RNG
    cfg = tiny_cfg(model=model_cfg, steps=6, batch_size=3, val_every=0, log_every=1, ckpt_every=0, augment=True,
                   tensorboard=True)
    train(cfg, ds, ds, tmp_path / "full")
    train(cfg, ds, ds, tmp_path / "split", stop_after=3)
    ck = json.loads((tmp_path / "split" / "checkpoint_last" / "config.json").read_text())
    assert ck["step"] == 3
    _, summary = train(cfg, ds, ds, tmp_path / "split", resume=True)
    assert summary["step"] == 6
    assert [int(r["step"]) for r in _rows(tmp_path / "split")] == [1, 2, 3, 4, 5, 6]
    wa = load_file(str(tmp_path / "full" / "checkpoint_last" / "model.safetensors"))
    wb = load_file(str(tmp_path / "split" / "checkpoint_last" / "model.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    oa = load_file(str(tmp_path / "full" / "checkpoint_last" / "optimizer.safetensors"))
    ob = load_file(str(tmp_path / "split" / "checkpoint_last" / "optimizer.safetensors"))
    assert all(torch.equal(oa[k], ob[k]) for k in oa)
    # negative control: resuming without the saved RNG state (drop path, order shuffles) ends elsewhere
    train(cfg, ds, ds, tmp_path / "nornd", stop_after=3)
    (tmp_path / "nornd" / "checkpoint_last" / "rng.safetensors").unlink()
    train(cfg, ds, ds, tmp_path / "nornd", resume=True)
    wc = load_file(str(tmp_path / "nornd" / "checkpoint_last" / "model.safetensors"))
    assert any(not torch.equal(wa[k], wc[k]) for k in wa)
    assert list((tmp_path / "split" / "tb").iterdir())


def test_cli_train_writes_logs_plot_and_checkpoints(tmp_path):
    from defwam.cli import main

    root = _write_play_episodes(tmp_path / "ds", n_eps=3, T=12)
    out = tmp_path / "out"
    rc = main(["train", "--data", str(root), "--out", str(out), "--preset", "tiny", "--steps", "4", "--batch-size", "2",
               "--horizon", "4", "--val-every", "2", "--log-every", "1", "--no-progress", "--num-scene-points", "32"])
    assert rc == 0
    assert (out / "curves.png").stat().st_size > 1000
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())
    rows = _rows(out)
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4] and rows[1]["val_loss"] != "" and rows[0]["val_loss"] == ""
    info = json.loads((out / "checkpoint_last" / "config.json").read_text())
    assert info["step"] == 4 and info["model_config"]["preset"] == "tiny" and info["data_config"]["num_scene_points"] == 32
    assert info["train_config"]["batch_size"] == 2 and info["code_version"]
    for f in ("model.safetensors", "optimizer.safetensors", "optimizer.json", "rng.safetensors"):
        assert (out / "checkpoint_last" / f).is_file()
    model, _ = load_checkpoint(out / "checkpoint_best")
    assert model.cfg.horizon == 4
    # resume with more steps continues the count
    rc = main(["train", "--data", str(root), "--out", str(out), "--preset", "tiny", "--steps", "6", "--batch-size", "2",
               "--horizon", "4", "--val-every", "100", "--log-every", "1", "--no-progress", "--num-scene-points", "32",
               "--resume"])
    assert rc == 0 and [int(r["step"]) for r in _rows(out)] == [1, 2, 3, 4, 5, 6]
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(out), "--no-progress"]) == 2


def test_augmentation_is_a_rigid_z_rotation_of_the_whole_sample():
    b = collate(rope_samples(3, seed=8))
    a = augment_batch(b, seed=0, step=5, rot_max_deg=180, translate_max=0.05, center_xy=(0.5, 0.0))
    a2 = augment_batch(b, seed=0, step=5, rot_max_deg=180, translate_max=0.05, center_xy=(0.5, 0.0))
    assert all(torch.equal(a[k], a2[k]) for k in a)  # a pure function of (seed, step)
    assert not torch.allclose(a["robot_hist"], b["robot_hist"])
    for k in ("robot_hist", "scene_hist", "goal"):
        torch.testing.assert_close(a[k][..., 2], b[k][..., 2])  # z (the table plane) untouched
    # future positions transform like positions: aug(P_t + flow) == aug(P_t) + aug(flow)
    fut = dict(b, robot_hist=b["robot_hist"][:, 1:2] + b["robot_flow"])
    fa = augment_batch(fut, seed=0, step=5, rot_max_deg=180, translate_max=0.05, center_xy=(0.5, 0.0))
    torch.testing.assert_close(fa["robot_hist"], a["robot_hist"][:, 1:2] + a["robot_flow"], rtol=1e-5, atol=1e-6)
    # distances between robot, scene and goal points are preserved (rigid)
    d0 = torch.cdist(b["robot_hist"][:, 1], b["goal"])
    d1 = torch.cdist(a["robot_hist"][:, 1], a["goal"])
    torch.testing.assert_close(d1, d0, rtol=1e-5, atol=1e-5)


def test_lr_schedule_and_config_validation():
    cfg = tiny_cfg(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1)
    assert lr_at(0, cfg) == pytest.approx(0.1) and lr_at(9, cfg) == pytest.approx(1.0)
    assert lr_at(55, cfg) == pytest.approx(0.1 + 0.45 * (1 + math.cos(math.pi * 0.5)))
    assert lr_at(100, cfg) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="batch_size"):
        tiny_cfg(batch_size=0)
    with pytest.raises(ValueError, match="device"):
        tiny_cfg(device="tpu")
    back = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back.to_dict() == cfg.to_dict()


def test_time_paced_schedule():
    """schedule_seconds: the cosine's progress is the larger of the step's and the wall time's, so a run that
    gets slower than planned still ends at the floor by its deadline; without it time is ignored."""
    cfg = tiny_cfg(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1, schedule_seconds=60.0)
    assert lr_at(5, cfg, elapsed=59.0) == pytest.approx(0.6)  # warm-up stays step-based
    assert lr_at(20, cfg, elapsed=30.0) == pytest.approx(0.1 + 0.45 * (1 + math.cos(math.pi * 0.5)))  # time leads
    assert lr_at(20, cfg, elapsed=60.0) == pytest.approx(0.1) and lr_at(20, cfg, elapsed=600.0) == pytest.approx(0.1)
    assert lr_at(55, cfg, elapsed=1.0) == pytest.approx(lr_at(55, tiny_cfg(steps=100, warmup_steps=10, lr=1.0,
                                                                              min_lr_ratio=0.1)))  # steps lead
    off = tiny_cfg(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1)
    assert lr_at(20, off, elapsed=1e6) == pytest.approx(lr_at(20, off))
    with pytest.raises(ValueError, match="schedule_seconds"):
        tiny_cfg(schedule_seconds=-1.0)


class _EpochEcho:
    """A dataset whose items report the subsampling epoch they were drawn under."""

    def __init__(self, n):
        self.n, self.epoch = n, 0

    def __len__(self):
        return self.n

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __getitem__(self, i):
        import torch

        return {"epoch": torch.tensor(self.epoch), "i": torch.tensor(i)}


def test_dataloader_workers_follow_the_subsampling_epoch():
    """With num_workers > 0 each worker holds a copy of the dataset: the epoch must travel with the index."""
    from torch.utils.data import DataLoader

    from defwam.train import StepBatchSampler, _EpochItems

    n, b, steps = 6, 4, 6  # 24 items = 4 epochs
    sampler = StepBatchSampler(n, b, seed=0, start_step=0, end_step=steps)
    sampler.with_epoch = True
    loader = DataLoader(_EpochItems(_EpochEcho(n)), batch_sampler=sampler, num_workers=2)
    got = [(int(e), int(i)) for batch in loader for e, i in zip(batch["epoch"], batch["i"])]
    assert [e for e, _ in got] == [pos // n for pos in range(steps * b)]
    for epoch in range(4):  # each epoch is a permutation of all samples
        assert sorted(i for e, i in got if e == epoch) == list(range(n))


def test_cli_mode_finetune_changes_only_the_classifier_and_pad_end_reaches_the_data(tmp_path):
    """`defwam train --mode-finetune-steps N` runs the classifier-only stage after the last step: the same run
    without it has the same weights except ``mode_head``'s; ``--pad-end`` reaches the dataset config."""
    from safetensors.torch import load_file

    from defwam.cli import main

    root = _write_play_episodes(tmp_path / "ds", n_eps=3, T=12)
    common = ["--data", str(root), "--preset", "tiny", "--steps", "4", "--batch-size", "2", "--horizon", "4",
              "--val-every", "100", "--no-progress", "--num-scene-points", "32", "--head", "wta", "--num-modes", "2"]
    assert main(["train", "--out", str(tmp_path / "a"), *common]) == 0
    assert main(["train", "--out", str(tmp_path / "b"), *common, "--mode-finetune-steps", "3"]) == 0
    assert main(["train", "--out", str(tmp_path / "c"), *common, "--pad-end"]) == 0
    a = load_file(str(tmp_path / "a" / "checkpoint_last" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "checkpoint_last" / "model.safetensors"))
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith("mode_head.") for k in changed), changed
    info = json.loads((tmp_path / "b" / "checkpoint_last" / "config.json").read_text())
    assert info["mode_finetune"]["steps"] == 3 and info["train_config"]["mode_finetune_steps"] == 3
    pad = lambda run: json.loads((tmp_path / run / "checkpoint_last" / "config.json").read_text())["data_config"]["pad_end"]  # noqa: E731
    assert pad("c") is True and pad("a") is False


def test_stop_check_checkpoints_where_it_stops_and_resume_matches(tmp_path):
    ds = ListDataset(rope_samples(5, seed=3))
    cfg = tiny_cfg(steps=6, batch_size=3, val_every=0, log_every=1, ckpt_every=0)
    train(cfg, ds, None, tmp_path / "full")
    asked = []
    _, s = train(cfg, ds, None, tmp_path / "cut", stop_check=lambda step: asked.append(step) or step >= 2)
    assert s["step"] == 2 and asked == [1, 2]  # asked after every step, stopped at the first True
    assert json.loads((tmp_path / "cut" / "checkpoint_last" / "config.json").read_text())["step"] == 2
    _, s = train(cfg, ds, None, tmp_path / "cut", resume=True)
    assert s["step"] == 6
    wa = load_file(str(tmp_path / "full" / "checkpoint_last" / "model.safetensors"))
    wb = load_file(str(tmp_path / "cut" / "checkpoint_last" / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_ema_weights_are_the_average_saved_beside_the_model_and_resume_exactly(tmp_path):
    ds = ListDataset(rope_samples(5, seed=4))
    cfg = tiny_cfg(steps=6, batch_size=3, val_every=0, log_every=1, ckpt_every=0, ema_decay=0.9)
    train(cfg, ds, None, tmp_path / "full")
    train(cfg, ds, None, tmp_path / "cut", stop_after=3)
    train(cfg, ds, None, tmp_path / "cut", resume=True)
    ea = load_file(str(tmp_path / "full" / "checkpoint_ema" / "model.safetensors"))
    eb = load_file(str(tmp_path / "cut" / "checkpoint_ema" / "model.safetensors"))
    wa = load_file(str(tmp_path / "full" / "checkpoint_last" / "model.safetensors"))
    assert all(torch.equal(ea[k], eb[k]) for k in ea)  # resumed average == uninterrupted average
    assert any(not torch.equal(ea[k], wa[k]) for k in ea)  # and it is not the last weights
    model, info = load_checkpoint(tmp_path / "full" / "checkpoint_ema")  # a complete, loadable checkpoint
    assert info["ema_decay"] == 0.9 and info["step"] == 6
    # one step: decay_0 = min(0.9, 1/10) = 0.1, so the average is 0.1 * initial + 0.9 * weights after the step
    one = tiny_cfg(steps=1, batch_size=3, val_every=0, ckpt_every=0, ema_decay=0.9)
    train(one, ds, None, tmp_path / "one")
    torch.manual_seed(one.seed)
    from defwam.model import DefWAM

    init = DefWAM(one.model).state_dict()
    e1 = load_file(str(tmp_path / "one" / "checkpoint_ema" / "model.safetensors"))
    w1 = load_file(str(tmp_path / "one" / "checkpoint_last" / "model.safetensors"))
    assert all(torch.allclose(e1[k], 0.1 * init[k] + 0.9 * w1[k], atol=1e-6) for k in e1)
    with pytest.raises(ValueError, match="ema_decay"):
        tiny_cfg(ema_decay=1.0)
