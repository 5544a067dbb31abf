"""bench/learn.py end to end at smoke size: data, one model per training seed trained in parallel processes,
closed loop + probes per model, and the pooled headline figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_learn_bench_trains_seeds_in_parallel_and_pools_them(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(ROOT / "bench" / "learn.py"), "--quick", "--heads", "wta", "--seeds", "0,1",
           "--steps", "20", "--workdir", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    runs = out["heads"]
    assert set(runs) == {"wta_s0", "wta_s1"} and [runs[t]["seed"] for t in ("wta_s0", "wta_s1")] == [0, 1]
    for t in runs:  # each seed trained in its own process into its own run directory
        assert (tmp_path / f"run_{t}" / "checkpoint_last" / "model.safetensors").exists()
        assert len(runs[t]["final_over_init"]) == 2 and runs[t]["train_s"] > 0
        # the recorded episodes close on a bead lying on the table: fingertips ~0.5 cm above it
        assert all(0.0 < z < 2.0 for z in runs[t]["data_close_z_cm"]), runs[t]["data_close_z_cm"]
        loop = [z for z in runs[t]["close_z_cm"] if z is not None]
        err = runs[t]["close_height_abs_err_cm"]
        assert (err is None) == (not loop)
        if loop:
            want = np.mean([abs(a - b) for a, b in zip(runs[t]["close_z_cm"], runs[t]["data_close_z_cm"]) if a is not None])
            assert abs(err - want) < 0.01  # per-pair lists are rounded to 0.01 cm
    pooled = out["pooled"]["wta"]
    both = runs["wta_s0"]["final_over_init"] + runs["wta_s1"]["final_over_init"]
    assert abs(out["overfit_final_over_init_median_wta"] - float(np.median(both))) < 2e-3  # lists are rounded
    assert pooled["runs"] == ["wta_s0", "wta_s1"]
    assert abs(pooled["goal_swap_sensitivity"] - np.mean([runs[t]["goal_swap_sensitivity"] for t in runs])) < 1e-9


def test_first_close_height():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_learn", ROOT / "bench" / "learn.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pts = np.zeros((5, 4, 3))
    pts[..., 2] = np.array([0.09, 0.05, 0.02, 0.01, 0.01])[:, None] + np.arange(4) * 0.01  # lowest point first
    assert mod.first_close_height(pts, [False, False, True, True]) == 0.02  # the frame the close is issued from
    assert mod.first_close_height(pts, [True, False, False, False]) == 0.09
    assert mod.first_close_height(pts, np.zeros(4, bool)) is None


def test_scale_bench_reports_heldout_and_training_pairs(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(ROOT / "bench" / "scale.py"), "--quick", "--workdir", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["headline"] == "wta_ema" and set(out["runs"]) == {"wta", "wta_ema"}  # the deployed (EMA) weights
    assert isinstance(out["targets_met"], bool)
    run = out["runs"]["wta_ema"]
    assert out["samples_seen"] == run["steps_done"] * out["settings"]["batch"] > 0
    assert len(run["heldout_pairs"]) == 2 and len(run["train_pairs"]) == 2
    ratios = [q["final_over_init"] for q in run["heldout_pairs"]]
    assert abs(out["heldout_final_over_init_median"] - float(np.median(ratios))) < 2e-3
    assert abs(out["heldout_first30_median"] - float(np.median(ratios[:30]))) < 2e-3  # the 30-pair set
    assert sum(run["heldout_failure_classes"].values()) == 2
    assert all(q["failure_class"] in ("no_grasp", "held", "released") for q in run["heldout_pairs"])
    # re-evaluating the saved checkpoint gives the same closed loop (deterministic policy and simulator)
    ck = tmp_path / "run_wta" / "checkpoint_last"
    p2 = subprocess.run(cmd + ["--phase", "eval", "--checkpoint", str(ck)], capture_output=True, text=True, env=env,
                        timeout=600)
    assert p2.returncode == 0, p2.stderr[-2000:]
    again = json.loads(p2.stdout.strip().splitlines()[-1])
    assert again["runs"]["run_wta"]["heldout_pairs"] == out["runs"]["wta"]["heldout_pairs"]


def test_scale_bench_auto_steps_sizes_the_schedule_from_a_speed_probe(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(ROOT / "bench" / "scale.py"), "--quick", "--workdir", str(tmp_path), "--phase", "train",
           "--auto-steps", "--probe-seconds", "2", "--train-minutes", "0.12"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    import re

    m = re.search(r"auto-steps: (\d+) probe steps at ([0-9.]+) steps/s -> --steps (\d+)", p.stdout)
    assert m and int(m.group(1)) > 0 and float(m.group(2)) > 0, p.stdout[-1000:]
    n = int(m.group(3))
    assert n != 40  # not --quick's fixed 40 steps: the probe chose it
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert 0 < out["steps_done"] <= n
    info = json.loads((tmp_path / "run_wta" / "checkpoint_last" / "config.json").read_text())
    assert info["train_config"]["steps"] == n  # the cosine spans the chosen steps
    assert not (tmp_path / "probe_wta").exists()  # the probe's throwaway run is gone
