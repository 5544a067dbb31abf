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
    pooled = out["pooled"]["wta"]
    both = runs["wta_s0"]["final_over_init"] + runs["wta_s1"]["final_over_init"]
    assert abs(out["overfit_final_over_init_median_wta"] - float(np.median(both))) < 2e-3  # lists are rounded
    assert pooled["runs"] == ["wta_s0", "wta_s1"]
    assert abs(pooled["goal_swap_sensitivity"] - np.mean([runs[t]["goal_swap_sensitivity"] for t in runs])) < 1e-9
