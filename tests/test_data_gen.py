"""Play-data generation on the real simulators (defwam.sim) and robot model (defwam.robot)."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch

from defwam.data import storage
from defwam.data.dataset import PlayDataset
from defwam.data.generate import DatagenConfig, generate, run_batch, make_env_and_robot


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


ROPE_STEPS = 90


@pytest.fixture(scope="module")
def rope_ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("rope") / "ds"
    cfg = DatagenConfig(task="rope", episodes=4, out=str(out), seed=11, steps=ROPE_STEPS, batch=4)
    res = generate(cfg, progress=False)
    return cfg, res


def test_rope_episodes_have_grasp_and_release(rope_ds):
    cfg, res = rope_ds
    assert res["written"] == 4 and res["failed"] == 0
    root = cfg.out
    total_grasps = 0
    for e in storage.list_episodes(root):
        ep = storage.read_episode(root, e)
        g, r = storage.count_grasp_events(ep.grasp)
        assert ep.attrs["grasp_events"] == g and ep.attrs["release_events"] == r
        total_grasps += g
        # real contact-mode changes: the simulator reports held beads while the gripper is closed
        assert ep.held.any(axis=1).sum() > 0, f"episode {e} never held a bead"
        assert not ep.held[~ep.grasp].any(), "beads held while the gripper is open"
        assert g >= 1 and r >= 1, f"episode {e}: {g} grasps, {r} releases"
        assert ep.num_frames == ROPE_STEPS + 1
        np.testing.assert_array_equal(storage.open_episode(root, e)["goal"][:], ep.scene_points[-1])
        # the rope actually moved between start and goal
        assert ep.attrs["init_l2"] > 0.01
    assert total_grasps >= 6  # re-grasps happen (on average more than one grasp per episode)
    meta = storage.read_meta(root)
    assert meta["task"] == "rope" and meta["counts"]["episodes"] == 4
    assert meta["play_config"]["final_approach"] == 0.02  # the effective play-program config is recorded
    assert meta["counts"]["grasp_events"] == total_grasps
    assert meta["code_version"]


def _descents_into_closes(root) -> list[np.ndarray]:
    """Per close onset of every episode: the lowest robot point's drop (m) over each of the 3 frame steps
    before the gripper starts closing."""
    from defwam.tasks.play import PHASES

    out = []
    for e in storage.list_episodes(root):
        ep = storage.read_episode(root, e)
        z = ep.robot_points[..., 2].min(axis=1)
        close = ep.phase == PHASES["close"]
        for t0 in np.flatnonzero(close[1:] & ~close[:-1]) + 1:
            if t0 >= 3:
                out.append(-np.diff(z[t0 - 3:t0 + 1]))
    return out


def test_rope_descent_slows_down_before_the_close(rope_ds, tmp_path):
    """The rope play program's final approach (RopePlayConfig.final_approach): the hand comes down onto the
    bead at 0.5 cm per step for the last 2 cm instead of stopping dead from 1.5 cm per step; with
    final_approach=0 the old one-speed descent comes back (same seeds)."""
    cfg, _ = rope_ds
    slow = _descents_into_closes(cfg.out)
    assert len(slow) >= 4
    tol = 0.001  # the arm tracks its joint targets within ~1 mm per step
    assert max(float(d.max()) for d in slow) <= 0.005 + tol, [np.round(d * 100, 2) for d in slow]
    one = DatagenConfig(task="rope", episodes=4, out=str(tmp_path / "one"), seed=11, steps=ROPE_STEPS, batch=4,
                        policy={"final_approach": 0.0})
    generate(one, progress=False)
    fast = _descents_into_closes(one.out)
    assert len(fast) >= 4
    # without the final approach most closes follow a step of more than 0.8 cm down onto the bead
    assert np.mean([float(d.max()) > 0.008 for d in fast]) >= 0.5, [np.round(d * 100, 2) for d in fast]
    with pytest.raises(ValueError, match="final_approach"):
        DatagenConfig(task="rope", episodes=1, out=str(tmp_path / "bad"), policy={"final_approach": -0.01})


def test_start_goal_distances_diverse(rope_ds):
    cfg, _ = rope_ds
    l2 = np.array([storage.episode_attrs(cfg.out, e)["init_l2"] for e in storage.list_episodes(cfg.out)])
    assert l2.std() > 0.1 * l2.mean() and l2.max() - l2.min() > 0.01, l2


def test_generated_samples_exact(rope_ds):
    cfg, _ = rope_ds
    H = 8
    ds = PlayDataset(cfg.out, split="all", horizon=H, num_scene_points=32, num_goal_points=48)
    assert len(ds) == 4 * (ROPE_STEPS + 1 - 1 - H)
    ep0 = storage.read_episode(cfg.out, 0)
    for i in (0, 37, len(ds) // 4 - 1):
        s = ds[i]
        t = int(s["t"])
        idx = s["scene_index"].numpy()
        np.testing.assert_array_equal(s["scene_flow"].numpy(), ep0.scene_points[t + 1:t + H + 1][:, idx] - ep0.scene_points[t][idx][None])
        np.testing.assert_array_equal(s["robot_flow"].numpy(), ep0.robot_points[t + 1:t + H + 1] - ep0.robot_points[t][None])


def test_resume_regenerates_identical_episode(rope_ds, tmp_path):
    cfg, _ = rope_ds
    root = tmp_path / "copy"
    shutil.copytree(cfg.out, root)
    orig = storage.read_episode(root, 2)
    # simulate a worker killed while writing episode 2: the final group gone, a stale tmp dir left behind
    shutil.rmtree(root / "ep_000002")
    os.rename(root / "ep_000001", root / "ep_000002.tmp-999999")
    shutil.copytree(root / "ep_000002.tmp-999999", root / "ep_000001")
    assert storage.list_episodes(root) == [0, 1, 3]
    c2 = DatagenConfig(**{**cfg.to_dict(), "out": str(root), "batch": 1})
    res = generate(c2, progress=False)
    assert res["written"] == 1 and res["skipped"] == 3
    assert storage.list_episodes(root) == [0, 1, 2, 3]
    assert not any(storage.TMP_RE.match(n) for n in os.listdir(root))
    again = storage.read_episode(root, 2)  # same seed, batch of 1 instead of 4: the same episode
    np.testing.assert_allclose(again.scene_points, orig.scene_points, atol=1e-4)
    np.testing.assert_array_equal(again.grasp, orig.grasp)
    with pytest.raises(ValueError, match="different settings"):
        generate(DatagenConfig(**{**c2.to_dict(), "steps": 50}), progress=False)


def test_rope_hang_program_lifts_rope_near_peg(tmp_path):
    cfg = DatagenConfig(task="rope-hang", episodes=1, out=str(tmp_path / "h"), seed=3, steps=70, batch=1, hang_share=1.0)
    env, robot = make_env_and_robot(cfg, 1)
    [ep] = run_batch(env, robot, cfg, [0])
    assert ep is not None and ep.attrs["hang_program"]
    assert ep.obstacle_points.ndim == 2 and len(ep.obstacle_points) > 0
    assert ep.held.any()
    top = float(ep.obstacle_points[:, 2].max())
    # the carried rope reaches the peg's height and passes within a few cm of the obstacle
    assert ep.scene_points[:, :, 2].max() > 0.6 * top
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ep.obstacle_points).query(ep.scene_points.reshape(-1, 3))
    assert d.min() < 0.03


def test_granular_paddle_moves_sand(tmp_path):
    cfg = DatagenConfig(task="granular", episodes=1, out=str(tmp_path / "g"), seed=5, steps=50, batch=1,
                        env_overrides={"granular": {"num_particles": 1500}})
    env, robot = make_env_and_robot(cfg, 1)
    [ep] = run_batch(env, robot, cfg, [0])
    assert ep is not None
    assert not ep.grasp.any()
    disp = np.linalg.norm(ep.scene_points[-1] - ep.scene_points[0], axis=-1)
    assert (disp > 0.005).mean() > 0.02, f"only {(disp > 0.005).mean():.3f} of the sand moved"
    names = set(ep.attrs["phase_counts"])
    assert names & {"push", "sweep", "press", "flatten"}


def test_partial_view_stores_visibility(tmp_path):
    cfg = DatagenConfig(task="rope", episodes=1, out=str(tmp_path / "p"), seed=2, steps=30, partial=True)
    res = generate(cfg, progress=False)
    assert res["written"] == 1
    ep = storage.read_episode(cfg.out, 0)
    assert ep.visible.shape == ep.scene_points.shape[:2]
    assert not ep.visible.all() and ep.visible.any(axis=1).all()  # occlusion happens, never fully hidden
    ds = PlayDataset(cfg.out, split="all", horizon=4, num_scene_points=16, visible_only=True)
    s = ds[5]
    t = int(s["t"])
    assert ep.visible[t, s["scene_index"].numpy()].all()


def _cli(*args, timeout=300):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "defwam.cli", "datagen", *args], capture_output=True, text=True, timeout=timeout)


def test_cli_workers_stats_and_bad_input(tmp_path):
    out = tmp_path / "cli"
    r = _cli("--task", "rope", "--episodes", "3", "--out", str(out), "--workers", "2", "--steps", "40", "--seed", "4", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert storage.list_episodes(out) == [0, 1, 2]
    # workers produce the same episodes as a single in-process run (seeds depend on the id only)
    single = DatagenConfig(task="rope", episodes=3, out=str(tmp_path / "one"), seed=4, steps=40)
    generate(single, progress=False)
    for e in range(3):
        np.testing.assert_allclose(storage.read_episode(out, e).scene_points, storage.read_episode(single.out, e).scene_points, atol=1e-4)
    r = _cli("--task", "rope", "--episodes", "3", "--out", str(out), "--workers", "2", "--steps", "40", "--seed", "4", "--no-progress")
    assert r.returncode == 0 and "wrote 0 episodes (3 already there" in r.stdout
    r = _cli("--stats", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert "episodes       3" in r.stdout and "Init L2" in r.stdout
    assert (out / "init_l2.png").read_bytes()[:4] == b"\x89PNG"
    import json

    st = json.loads(r.stdout.strip().splitlines()[-1])
    assert st["episodes"] == 3 and st["grasp_events"] >= 3
    bad = _cli("--task", "rope", "--episodes", "0", "--out", str(tmp_path / "b"))
    assert bad.returncode == 2 and "episodes" in bad.stderr
    bad = _cli("--stats", str(tmp_path / "missing"))
    assert bad.returncode == 2 and "not found" in bad.stderr
    # play-program overrides: an unknown field or a bad value is refused before anything is written
    for pol, msg in (('{"final_aproach": 0}', "final_aproach"), ('{"final_approach": -1}', "final_approach"),
                     ("[1]", "JSON object")):
        bad = _cli("--task", "rope", "--episodes", "1", "--out", str(tmp_path / "p"), "--steps", "10", "--policy", pol)
        assert bad.returncode == 2 and msg in bad.stderr, bad.stderr
        assert not (tmp_path / "p").exists()
    r = _cli("--task", "rope", "--episodes", "1", "--out", str(tmp_path / "p"), "--steps", "10", "--no-progress",
             "--policy", '{"final_approach": 0}')
    assert r.returncode == 0, r.stderr
    meta = storage.read_meta(tmp_path / "p")
    assert meta["datagen"]["policy"] == {"final_approach": 0}
    assert meta["play_config"]["final_approach"] == 0 and meta["play_config"]["descend_speed"] == 0.15


def test_killed_run_leaves_only_complete_episodes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "kill"
    args = [sys.executable, "-m", "defwam.cli", "datagen", "--task", "rope", "--episodes", "6", "--out", str(out),
            "--steps", "60", "--seed", "8", "--no-progress"]
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and (not out.exists() or len(storage.list_episodes(out)) < 2):
            time.sleep(0.02)
        os.killpg(p.pid, signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    have = storage.list_episodes(out)
    assert 2 <= len(have) < 6, have
    for e in have:  # every listed episode reads completely
        ep = storage.read_episode(out, e)
        assert ep.num_frames == 61 and ep.attrs["complete"] is True
    PlayDataset(out, split="all", horizon=8)[0]
    r = _cli("--task", "rope", "--episodes", "6", "--out", str(out), "--steps", "60", "--seed", "8", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert storage.list_episodes(out) == list(range(6))
    assert not any(storage.TMP_RE.match(n) for n in os.listdir(out))


def test_goals_from_dataset_reproduce_start(rope_ds):
    from defwam.data import goals_from_dataset
    from defwam.tasks import make_env

    cfg, _ = rope_ds
    goals = goals_from_dataset(cfg.out, split="val", val_fraction=0.5)
    assert len(goals) == 2
    env = make_env("rope")
    for g in goals:
        ep = storage.read_episode(cfg.out, g.episode_id)
        np.testing.assert_array_equal(g.goal_points, ep.scene_points[-1])
        obs = env.reset([g.seed], g.scene_config)  # the stored seed + scene_config rebuild the start state
        np.testing.assert_allclose(obs.scene_points[0], g.start_scene_points, atol=1e-6)
        np.testing.assert_allclose(obs.joints[0], g.start_joints, atol=1e-5)


def test_waypoint_follower_reaches_targets_at_bounded_speed():
    from defwam.data.generate import tcp_pos_yaw
    from defwam.data.play_common import PlayPolicyConfig, ScriptedPlayPolicy
    from defwam.tasks.play import PHASES, Waypoint
    from defwam.sim import Action
    from defwam.tasks import make_env

    env = make_env("rope", num_envs=2)
    obs = env.reset([1, 2])
    targets = [np.array([0.45, 0.1, 0.15]), np.array([0.55, -0.1, 0.05])]

    def program(rng, view):
        view = yield [Waypoint(targets[0], 0.5, False, PHASES["approach"], speed=0.2, settle=True)]
        view = yield [Waypoint(targets[1], -0.3, False, PHASES["descend"], speed=0.1, hold=3)]

    pos, yaw = tcp_pos_yaw(env.robot, obs.joints)
    pol = ScriptedPlayPolicy(env.robot, [program, program], [np.random.default_rng(0)] * 2, obs, pos, yaw, True,
                             cfg=PlayPolicyConfig(wind_down=0))
    tcp = [pos]
    reached = [None, None]
    for step in range(40):
        q, g, ph = pol.act(obs)
        obs = env.step(Action(q, g))
        p, y = tcp_pos_yaw(env.robot, obs.joints)
        tcp.append(p)
        for k in range(2):
            if reached[k] is None and np.linalg.norm(p[0] - targets[k]) < 2e-3:
                reached[k] = (step, float(y[0]))
    tcp = np.stack(tcp)
    assert reached[0] is not None and reached[1] is not None and reached[0][0] < reached[1][0], reached
    assert abs(reached[0][1] - 0.5) < 0.02 and abs(reached[1][1] + 0.3) < 0.02
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=-1) / 0.1
    assert speed.max() < 0.2 * 1.1, speed.max()  # never faster than the fastest waypoint speed
    np.testing.assert_allclose(tcp[-1, 0], targets[1], atol=2e-3)  # the program ended: holds the last target


def test_sigterm_stops_workers(tmp_path):
    """`timeout` sends SIGTERM to `defwam datagen`: its spawn workers must stop with it."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "term"
    p = subprocess.Popen([sys.executable, "-m", "defwam.cli", "datagen", "--task", "rope", "--episodes", "200", "--out", str(out),
                          "--steps", "40", "--workers", "2", "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and (not out.exists() or len(storage.list_episodes(out)) < 2):
            time.sleep(0.05)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    n = len(storage.list_episodes(out))
    assert 2 <= n < 200
    time.sleep(3.0)  # a surviving worker would keep writing episodes (~0.2 s each)
    assert len(storage.list_episodes(out)) == n
