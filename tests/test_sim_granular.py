"""MLS-MPM sand (real Warp kernels on CPU) with a kinematic paddle driven directly."""

from __future__ import annotations

import numpy as np

from defwam.sim.config import GranularConfig
from defwam.sim.granular import GranularSim
from defwam.sim.obstacles import Obstacle
from defwam.sim.scenes import random_sand

IDQ = np.array([0.0, 0.0, 0.0, 1.0])


def _occupied_cells(x: np.ndarray, h: float) -> int:
    return len(np.unique(np.floor(x / h).astype(np.int64), axis=0))


def _inside_tray(x: np.ndarray, cfg: GranularConfig) -> bool:
    (x0, x1), (y0, y1), (z0, z1) = cfg.tray_bounds
    return bool(np.all((x[..., 0] >= x0) & (x[..., 0] <= x1) & (x[..., 1] >= y0) & (x[..., 1] <= y1) & (x[..., 2] >= z0) & (x[..., 2] <= z1)))


def test_sand_settles_stably_keeps_count_bounds_and_volume():
    cfg = GranularConfig(num_particles=1500)
    sim = GranularSim(cfg, 1)
    p0, _ = random_sand(cfg, np.random.default_rng(3), "mound")
    sim.set_state(p0[None])
    cells0 = _occupied_cells(p0, cfg.dx)
    for _ in range(12):
        sim.step_frame()
    x = sim.positions()
    assert x.shape == (1, 1500, 3) and np.isfinite(x).all()
    assert _inside_tray(x, cfg)
    assert np.abs(sim.velocities()).max() < 0.2  # settled, no explosion / jitter
    ratio = _occupied_cells(x[0], cfg.dx) / cells0
    assert 0.8 < ratio < 1.3, f"occupied volume changed by x{ratio:.2f}"
    assert x[0, :, 2].max() < p0[:, 2].max() + 0.005  # no particle thrown upward


def test_column_collapses_into_a_pile_not_a_puddle():
    """A sand column slumps (Drucker-Prager flow) but keeps a pile with a slope (not an elastic jelly
    standing upright, not a fluid spreading flat)."""
    cfg = GranularConfig(num_particles=1500)
    sim = GranularSim(cfg, 1)
    rng = np.random.default_rng(0)
    w = 0.06
    h = 1500 * cfg.dx**3 / cfg.particles_per_cell / (w * w)
    sim.set_state(rng.uniform([0.5 - w / 2, -w / 2, 0.0], [0.5 + w / 2, w / 2, h], size=(1500, 3))[None])
    for _ in range(15):
        sim.step_frame()
    x = sim.positions()[0]
    top = x[:, 2].max()
    assert top < 0.8 * h  # it slumped
    r = np.hypot(x[:, 0] - 0.5, x[:, 1])
    assert top > 0.015 and np.percentile(r, 95) < 0.11  # ... into a pile that does not cover the whole tray
    centre = x[r < 0.02, 2].mean()
    rim = x[(r > 0.06) & (r < 0.08), 2].mean() if ((r > 0.06) & (r < 0.08)).any() else 0.0
    assert centre > rim + 0.005  # higher in the middle


def test_paddle_pushes_sand_in_push_direction_without_penetration():
    base = GranularConfig()
    s = base.dx / base.particles_per_cell ** (1 / 3)
    g = np.stack(np.meshgrid(np.arange(0.40, 0.60, s), np.arange(-0.08, 0.13, s), np.arange(0.5 * s, 0.03, s), indexing="ij"), -1).reshape(-1, 3)
    p0 = g + np.random.default_rng(1).uniform(-0.25 * s, 0.25 * s, size=g.shape)  # a 3 cm bed of sand
    cfg = GranularConfig(num_particles=len(p0))
    sim = GranularSim(cfg, 1)
    sim.set_state(p0[None])
    for _ in range(3):
        sim.step_frame()
    x_start = sim.positions()[0]
    half = np.array([0.06, 0.01, 0.03])
    c = np.array([0.5, -0.12, 0.012 + 0.03])  # blade's lower edge 12 mm above the floor, spans x 0.44..0.56
    blade = Obstacle("box", c, [1, 0, 0, 0], half)
    for _ in range(12):
        c1 = c + np.array([0.0, 0.015, 0.0])  # 0.15 m/s along +y
        sim.set_paddle(c[None], IDQ[None], c1[None], IDQ[None], half[None])
        sim.step_frame()
        c = c1
        blade = Obstacle("box", c, [1, 0, 0, 0], half)
        x = sim.positions()[0]
        assert blade.sdf(x).min() > -0.25 * cfg.dx  # particles stay out of the blade
    x_end = sim.positions()[0]
    swept = (np.abs(x_start[:, 0] - 0.5) < 0.05) & (x_start[:, 1] < c[1] - 0.02) & (x_start[:, 2] > 0.014)
    assert swept.sum() > 50
    dy = x_end[swept, 1] - x_start[swept, 1]
    assert np.median(dy) > 0.05  # sand in the blade's path was carried along +y
    outside = np.abs(x_start[:, 0] - 0.5) > 0.09
    assert np.abs(np.median(x_end[outside, 1] - x_start[outside, 1])) < 0.01  # sand beside the path stays
    assert x_end[:, 1].mean() > x_start[:, 1].mean() + 0.005
    assert _inside_tray(x_end, cfg) and np.isfinite(x_end).all()


def test_batched_trays_match_single_ones_bit_for_bit_and_capture_matches_launches():
    cfg = GranularConfig(num_particles=600)
    starts = [random_sand(cfg, np.random.default_rng(s), None)[0] for s in range(3)]
    half = np.array([0.06, 0.01, 0.03])

    def run(idx, capture=True):
        E = len(idx)
        sim = GranularSim(cfg, E)
        sim.use_capture = capture
        sim.set_state(np.stack([starts[k] for k in idx]))
        c = np.array([[0.5, -0.1 + 0.05 * k, 0.04] for k in idx])
        for _ in range(4):
            c1 = c + np.array([0.0, 0.02, -0.005])
            sim.set_paddle(c, np.tile(IDQ, (E, 1)), c1, np.tile(IDQ, (E, 1)), np.tile(half, (E, 1)))
            sim.step_frame()
            c = c1
        return sim.positions()

    batched = run([0, 1, 2])
    singles = np.concatenate([run([k]) for k in range(3)])
    assert np.array_equal(batched, singles)
    assert np.array_equal(run([0, 1, 2], capture=False), batched)  # the replayed capture == plain launches
