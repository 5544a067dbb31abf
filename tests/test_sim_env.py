"""The batched Env (real simulators, real robot model, CPU): random episodes, grasping, partial views,
batching, determinism, input validation, the CLI recording."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from defwam.sim import Action, EnvConfig
from defwam.tasks import make_env
from defwam.sim.config import RopeConfig
from defwam.sim.scripted import grasp_lift_drag_release, run_plan

SMALL_SAND = {"num_particles": 400, "settle_frames": 1}


def _q_at(env, pos, yaw=0.0):
    """Joints (dof,) putting the tool at pos (pointing down)."""
    with torch.no_grad():
        q = env.robot.solve_tcp(torch.tensor(pos, dtype=torch.float64), yaw, torch.from_numpy(env.home_q))
    return q[0].numpy()


def _seg_ratio(x, cfg):
    return np.linalg.norm(np.diff(x, axis=-2), axis=-1) / cfg.segment_length


@pytest.mark.parametrize("task", ["rope", "rope-hang", "granular"])
def test_fifty_random_action_episodes_stay_finite_and_bounded(task):
    """50 episodes (one batched simulator, E = 50) of random joint targets and grasp toggles, starting with
    the tool near the table so the robot really hits the rope / ploughs the sand."""
    E, T = 50, 8
    # granular on a coarse 20 x 20 x 10 grid to keep 50 trays fast
    env = make_env(task, num_envs=E, granular={**SMALL_SAND, "grid_res": 20, "grid_res_z": 10})
    q0 = _q_at(env, (0.5, 0.0, 0.03))
    obs = env.reset(seed=100, scene_config={"q": q0})
    rng = np.random.default_rng(0)
    Ns = env.num_scene_points
    for _ in range(T):
        obs = env.step(env.random_action(rng, scale=0.25))
        for name in ("robot_points", "scene_points", "particle_vel", "joints", "obstacle_points"):
            assert np.isfinite(getattr(obs, name)).all(), name
        assert obs.scene_points.shape == (E, Ns, 3)
        if task == "granular":
            (x0, x1), (y0, y1), (z0, z1) = env.cfg.granular.tray_bounds
            p = obs.scene_points
            assert p[..., 0].min() >= x0 and p[..., 0].max() <= x1
            assert p[..., 1].min() >= y0 and p[..., 1].max() <= y1
            assert p[..., 2].min() >= z0 and p[..., 2].max() <= z1
        else:
            assert obs.scene_points[..., 2].min() > 0.5 * env.cfg.rope.radius
    assert obs.t == T
    assert np.all((obs.joints >= env.lower - 1e-6) & (obs.joints <= env.upper + 1e-6))


def test_grasp_lifts_held_section_open_drops_and_regrasp_works():
    E = 3
    env = make_env("rope", num_envs=E)
    obs = env.reset(seed=[11, 12, 13], scene_config={"shape": "bent"})
    plan = grasp_lift_drag_release(env, obs, bead=30)
    lifted_at = sum(w.steps for w in plan[:4])  # end of the lift
    traj = run_plan(env, plan)
    at_top = traj[lifted_at - 1]
    for e in range(E):
        held = at_top.held[e]
        assert 2 <= held.sum() <= 8, held.sum()
        assert at_top.scene_points[e, held, 2].min() > 0.09  # held beads lifted with the gripper
        assert at_top.scene_points[e, 20:40, 2].min() > 0.03  # their neighbours off the ground too
    final = traj[-1]
    assert not final.held.any() and not final.grasp.any()
    assert final.scene_points[..., 2].max() < 0.03  # dropped back on the table
    ratios = np.stack([_seg_ratio(o.scene_points, env.cfg.rope) for o in traj])
    assert ratios.min() > 0.95 and ratios.max() < 1.05  # segment lengths within 5 % throughout
    # re-grasp somewhere else
    traj2 = run_plan(env, grasp_lift_drag_release(env, final, bead=60, drag=(0.0, -0.08)))
    top2 = traj2[lifted_at - 1]
    for e in range(E):
        idx = np.nonzero(top2.held[e])[0]
        assert len(idx) >= 2 and np.all(np.abs(idx - 60) <= 5)
        assert top2.scene_points[e, idx, 2].min() > 0.09


def test_closing_on_nothing_closes_fully_and_holds_nothing():
    env = make_env("rope")
    obs = env.reset(seed=0, scene_config={"shape": "straight", "center": (0.45, 0.0), "yaw": 0.0})
    q = _q_at(env, (0.6, 0.2, 0.05))  # far from the rope
    for _ in range(12):
        obs = env.step(Action(q[None], np.array([True])))
    assert obs.joints[0, -1] < 1e-4 and not obs.held.any()


def test_partial_view_is_strict_subset_and_shrinks_under_the_robot():
    top_cam = {"eye": (0.5, 0.0, 1.0), "target": (0.5, 0.0, 0.0), "up": (1.0, 0.0, 0.0), "width": 200, "height": 200, "fov_deg": 40.0}
    env = make_env("rope", partial=True, camera=top_cam)
    q_away = _q_at(env, (0.35, 0.28, 0.3))
    q_over = _q_at(env, (0.5, 0.0, 0.1))
    sc = {"shape": "straight", "center": (0.5, 0.0), "yaw": 0.0}
    away = env.reset(seed=0, scene_config={**sc, "q": q_away})
    over = env.reset(seed=0, scene_config={**sc, "q": q_over})
    assert np.array_equal(away.scene_points, over.scene_points)  # same rope, only the robot moved
    n_away, n_over = int(away.visible.sum()), int(over.visible.sum())
    assert n_away == env.num_scene_points  # flat rope seen from above: every bead visible
    assert 0 < n_over < n_away  # the hand hides the beads under it
    hidden = ~over.visible[0]
    assert np.abs(over.scene_points[0, hidden, 0] - 0.5).max() < 0.1  # ... and only those
    # granular: sand particles hide each other (only the surface is seen), from the default camera too
    genv = make_env("granular", partial=True, granular=SMALL_SAND)
    g = genv.reset(seed=1)
    frac = g.visible.mean()
    assert 0.05 < frac < 0.8
    full = make_env("granular", partial=False, granular=SMALL_SAND).reset(seed=1)
    assert full.visible.all() and np.array_equal(full.scene_points, g.scene_points)
    vis = g.visible_scene_points(0)
    assert vis.shape[0] == int(g.visible[0].sum()) and len(vis) < g.scene_points.shape[1]


def _rollout(env, seeds, steps, action_seed=5):
    obs = [env.reset(seed=seeds)]
    rng = np.random.default_rng(action_seed)
    E = env.num_envs
    q0 = obs[0].joints.astype(np.float64)
    for t in range(steps):
        # per-env actions that do not depend on E: each env draws from its own stream
        tg = np.stack([q0[e] + np.random.default_rng(1000 * seeds[e] + t).uniform(-0.2, 0.2, env.dof) for e in range(E)])
        if env.is_gripper:
            tg[:, -1] = np.clip(tg[:, -1], 0.0, 0.04)
        grasp = np.array([np.random.default_rng(7 * seeds[e] + t).uniform() < 0.5 for e in range(E)])
        obs.append(env.step(Action(tg.astype(np.float32), grasp)))
    del rng
    return obs


@pytest.mark.parametrize("task", ["rope-hang", "granular"])
def test_batched_envs_equal_individually_stepped_ones(task):
    seeds = [3, 4, 5]
    batched = _rollout(make_env(task, num_envs=3, granular=SMALL_SAND), seeds, 6)
    singles = [_rollout(make_env(task, num_envs=1, granular=SMALL_SAND), [s], 6) for s in seeds]
    for t in range(len(batched)):
        for name in ("scene_points", "robot_points", "joints", "held", "obstacle_points", "particle_vel"):
            b = getattr(batched[t], name)
            s = np.concatenate([getattr(single[t], name) for single in singles])
            assert np.array_equal(b, s), (t, name)


@pytest.mark.parametrize("task", ["rope", "granular"])
def test_same_seed_gives_identical_observations(task):
    kw = dict(num_envs=2, partial=True, granular=SMALL_SAND)
    a = _rollout(make_env(task, **kw), [21, 22], 5)
    b = _rollout(make_env(task, **kw), [21, 22], 5)
    for oa, ob in zip(a, b):
        for name in ("scene_points", "robot_points", "visible", "joints", "held", "particle_vel", "grasp"):
            assert np.array_equal(getattr(oa, name), getattr(ob, name)), name
    c = make_env(task, **kw).reset(seed=[23, 24])
    assert not np.array_equal(c.scene_points, a[0].scene_points)  # a different seed, a different scene


def test_rope_hang_scene_obstacles_and_points():
    env = make_env("rope-hang", num_envs=2)
    obs = env.reset(seed=0)
    assert obs.obstacle_points.shape == (2, env.cfg.num_obstacle_points, 3)
    for e in range(2):
        names = [o.name for o in env.obstacles[e]]
        assert names == ["stand_base", "stand_post", "peg"]
        d = np.min(np.stack([o.sdf(obs.obstacle_points[e]) for o in env.obstacles[e]]), axis=0)
        assert np.abs(d).max() < 1e-5  # sampled on the surfaces
        clear = min(o.sdf(obs.scene_points[e]).min() for o in env.obstacles[e])
        assert clear > 0.01  # the rope starts clear of the stand
        desc = env.obstacles_dict()[e]
        assert {d["type"] for d in desc} == {"box", "cylinder"} and "radius" in desc[2]
    assert not np.array_equal(env.obstacles[0][2].position, env.obstacles[1][2].position)  # randomized
    g = make_env("granular", granular=SMALL_SAND)
    assert g.reset(0).obstacle_points.shape == (1, 0, 3)
    assert [o.name for o in g.obstacles[0]][0] == "tray_floor"


def test_invalid_inputs_are_rejected_with_clear_errors():
    import json

    cfg = EnvConfig(task="granular", num_envs=3, partial=True, granular={"num_particles": 500}, camera={"width": 64})
    assert EnvConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # saved with every artifact
    with pytest.raises(ValueError, match="unknown fields"):
        EnvConfig.from_dict({"task": "rope", "bogus": 1})
    with pytest.raises(ValueError, match="task"):
        EnvConfig(task="")
    with pytest.raises(ValueError, match="unknown task 'cloth'; registered tasks: rope, rope-hang, granular"):
        make_env("cloth")
    with pytest.raises(ValueError, match="rope.radius"):
        RopeConfig(num_particles=20, radius=0.001)
    with pytest.raises(ValueError, match="granular.substeps"):
        EnvConfig(task="granular", granular={"substeps": 2})
    with pytest.raises(ValueError, match="NaN"):
        Action(np.full((1, 8), np.nan), np.zeros(1, bool))
    env = make_env("rope")
    with pytest.raises(RuntimeError):
        env.step(Action(np.zeros((1, 8)), np.zeros(1, bool)))
    env.reset(0)
    with pytest.raises(ValueError, match="joint_targets"):
        env.step(Action(np.zeros((1, 7)), np.zeros(1, bool)))
    with pytest.raises(ValueError, match="unknown keys"):
        env.reset(0, {"colour": "red"})
    with pytest.raises(ValueError, match="particles"):
        env.reset(0, {"particles": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="seeds"):
        env.reset([1, 2])


def test_explicit_particles_and_joints_reset():
    env = make_env("rope")
    N = env.num_scene_points
    p = np.stack([np.linspace(0.4, 0.6, N) * 0 + 0.4 + np.arange(N) * env.cfg.rope.segment_length, np.zeros(N), np.full(N, 0.005)], -1)
    q = _q_at(env, (0.5, 0.1, 0.2))
    obs = env.reset(0, {"particles": p, "q": q})
    assert np.allclose(obs.scene_points[0], p, atol=1e-6) and np.allclose(obs.joints[0], q, atol=1e-6)


def test_cli_records_a_viser_file(tmp_path):
    from defwam.tasks import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    out = tmp_path / "rope.viser"
    png = tmp_path / "rope.png"
    args = p.parse_args(["--task", "rope", "--seed", "0", "--steps", "30", "--record", str(out), "--snapshot", str(png)])
    assert cli.run(args) == 0
    assert out.stat().st_size > 10_000 and png.stat().st_size > 5_000
    with pytest.raises(ValueError, match="viser"):
        cli.run(p.parse_args(["--record", str(tmp_path / "x.mp4")]))


def test_scripted_hang_drapes_the_rope_over_the_peg_and_it_stays():
    from defwam.sim.scripted import hang_on_peg

    env = make_env("rope-hang", num_envs=2)
    obs = env.reset(seed=[0, 1])
    traj = run_plan(env, hang_on_peg(env, obs))
    final = traj[-1]
    for e in range(2):
        peg = env.obstacles[e][2]
        x = final.scene_points[e]
        touching = peg.sdf(x) < env.cfg.rope.radius + 0.0025
        assert touching.sum() >= 8  # lying on the peg after release and 10 more frames
        top = peg.position[2] + peg.size[0]
        assert x[:, 2].max() > top  # draped over it, not fallen off
        assert min(o.sdf(x).min() for o in env.obstacles[e]) >= 0.0
    ratios = np.stack([_seg_ratio(o.scene_points, env.cfg.rope) for o in traj])
    assert ratios.max() < 1.05
