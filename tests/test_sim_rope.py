"""Rope simulator (real Warp kernels on CPU): kinematic colliders driven directly, then through the Env."""

from __future__ import annotations

import math

import numpy as np
import pytest

from defwam.sim.config import RopeConfig
from defwam.sim.obstacles import Obstacle, pack_obstacles
from defwam.sim.rope import RopeSim

IDQ = np.array([0.0, 0.0, 0.0, 1.0], np.float32)


def _straight(cfg: RopeConfig, x0=0.25, y=0.0, z=None):
    N = cfg.num_particles
    xs = x0 + np.arange(N) * cfg.segment_length
    return np.stack([xs, np.full(N, y), np.full(N, cfg.radius if z is None else z)], -1)[None]


def _seg_ratio(x: np.ndarray, cfg: RopeConfig) -> np.ndarray:
    return np.linalg.norm(np.diff(x, axis=-2), axis=-1) / cfg.segment_length


def test_rope_falls_and_rests_on_table_without_stretch():
    cfg = RopeConfig()
    sim = RopeSim(cfg, 1, max_boxes=0, max_obstacles=0)
    sim.set_state(_straight(cfg, z=0.1))
    for _ in range(15):
        sim.step_frame()
    x = sim.positions()[0]
    assert np.allclose(x[:, 2], cfg.radius, atol=1e-3)  # lying on the table, not through it
    r = _seg_ratio(x, cfg)
    assert r.min() > 0.97 and r.max() < 1.03
    assert np.abs(sim.velocities()).max() < 0.02  # at rest


def _path(points, speed):
    """Positions every 0.1 s along a polyline at constant speed."""
    out = [np.asarray(points[0], float)]
    for a, b in zip(points[:-1], points[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / (speed * 0.1))))
        out += [a + (b - a) * (k / n) for k in range(1, n + 1)]
    return out


@pytest.mark.parametrize("speed", [0.15, 0.5])
def test_rope_dragged_against_peg_never_penetrates(speed):
    """One end is lifted over a thin horizontal peg and dragged down and along on the far side, so the rope
    is pulled over (and slides around) the peg; a capsule post and a turned box stand nearby. No bead
    centre ever gets inside any obstacle (penetration <= one bead radius), at 0.15 and 0.5 m/s."""
    cfg = RopeConfig()
    sim = RopeSim(cfg, 1, max_boxes=0, max_obstacles=3)
    peg = Obstacle("cylinder", [0.45, 0.0, 0.03], [math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0], [0.006, 0.2, 0], name="peg")
    post = Obstacle("capsule", [0.62, 0.012, 0.1], [1, 0, 0, 0], [0.008, 0.1, 0], name="post")
    block = Obstacle("box", [0.75, -0.022, 0.02], [math.cos(0.3), 0, 0, math.sin(0.3)], [0.02, 0.012, 0.02], name="block")
    obstacles = [peg, post, block]
    sim.set_obstacles(pack_obstacles([obstacles], 3))
    x0 = _straight(cfg, x0=0.5)[0]  # rope on the table along +x, starting 5 cm past the peg
    sim.set_state(x0[None])
    held = np.zeros((1, cfg.num_particles), bool)
    held[0, 0] = True
    sim.attach(held, x0[0][None], IDQ[None])
    path = _path([x0[0], [0.5, 0.0, 0.09], [0.3, 0.0, 0.09], [0.3, 0.0, 0.006], [0.12, 0.0, 0.006]], speed)
    worst = {o.name: np.inf for o in obstacles}
    touched = 0
    for p0, p1 in zip(path[:-1], path[1:]):
        sim.set_attach_frames(p0[None], IDQ[None], p1[None], IDQ[None])
        sim.step_frame()
        x = sim.positions()[0]
        for o in obstacles:
            worst[o.name] = min(worst[o.name], float(o.sdf(x).min()))
        touched = max(touched, int((peg.sdf(x) < cfg.radius + 1e-3).sum()))
    assert touched >= 3, "the rope never wrapped the peg"
    assert worst["peg"] >= 0.0, f"bead centre {-worst['peg'] * 1000:.2f} mm inside the peg"
    for name, d in worst.items():
        assert d >= 0.0, f"bead centre {-d * 1000:.2f} mm inside {name} (more than a bead radius of penetration)"
    assert np.isfinite(x).all() and _seg_ratio(x, cfg).max() < 1.05


def test_moving_box_pushes_rope_and_does_not_pass_through():
    """An open finger (kinematic box) sweeping across the rope on the table pushes it along."""
    cfg = RopeConfig()
    sim = RopeSim(cfg, 1, max_boxes=1, max_obstacles=0)
    sim.set_state(_straight(cfg))
    half = np.array([[[0.009, 0.008, 0.01]]], np.float32)
    c = np.array([0.5, -0.05, 0.012])
    before = sim.positions()[0]
    for _ in range(8):
        c1 = c + np.array([0.0, 0.02, 0.0])  # 0.2 m/s in +y
        sim.set_boxes(c[None, None], IDQ[None, None], c1[None, None], IDQ[None, None], half)
        sim.step_frame()
        c = c1
        x = sim.positions()[0]
        box = Obstacle("box", c, [1, 0, 0, 0], half[0, 0])
        assert box.sdf(x).min() >= 0.0
    after = sim.positions()[0]
    near = np.abs(before[:, 0] - 0.5) < 0.01
    assert (after[near, 1] - before[near, 1]).min() > 0.06  # pushed ~ the sweep distance beyond y = -0.05 + r
    far = np.abs(before[:, 0] - 0.5) > 0.2  # the ends are dragged inward a little, but hardly sideways
    assert np.abs(after[far, 1] - before[far, 1]).mean() < 0.25 * (after[near, 1] - before[near, 1]).mean()


def test_attach_lifts_and_release_drops():
    cfg = RopeConfig()
    sim = RopeSim(cfg, 1, max_boxes=0, max_obstacles=0)
    sim.set_state(_straight(cfg))
    mask = np.zeros((1, cfg.num_particles), bool)
    mask[0, 38:42] = True
    p = sim.positions()[0, 40].copy()
    sim.attach(mask, p[None], IDQ[None])
    for _ in range(10):
        p1 = p + np.array([0, 0, 0.015])
        sim.set_attach_frames(p[None], IDQ[None], p1[None], IDQ[None])
        sim.step_frame()
        p = p1
    x = sim.positions()[0]
    assert x[38:42, 2].min() > 0.14 and x[30:50, 2].min() > 0.05  # held section and its neighbours lifted
    assert x[[0, -1], 2].max() < 0.02  # the ends still lie on the table
    assert _seg_ratio(x, cfg).max() < 1.05
    sim.release(np.ones(1, bool))
    for _ in range(10):
        sim.set_attach_frames(p[None], IDQ[None], p[None], IDQ[None])
        sim.step_frame()
    x = sim.positions()[0]
    assert x[:, 2].max() < 0.03  # dropped back onto the table (a few beads may rest on others)
    assert not sim.held_mask.any()


def test_batched_ropes_are_independent_and_deterministic():
    cfg = RopeConfig()
    rng = np.random.default_rng(0)
    starts = [_straight(cfg, x0=0.2 + 0.05 * k, y=0.02 * k, z=0.02 + 0.03 * k)[0] for k in range(3)]
    box_path = [np.array([0.45 + 0.02 * k, -0.05, 0.01]) for k in range(3)]
    half = np.array([0.009, 0.008, 0.01], np.float32)

    def run(idx):
        sim = RopeSim(cfg, len(idx), max_boxes=1, max_obstacles=0)
        sim.set_state(np.stack([starts[k] for k in idx]))
        c = np.stack([box_path[k] for k in idx])
        for _ in range(6):
            c1 = c + np.array([0.0, 0.03, 0.0])
            E = len(idx)
            sim.set_boxes(c[:, None], np.tile(IDQ, (E, 1, 1)), c1[:, None], np.tile(IDQ, (E, 1, 1)), np.tile(half, (E, 1, 1)))
            sim.step_frame()
            c = c1
        return sim.positions()

    del rng
    batched = run([0, 1, 2])
    singles = np.concatenate([run([k]) for k in range(3)])
    assert np.array_equal(batched, singles)
    assert np.array_equal(run([0, 1, 2]), batched)


def test_rope_does_not_pass_through_itself():
    """A loop whose end lies on top of its start (z ramp) settles with the upper strand resting on the lower
    one: non-neighbouring beads stay about one bead diameter apart (without self-collision they would
    fall through each other onto the table)."""
    cfg = RopeConfig()
    N = cfg.num_particles
    R = 0.5 / (2 * math.pi * 1.15)  # 1.15 turns
    th = np.arange(N) * cfg.segment_length / R
    p = np.stack([0.5 + R * np.cos(th), R * np.sin(th), cfg.radius + np.linspace(0.0, 0.025, N)], -1)
    mins = {}
    for flag in (True, False):
        sim = RopeSim(RopeConfig(self_collision=flag), 1, max_boxes=0, max_obstacles=0)
        sim.set_state(p[None])
        for _ in range(15):
            sim.step_frame()
        x = sim.positions()[0]
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        idx = np.arange(N)
        far = np.abs(idx[:, None] - idx[None]) >= sim.self_gap
        mins[flag] = d[far].min() / (2 * cfg.radius)
    assert mins[True] > 0.9, mins
    assert mins[False] < 0.5, mins  # the check is meaningful: without it the strands interpenetrate
