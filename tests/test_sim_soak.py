"""Simulator soak (issue 16), the short version of ``bench/sim_soak.py``: seeded random-action episodes (random
IK waypoints down into the scene + joint noise + random grasps) on the real simulators; no NaN, no particle
leaving its bounds. 50 episodes for each rope task; granular (MLS-MPM, ~100x costlier per frame on CPU) 10."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("sim_soak", Path(__file__).resolve().parent.parent / "bench" / "sim_soak.py")
sim_soak = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sim_soak)


@pytest.mark.parametrize("task,episodes,steps", [("rope", 50, 10), ("rope-hang", 50, 10), ("granular", 10, 5)])
def test_random_action_soak(task, episodes, steps):
    r = sim_soak.soak(task, episodes, steps=steps, batch=50, seed=1234)
    assert r["episodes"] == episodes and r["frames"] == episodes * steps
    assert r["bad_nan"] == 0 and r["bad_bounds"] == 0, r
    assert r["max_speed_m_s"] > 0.05, r  # the robot really touched the scene
