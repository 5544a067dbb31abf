"""A checkpoint says what it observes (robot point count) and how it was tuned to act (executed plan steps), and
every face (the policy factory, `defwam rollout` / `eval`, the inspector's backend) builds its env and policy from it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
from defwam.policy.factory import CheckpointInfo, from_checkpoint
from defwam.robot import RobotConfig, RobotModel


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture()
def ck96(tmp_path):
    torch.manual_seed(0)
    extra = {"data_config": {"task": "rope"}, "observation": {"robot_num_points": 96}, "policy": {"execute_steps": 3}}
    return save_checkpoint(tmp_path / "ck96", DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra=extra)


def test_info_reads_observation_and_policy_settings(ck96, tmp_path):
    info = CheckpointInfo.load(ck96)
    assert info.robot_num_points == 96 and info.execute_steps == 3
    # older checkpoints: the training data's env config (defwam train saves the dataset meta)
    old = save_checkpoint(tmp_path / "old", DefWAM(DefWAMConfig(preset="tiny", horizon=4)),
                          extra={"data_config": {"task": "rope", "meta": {"env_config": {"robot_num_points": 128}}}})
    assert CheckpointInfo.load(old).robot_num_points == 128 and CheckpointInfo.load(old).execute_steps is None
    bare = save_checkpoint(tmp_path / "bare", DefWAM(DefWAMConfig(preset="tiny", horizon=4)))
    assert CheckpointInfo.load(bare).robot_num_points is None


def test_policy_refuses_a_robot_with_other_points_and_takes_the_checkpoints_steps(ck96):
    loaded = from_checkpoint(ck96, task="rope")
    with pytest.raises(ValueError, match="observes 96 robot points"):
        loaded.policy(RobotModel(RobotConfig(kind="gripper", num_points=256)))
    pol = loaded.policy(RobotModel(RobotConfig(kind="gripper", num_points=96)))
    assert pol.cfg.execute_steps == 3
    assert loaded.policy(RobotModel(RobotConfig(kind="gripper", num_points=96)), {"execute_steps": 1}).cfg.execute_steps == 1


def test_rollout_cli_and_inspector_backend_observe_what_the_checkpoint_says(ck96, tmp_path, capsys):
    from defwam.cli import main
    from defwam.rollout import RolloutRecord

    assert main(["rollout", "--task", "rope", "--checkpoint", str(ck96), "--max-steps", "2", "--out", str(tmp_path / "r")]) == 0
    capsys.readouterr()
    rec = RolloutRecord.load(tmp_path / "r")
    assert rec["robot_points"].shape[1] == 96 and rec.config["policy"]["execute_steps"] == 3
    from app.backend import Backend

    be = Backend()
    st = be.initial_state("rope", 0, None)
    assert st["arrays"]["robot_points"].shape[0] == 256  # the inspector's own view keeps the default points
    rec2 = be.rollout(task="rope", seed=0, scene_config=None, goal=st["arrays"]["scene_points"], max_steps=2,
                      steering=None, checkpoint=ck96, on_step=lambda t: None)
    assert rec2["robot_points"].shape[1] == 96
    fut = be.imagine(task="rope", checkpoint=ck96, state=st["arrays"], goal=st["arrays"]["scene_points"], steering=None)
    assert fut["imagined_robot"].shape[-2] == 96 and np.isfinite(fut["imagined_robot"]).all()


def test_inspector_ghosts_fit_futures_with_the_checkpoints_robot_points():
    from app.ghost import solver

    gs = solver("gripper", 96)
    assert gs.model.num_points == 96 and solver("gripper", 96) is gs and solver("gripper").model.num_points == 256
    rm = RobotModel(RobotConfig(kind="gripper", num_points=96))
    q = (rm.lower + rm.upper) / 2
    pts = rm.fk_points(q[None]).numpy()  # (1, 96, 3): an imagined cloud of a 96-point checkpoint
    sol = gs.solve(np.repeat(pts, 2, axis=0), q.numpy() + 0.05)
    assert sol.shape == (2, rm.dof)
    assert np.linalg.norm(gs.fk_points(sol) - pts, axis=-1).mean() < 0.01
