"""The shipped rope checkpoint does the task it is trained for: from a held-out play pair's start (never trained
on) it brings the rope toward that pair's goal, through the same service path as the inspector's "Open demo"."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "static" / "checkpoints" / "rope"

pytestmark = pytest.mark.skipif(not (CKPT / "config.json").is_file(), reason="needs the shipped rope checkpoint")


def test_shipped_rope_model_reproduces_the_held_out_demo_pair(tmp_path):
    from app.demo import DEMOS, generate
    from app.service import Service

    torch.set_num_threads(1)
    spec = next(d for d in DEMOS if d["id"] == "demo-rope-play")
    svc = Service(tmp_path / "sessions", ROOT / "static" / "checkpoints", device="cpu", torch_threads=1)
    try:
        made = generate(svc, tasks=["rope"], max_steps=60, log=lambda *_: None)
        assert "demo-rope-play" in made
        m = svc.get_session("demo-rope-play")
        goal = svc.session_arrays("demo-rope-play")["goal"]
        assert np.allclose(goal, np.load(ROOT / spec["goal_file"]), atol=1e-6) and m["goal_name"] == "held-out play goal"
        (r,) = m["rollouts"]
        met = r["metrics"]
        # the shipped model (RESULTS.md: median 0.51 over 30 held-out pairs) ends this pair at ~0.37 of its start
        assert met["final_distance"] < 0.5 * met["initial_distance"], met
        assert "held-out play pairs" in m["notes"]
    finally:
        svc.shutdown()
