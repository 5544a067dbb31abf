"""The task registry (defwam.tasks): its contents, every task's real simulator, presets, distances, success,
checkpoint compatibility, play programs, clear errors for unknown names, and `defwam rollout` with a task's
default goal preset on the shipped checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from defwam.tasks import GranularTask, RopeHangTask, RopeTask, Task, get_task, make_env, register_task, task_names

SMALL_SAND = {"num_particles": 400, "settle_frames": 1, "grid_res": 20, "grid_res_z": 10}
ROOT = Path(__file__).resolve().parents[1]


def _env(name: str, num_envs: int = 2):
    return make_env(name, num_envs=num_envs, granular=SMALL_SAND)


def test_registry_holds_one_task_per_name():
    assert task_names() == ["rope", "rope-hang", "granular"]
    kinds = {n: (type(get_task(n)), get_task(n).robot_kind, get_task(n).material, get_task(n).metric) for n in task_names()}
    assert kinds == {"rope": (RopeTask, "gripper", "rope", "l2"), "rope-hang": (RopeHangTask, "gripper", "rope", "l2"),
                     "granular": (GranularTask, "paddle", "sand", "chamfer")}
    t = get_task("rope-hang")
    assert get_task(t) is t and isinstance(t, Task)
    assert t.release_at_end and t.settle_steps == 10 and not get_task("rope").release_at_end
    assert get_task("rope").correspondence and not get_task("granular").correspondence
    assert set(get_task("rope-hang").scene_keys) == set(get_task("rope").scene_keys) | {"stand"}
    assert set(get_task("granular").scene_keys) == {"pile", "particles", "q"}
    with pytest.raises(ValueError, match="already registered"):
        register_task(RopeTask)
    assert json.dumps(t.to_dict())  # JSON-friendly description


def test_unknown_task_is_a_clear_error_listing_the_names():
    from defwam.data.generate import DatagenConfig
    from defwam.eval.harness import EvalConfig

    msg = "unknown task 'cloth'; registered tasks: rope, rope-hang, granular"
    for call in (lambda: get_task("cloth"), lambda: make_env("cloth"), lambda: DatagenConfig(task="cloth")):
        with pytest.raises(ValueError, match=msg):
            call()
    with pytest.raises(ValueError, match=r"rope-hang"):
        EvalConfig(task="cloth")


@pytest.mark.parametrize("name", ["rope", "rope-hang", "granular"])
def test_each_task_builds_and_steps_its_real_simulator(name):
    task = get_task(name)
    env = _env(name)
    assert env.world is task.world and env.cfg.task == name
    assert env.robot.kind == task.robot_kind and env.is_gripper == task.is_gripper
    assert env.num_scene_points == task.num_particles(env.cfg)
    obs = env.reset(seed=[3, 4])
    assert obs.scene_points.shape == (2, env.num_scene_points, 3)
    assert (env.num_obstacle_points > 0) == (name == "rope-hang")
    assert {"shape" if task.material == "rope" else "pile"} <= set(env.scene_info[0])
    rng = np.random.default_rng(0)
    for _ in range(2):
        obs = env.step(env.random_action(rng, scale=0.1))
    assert obs.t == 2 and np.isfinite(obs.scene_points).all()
    if not task.is_gripper:
        assert not obs.held.any() and not obs.grasp.any()
    assert env.scene_point_radius == pytest.approx(task.world.point_radius(env.cfg))


@pytest.mark.parametrize("name", ["rope", "rope-hang", "granular"])
def test_presets_fit_the_scene_with_the_particle_count(name):
    task = get_task(name)
    env = _env(name, num_envs=1)
    env.reset(seed=1)
    names = task.preset_names()
    assert names[0] == ("hang" if name == "rope-hang" else "line" if name == "rope" else "mound")
    for preset in names:
        g = task.default_goal(env, preset)
        assert g.shape == (env.num_scene_points, 3) and g.dtype == np.float32, preset
        assert np.isfinite(g).all() and (g[:, 2] > 0).all(), preset
        assert task.validate_goal(g, env.num_scene_points).shape == g.shape
    assert np.array_equal(task.default_goal(env), task.default_goal(env, names[0]))
    with pytest.raises(ValueError, match=f"unknown preset 'triangle' for task '{name}'"):
        task.make_preset("triangle", 10)
    if name == "granular":  # grains stay inside the tray (less the presets' margin)
        box = np.array(task.preset_kwargs(env.cfg)["box"])
        g = task.default_goal(env, "ring")
        assert (g >= box[0] - 1e-6).all() and (g <= box[1] + 1e-6).all()


def test_goal_distance_and_success_checks():
    rope, hang, sand = get_task("rope"), get_task("rope-hang"), get_task("granular")
    env = _env("rope-hang", num_envs=1)
    x = env.reset(seed=2).scene_points[0]
    assert rope.goal_distance(x, x) == 0.0
    assert rope.goal_distance(x, x + np.array([0.01, 0, 0], np.float32)) == pytest.approx(0.01, abs=1e-6)
    perm = np.random.default_rng(0).permutation(len(x))
    assert sand.goal_distance(x, x[perm]) == pytest.approx(0.0, abs=1e-9)  # Chamfer ignores the order
    assert rope.goal_distance(x, x[perm]) > 0.01                             # per-particle L2 does not
    assert not rope.has_success and rope.success(x, env.obstacles[0], env.cfg) is None
    assert hang.has_success and not sand.has_success
    ok, details = hang.success(x, env.obstacles[0], env.cfg)                 # the start: rope on the table
    assert not ok and not details["on_peg"]
    draped = hang.default_goal(env, "hang")
    ok, details = hang.success(draped, env.obstacles[0], env.cfg)
    assert ok, details
    ok, details = hang.success(draped, env.obstacles[0], env.cfg, held=np.ones(len(draped), bool))
    assert not ok and not details["released"]
    with pytest.raises(ValueError, match="peg"):
        hang.success(draped, [], env.cfg)


def test_scene_config_has_one_spec_the_task_and_the_env_share():
    """``defwam.sim.scene_spec`` is the one source: the task's schema names its vocabularies and ranges, the task
    (strict: outside input) and ``Env.reset`` (not strict: a library caller) refuse with the same words, and
    strict adds only the edge's bounds (particle box, joint limits, a placed rope that does not fit)."""
    from defwam.sim.scene_spec import STAND_RANGES, START_PILES, START_SHAPES, SceneConfigError

    rope, hang, sand = get_task("rope"), get_task("rope-hang"), get_task("granular")
    for t in (rope, hang, sand):
        assert sorted(t.scene_schema()["properties"]) == sorted(t.scene_keys)
    assert rope.scene_schema()["properties"]["shape"]["enum"] == [*START_SHAPES, "random"]
    assert sand.scene_schema()["properties"]["pile"]["enum"] == [*START_PILES, "random"]
    height = hang.scene_schema()["properties"]["stand"]["properties"]["height"]
    assert (height["minimum"], height["maximum"]) == STAND_RANGES["height"]
    env = make_env("rope")
    drawn = set()
    for seed in range(12):
        env.reset(seed)
        drawn.add(env.scene_info[0]["shape"])
    assert drawn == set(START_SHAPES)  # the named start shapes are the ones the sampler draws
    hang_env = make_env("rope-hang")
    for bad, words in (({"stand": {"height": 10}}, r"\['stand'\]\['height'\]=10 must be in \[0.05, 0.35\] m"),
                       ({"stand": {"wobble": 1}}, "unknown keys"), ({"shape": "zigzag"}, "must be one of"),
                       ({"pile": "mound"}, "unknown keys"), ({"center": [2.0, 0.0]}, "outside the workspace")):
        for check in (lambda: hang.validate_scene_config(bad), lambda: hang_env.reset(0, bad)):
            with pytest.raises(SceneConfigError, match=words):
                check()
    start = env.reset(0).scene_points[0].astype(np.float64)
    far = start + np.array([1.0, 0.0, 0.0])
    assert np.allclose(env.reset(0, {"particles": far}).scene_points[0], far, atol=1e-6)  # a library caller's start
    with pytest.raises(SceneConfigError, match="outside the workspace"):
        rope.validate_scene_config({"particles": far.tolist()})
    assert rope.validate_scene_config({"particles": start.tolist(), "yaw": 1})["yaw"] == 1.0
    q = (env.upper + 1.0).tolist()
    assert np.allclose(env.reset(0, {"q": q}).joints[0], env.upper, atol=1e-6)  # the Env clips ...
    with pytest.raises(SceneConfigError, match="joint limits"):  # ... outside input is refused
        rope.validate_scene_config({"q": q})
    sc = rope.validate_scene_config({"shape": "straight", "center": [0.69, 0.0], "yaw": 0.0})
    pokes = env.reset(0, sc).scene_points[0]
    with pytest.raises(SceneConfigError, match="the rope does not fit"):
        rope.check_start(sc, pokes)
    sc_in = {**sc, "center": [0.5, 0.0]}
    rope.check_start(sc_in, env.reset(0, sc_in).scene_points[0])
    rope.check_start({}, pokes)  # a random start (no center / yaw) is the sampler's own business


def test_checkpoint_compatibility():
    assert get_task("rope-hang").accepts_checkpoint("rope")
    assert not get_task("rope").accepts_checkpoint("rope-hang")
    assert not get_task("granular").accepts_checkpoint("rope")
    assert all(get_task(n).accepts_checkpoint(n) and get_task(n).accepts_checkpoint(None) for n in task_names())


def test_play_programs_and_start_region():
    from defwam.data.generate import DatagenConfig

    env = _env("rope-hang", num_envs=1)
    hang = get_task("rope-hang")
    rng = np.random.default_rng(0)
    assert hang.play_program(rng, DatagenConfig(task="rope-hang", hang_share=1.0), env).hang
    p = hang.play_program(rng, DatagenConfig(task="rope-hang", hang_share=0.0), env)
    assert not p.hang and p.name == "rope"
    state = np.random.default_rng(0).bit_generator.state
    p = get_task("rope").play_program(rng2 := np.random.default_rng(0), DatagenConfig(task="rope"), env)
    assert p.name == "rope" and rng2.bit_generator.state == state       # rope draws nothing from the rng
    sand_env = _env("granular", num_envs=1)
    pc = get_task("granular").play_config({}, sand_env.cfg)
    assert type(pc).__name__ == "GranularPlayConfig"
    with pytest.raises(ValueError, match="policy="):
        DatagenConfig(task="granular", policy={"bogus": 1})
    for n in task_names():
        (x0, x1), (y0, y1), (z0, z1) = get_task(n).start_region
        assert 0.3 <= x0 < x1 <= 0.7 and -0.3 <= y0 < y1 <= 0.3 and 0.05 < z0 < z1 <= 0.4


@pytest.mark.skipif(not (ROOT / "static/checkpoints/rope/config.json").exists(), reason="shipped checkpoint missing")
def test_rollout_cli_runs_the_tasks_default_goal_preset(tmp_path, capsys, monkeypatch):
    """`defwam rollout --task rope --checkpoint static/checkpoints/rope` needs no --goal / --data: the goal is
    the task's first preset fitted to the scene at --seed."""
    from defwam.cli import main
    from defwam.rollout import RolloutRecord

    monkeypatch.chdir(ROOT)
    out = tmp_path / "rec"
    rc = main(["rollout", "--task", "rope", "--checkpoint", "static/checkpoints/rope", "--max-steps", "2",
               "--seed", "5", "--out", str(out)])
    assert rc == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["record"] == str(out) and last["steps"] == 2
    rec = RolloutRecord.load(out)
    assert rec.config["goal_preset"] == "line"
    env = make_env("rope")
    env.reset(5)
    assert np.allclose(rec["goal"], get_task("rope").default_goal(env, "line"))
    # a named preset, and a wrong one refused with the task's names
    assert main(["rollout", "--task", "rope", "--checkpoint", "static/checkpoints/rope", "--goal-preset", "U",
                 "--max-steps", "1", "--out", str(tmp_path / "u")]) == 0
    assert RolloutRecord.load(tmp_path / "u").config["goal_preset"] == "U"
    capsys.readouterr()
    assert main(["rollout", "--task", "rope", "--checkpoint", "static/checkpoints/rope", "--goal-preset", "hang",
                 "--out", str(tmp_path / "x")]) == 2
    assert "not a preset of rope" in capsys.readouterr().err
