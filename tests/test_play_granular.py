"""Granular shape-building play (defwam/tasks/play_granular.py, issue 11): real simulator episodes change the
sand's shape, repositioning stays <= 25 % of the steps, programs are deterministic, configs validate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from defwam.data.generate import DatagenConfig, make_env_and_robot, run_batch
from defwam.tasks.play import PHASES, EnvView
from defwam.tasks.play_granular import (PLAY_LETTERS, PLAY_SHAPES, GranularPlayConfig, _Shaper, blade_footprint,
                                       granular_program, letter_polyline, yaw_sequence)
from defwam.eval.metrics import chamfer

# 1500 particles, 60 steps, 2 envs: the episode test stays a few seconds on the 2-core sandbox
STEPS = 60
ENV = {"granular": {"num_particles": 1500}}
#: Chamfer / mean displacement (first vs last frame, metres) each episode must exceed. Measured on these two
#: episodes: the shape programs 0.64 / 0.93 cm Chamfer, 2.0 / 3.1 cm displacement; the pre-issue-11 program
#: (mode="strokes", the same code as before) 0.36 / 0.43 cm and 0.72 / 1.05 cm, so it fails both.
CHAMFER_MIN = 0.005
L2_MIN = 0.015


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _episodes(policy: dict, seed: int = 3, steps: int = STEPS):
    cfg = DatagenConfig(task="granular", episodes=2, out="unused", seed=seed, steps=steps, batch=2,
                        env_overrides=ENV, policy=policy)
    env, robot = make_env_and_robot(cfg, 2)
    eps = run_batch(env, robot, cfg, [0, 1])
    assert all(ep is not None for ep in eps)
    return eps


@pytest.fixture(scope="module")
def shape_eps():
    return _episodes({})


def test_shapes_change_the_sand(shape_eps):
    for ep in shape_eps:
        sp = ep.scene_points
        ch = chamfer(sp[0], sp[-1])
        assert ch > CHAMFER_MIN, f"Chamfer first->last {ch * 100:.2f} cm: the sand barely changed shape"
        l2 = float(np.linalg.norm(sp[-1] - sp[0], axis=-1).mean())
        assert l2 > L2_MIN, f"mean particle displacement {l2 * 100:.2f} cm"
        assert np.isfinite(sp).all()


def test_reposition_share_and_low_blade(shape_eps):
    names = {v: k for k, v in PHASES.items()}
    work = {"push", "sweep"} | set(PLAY_SHAPES)
    for ep in shape_eps:
        ph = [names[int(p)] for p in ep.phase]
        share = ph.count("reposition") / len(ph)
        assert share <= 0.25, f"reposition share {share:.2f}"
        assert any(p in work for p in ph)
        assert not ep.grasp.any()


def test_program_is_deterministic_for_a_seed():
    """Two programs with the same seed, fed the same views, yield identical waypoints; another seed differs."""
    rng0 = np.random.default_rng(0)
    scene = _sand(rng0)

    def run(seed):
        rng = np.random.default_rng(seed)
        view = _view(scene, (0.5, 0.0, 0.15), 0.3)
        prog = granular_program(rng, view, GranularPlayConfig())
        out = []
        wps = next(prog)
        for _ in range(12):
            out += [(tuple(np.round(w.pos, 9)), round(w.yaw, 9), w.phase, round(w.speed, 9)) for w in wps]
            last = wps[-1]
            wps = prog.send(_view(scene, last.pos, last.yaw))
        return out

    a, b, c = run(5), run(5), run(6)
    assert a == b
    assert a != c


def test_sim_episode_is_deterministic():
    a = _episodes({}, seed=8, steps=20)
    b = _episodes({}, seed=8, steps=20)
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.phase, eb.phase)
        np.testing.assert_allclose(ea.action_joints, eb.action_joints, atol=1e-6)


def _sand(rng, n=1500):
    xy = rng.uniform([0.37, -0.13], [0.63, 0.13], size=(n, 2))
    z = rng.uniform(0.0, 0.02, size=(n, 1)) * np.exp(-np.sum((xy - [0.5, 0.0]) ** 2, axis=1, keepdims=True) / 0.01)
    return np.concatenate([xy, z], axis=1)


def _view(scene, pos, yaw, t=0):
    return EnvView(scene_points=scene, held=np.zeros(len(scene), bool), grasp=False, joints=np.zeros(7),
                   robot_points=np.zeros((4, 3)), obstacle_points=np.zeros((0, 3)), t=t,
                   tcp_pos=np.asarray(pos, dtype=np.float64), tcp_yaw=float(yaw))


@pytest.mark.parametrize("shape", PLAY_SHAPES)
def test_each_shape_keeps_blade_low_and_inside_the_tray(shape):
    """Every working waypoint has the blade's lower edge within work_depth_range of the floor and its footprint
    inside the tray; yaws stay in the wrist's range; the shape yields strokes."""
    w = [0.0] * len(PLAY_SHAPES)
    w[PLAY_SHAPES.index(shape)] = 1.0
    cfg = GranularPlayConfig(shape_weights=tuple(w))
    rep = PHASES["reposition"]
    for seed in range(6):
        rng = np.random.default_rng(seed)
        scene = _sand(np.random.default_rng(100 + seed))
        prog = granular_program(rng, _view(scene, (0.5, 0.0, 0.15), float(rng.uniform(-1.2, 1.2))), cfg)
        wps = next(prog)
        n_work = 0
        for _ in range(6):
            for wp in wps:
                assert abs(wp.yaw) <= 2.8 + 1e-6
                h = blade_footprint(wp.yaw, cfg.blade_half)
                assert np.all(wp.pos[:2] - h >= np.array(cfg.tray_low) - 1e-6), (shape, wp)
                assert np.all(wp.pos[:2] + h <= np.array(cfg.tray_high) + 1e-6), (shape, wp)
                if wp.phase != rep:
                    n_work += 1
                    assert wp.pos[2] <= cfg.floor_z + cfg.work_depth_range[1] + 1e-9, (shape, wp)
            wps = prog.send(_view(scene, wps[-1].pos, wps[-1].yaw))
        assert n_work > 0


def test_config_validation_and_backward_compat():
    old = dict(tray_low=(0.37, -0.13), tray_high=(0.63, 0.13), floor_z=0.0, margin=0.07, hover=0.035,
               push_depth_range=(0.004, 0.03), stroke_range=(0.06, 0.18), speed_range=(0.05, 0.12),
               approach_speed=0.25, weights=(0.35, 0.25, 0.2, 0.2), p_small_turn=0.7)
    cfg = GranularPlayConfig(**old)  # the fields of datasets written before issue 11 still load
    assert cfg.mode == "shapes"
    assert GranularPlayConfig(**GranularPlayConfig(mode="strokes").to_dict()).mode == "strokes"
    for bad, field in [({"mode": "x"}, "mode"), ({"shape_weights": (1, 0, 0)}, "shape_weights"),
                       ({"work_depth_range": (0.02, 0.01)}, "work_depth_range"), ({"passes": 0}, "passes"),
                       ({"plow_angle_range": (0.5, 1.7)}, "plow_angle_range"), ({"arc_share": 1.5}, "arc_share"),
                       ({"wall_clearance": 0.2}, "wall_clearance"), ({"move_speed": 0.0}, "move_speed"),
                       ({"work_depth_range": (0.0, 0.08)}, "work_depth_range"), ({"axis_share": -0.1}, "axis_share")]:
        with pytest.raises(ValueError, match=field):
            GranularPlayConfig(**bad)
    with pytest.raises(ValueError, match="policy"):
        DatagenConfig(task="granular", policy={"no_such_field": 1})


def test_strokes_mode_runs_the_original_program():
    scene = _sand(np.random.default_rng(1))
    prog = granular_program(np.random.default_rng(0), _view(scene, (0.5, 0.0, 0.15), 0.0), GranularPlayConfig(mode="strokes"))
    names = {v: k for k, v in PHASES.items()}
    seen = set()
    wps = next(prog)
    for _ in range(20):
        seen |= {names[w.phase] for w in wps}
        wps = prog.send(_view(scene, wps[-1].pos, wps[-1].yaw))
    assert seen <= {"push", "sweep", "press", "flatten", "reposition"} and seen & {"push", "sweep", "press", "flatten"}


def test_geometry_helpers():
    from defwam.tasks.presets import LETTERS

    assert set(PLAY_LETTERS) < set(LETTERS)  # one alphabet: the goal presets' letters
    for letter in PLAY_LETTERS:
        p = letter_polyline(letter)
        assert p.ndim == 2 and p.shape[1] == 2 and len(p) >= 3
        assert np.allclose(0.5 * (p.min(0) + p.max(0)), 0.0)
        assert abs((p.max(0) - p.min(0))[1] - 1.0) < 0.05  # one unit tall
    with pytest.raises(ValueError):
        letter_polyline("Q")
    ys = yaw_sequence([2.5, 3.0, 3.5], current=0.0)
    assert np.all(np.abs(ys) <= 2.6) and np.allclose(np.diff(ys), 0.5)
    g = _Shaper(GranularPlayConfig(), np.random.default_rng(0))
    for yaw in np.linspace(-math.pi, math.pi, 9):
        p = g.fit((0.0, 0.9), yaw)
        h = blade_footprint(yaw, g.cfg.blade_half)
        assert p[1] + h[1] <= 0.13 - g.cfg.wall_clearance + 1e-9 and p[0] - h[0] >= 0.37 + g.cfg.wall_clearance - 1e-9
