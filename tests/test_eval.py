"""Evaluation harness: aggregation, tables, plots; end-to-end trials with a real tiny model in the real sim."""

import csv
import json

import numpy as np
import pytest

from defwam.eval import plots
from defwam.eval.harness import COLUMNS, EvalConfig, results_markdown, summarize


def _rows():
    rows = []
    for i, (init, fin, succ) in enumerate([(0.10, 0.02, 1), (0.20, 0.04, 0), (0.30, 0.06, 1), (0.40, 0.08, 1)]):
        rows.append({"trial": i, "init_l2": init, "final_l2": fin, "init_chamfer": init / 2, "chamfer": fin / 2,
                     "chamfer_sum": fin, "emd": fin * 1.5, "hausdorff": fin * 3, "hausdorff_sum": fin * 5,
                     "iou": 0.5 + 0.1 * i, "success": succ, "steps": 10 * (i + 1), "fallbacks": i,
                     "policy_step_ms": 30.0, "start_mismatch": 0.0})
    return rows


def test_summarize_known_numbers():
    s = summarize(_rows(), "rope-hang")
    assert s["trials"] == 4
    assert s["final_l2"]["mean"] == pytest.approx(0.05)
    assert s["final_l2"]["std"] == pytest.approx(np.std([0.02, 0.04, 0.06, 0.08]))
    assert s["init_l2"]["median"] == pytest.approx(0.25)
    assert s["iou"]["mean"] == pytest.approx(0.65)
    assert s["success_rate"] == pytest.approx(0.75) and s["successes"] == 3
    md = results_markdown(s)
    assert "success rate: 75.0%" in md and "(3/4)" in md
    assert "0.0500 ± 0.0224" in md                                    # final L2 mean ± std (metres)
    rows = _rows()
    for r in rows:
        r["success"] = ""
    g = summarize(rows, "granular")
    assert "success_rate" not in g
    mdg = results_markdown(g)
    # granular table is x1e2 (Table I units): Chamfer mean 0.025 m -> 2.50; IoU 65.00 %
    assert "2.50 ±" in mdg and "65.00 ±" in mdg


def test_plots_write_pngs(tmp_path):
    p = plots.box_plot({"Init L2": [0.1, 0.2, 0.3], "DefWAM": [0.01, 0.03, np.nan]}, tmp_path / "b.png")
    assert p.exists() and p.stat().st_size > 2000
    rng = np.random.default_rng(0)
    rec = {"scene_points": rng.normal(size=(7, 30, 3)) * 0.05, "robot_points": rng.normal(size=(7, 50, 3)) * 0.05,
           "goal": rng.normal(size=(30, 3)) * 0.05, "goal_distance": np.linspace(0.1, 0.02, 7)}
    f = plots.filmstrip([rec, rec], tmp_path / "f.png", num_frames=4, labels=["a", "b"])
    from PIL import Image

    im = Image.open(f)
    assert im.size[0] > im.size[1] > 100                              # 2 rows x 4 frames
    with pytest.raises(ValueError):
        plots.filmstrip([], tmp_path / "g.png")


def test_eval_config_validation():
    with pytest.raises(ValueError):
        EvalConfig(task="cloth")
    with pytest.raises(ValueError):
        EvalConfig(trials=0)
    with pytest.raises(ValueError):
        EvalConfig(val_fraction=1.5)
    assert "final_l2" in COLUMNS and "success" in COLUMNS


@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory):
    """A 3-episode rope play dataset (real simulator + scripted play) and a tiny random-init checkpoint."""
    import torch

    from defwam.data.generate import DatagenConfig, generate
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint

    root = tmp_path_factory.mktemp("evalsetup")
    generate(DatagenConfig(task="rope", episodes=3, steps=10, out=str(root / "data"), batch=3), progress=False)
    torch.manual_seed(0)
    save_checkpoint(root / "ckpt", DefWAM(DefWAMConfig(preset="tiny", horizon=4)),
                    extra={"data_config": {"val_fraction": 0.34, "split_seed": 0}})
    return root


def test_defwam_eval_end_to_end(tiny_setup, tmp_path, capsys):
    from defwam.cli import main
    from defwam.data import goals_from_dataset
    from defwam.rollout import RolloutRecord

    out = tmp_path / "eval"
    rc = main(["eval", "--task", "rope", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"),
               "--trials", "2", "--max-steps", "3", "--out", str(out), "--no-progress", "--filmstrip-trials", "2"])
    assert rc == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["trials"] == 2 and last["held_out_pairs"] == 1
    for name in ("trials.csv", "results.md", "summary.json", "box_l2.png", "filmstrip.png"):
        assert (out / name).exists(), name
    with open(out / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and list(rows[0]) == COLUMNS
    val = goals_from_dataset(tiny_setup / "data", split="val", val_fraction=0.34)
    assert len(val) == 1
    for i, r in enumerate(rows):
        assert int(r["episode_id"]) == val[0].episode_id and int(r["policy_seed"]) == i
        assert float(r["start_mismatch"]) < 1e-6                      # start restored exactly from the data
        assert float(r["init_l2"]) == pytest.approx(val[0].init_l2, rel=1e-4, abs=1e-6)
        rec = RolloutRecord.load(out / "records" / f"trial_{i:03d}")
        assert np.array_equal(rec["goal"], val[0].goal_points)       # the held-out goal
        assert np.allclose(rec["scene_points"][0], val[0].start_scene_points, atol=1e-6)
        assert float(r["final_l2"]) == pytest.approx(rec.summary["final_metrics"]["l2"], rel=1e-5)
    md = (out / "results.md").read_text()
    assert "Init L2" in md and "2 trials" in md
    png = plots.box_plot_from_csvs({"DefWAM": out / "trials.csv", "again": out / "trials.csv"}, tmp_path / "cmp.png")
    assert png.stat().st_size > 2000
    # batched trials (E = 2 per batch, 3 trials -> one padded batch) give the same trial 0 as the sequential run
    outb = tmp_path / "evalb"
    assert main(["eval", "--task", "rope", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"),
                 "--trials", "3", "--batch", "2", "--max-steps", "3", "--out", str(outb), "--no-progress"]) == 0
    capsys.readouterr()
    with open(outb / "trials.csv") as f:
        rows_b = list(csv.DictReader(f))
    assert [int(r["trial"]) for r in rows_b] == [0, 1, 2] and [int(r["policy_seed"]) for r in rows_b] == [0, 0, 2]
    assert all(float(r["start_mismatch"]) < 1e-6 for r in rows_b)
    assert float(rows_b[0]["final_l2"]) == pytest.approx(float(rows[0]["final_l2"]), rel=1e-3, abs=1e-5)
    rb = RolloutRecord.load(outb / "records" / "trial_001")
    assert rb.summary["timings"]["num_envs"] == 2 and rb.num_steps == 3
    # the dataset must match the task
    assert main(["eval", "--task", "granular", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"),
                 "--trials", "1", "--out", str(tmp_path / "g"), "--no-progress"]) == 2


def test_rope_hang_pairs_keep_only_hung_goals():
    from defwam.eval.harness import TrialSpec, select_specs
    from defwam.tasks import find_peg
    from defwam.tasks import make_env

    from test_policy import _draped

    env = make_env("rope-hang")
    env.reset(21)
    peg = find_peg(env.obstacles)
    a, _, n = peg.frame()
    hung = _draped(peg)
    # _draped builds the drape in the x-z plane; rotate it into the peg's frame (side n, up z)
    rel = hung - peg.center
    hung = peg.center + rel[:, :1] * n + rel[:, 2:3] * np.array([0, 0, 1.0])
    flat = hung.copy()
    flat[:, 2] = 0.005
    specs = [TrialSpec(0, 21, None, flat.astype(np.float32)), TrialSpec(1, 21, None, hung.astype(np.float32)),
             TrialSpec(2, 21, None, hung.astype(np.float32))]
    kept = select_specs(env, specs, EvalConfig(task="rope-hang"))
    assert [s.episode_id for s in kept] == [1, 2]
    assert [s.episode_id for s in select_specs(env, specs, EvalConfig(task="rope-hang", pairs=1))] == [1]
    assert len(select_specs(env, specs, EvalConfig(task="rope-hang", hung_goals_only=False))) == 3
    with pytest.raises(ValueError, match="hung rope"):
        select_specs(env, specs[:1], EvalConfig(task="rope-hang"))
