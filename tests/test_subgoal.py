"""PolicyConfig.subgoal_distance: the goal the model sees is pulled toward the current rope (goal point i toward
particle i) to a mean per-point distance of at most D, at every replan; the goal itself is unchanged. A
checkpoint's ``policy.subgoal_distance`` reaches every face through the factory; campaigns evaluate and ship it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
from defwam.policy import PolicyConfig
from defwam.policy.factory import CheckpointInfo, from_checkpoint
from defwam.tasks import get_task, make_env


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture()
def ck(tmp_path):
    torch.manual_seed(0)
    extra = {"data_config": {"task": "rope"}, "observation": {"robot_num_points": 96},
             "policy": {"execute_steps": 2, "subgoal_distance": 0.04}}
    return save_checkpoint(tmp_path / "ck", DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra=extra)


def _mean_dist(a, b) -> np.ndarray:
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1).mean(axis=-1)


def test_the_model_sees_a_near_subgoal_of_a_far_goal_and_the_goal_itself_when_near(ck):
    loaded = from_checkpoint(ck, task="rope")
    env = make_env("rope", num_envs=2, robot_num_points=96)
    obs = env.reset([0, 1])
    task = get_task("rope")
    far = np.stack([task.default_goal(env, "U", 0), task.default_goal(env, "circle", 1)]).astype(np.float32)
    near = (np.asarray(obs.scene_points) + np.float32(0.01)).astype(np.float32)  # 1 cm everywhere: inside D
    pol = loaded.policy(env.robot)
    assert pol.cfg.subgoal_distance == pytest.approx(0.04)  # the checkpoint's setting
    goals = np.stack([far[0], near[1]])
    pol.reset(obs, goals)
    assert _mean_dist(goals[0], obs.scene_points[0]) > 0.08  # a preset is far beyond one grasp
    plan = pol.plan(obs)
    sub = plan["model_goal"]
    d = _mean_dist(sub, obs.scene_points)
    assert d[0] == pytest.approx(0.04, rel=1e-4)  # clamped to D, on the segment toward the goal
    f = (sub[0] - obs.scene_points[0]) / (goals[0] - obs.scene_points[0] + 1e-12)
    assert np.allclose(np.median(f), 0.04 / _mean_dist(goals[0], obs.scene_points[0]), rtol=1e-3)
    np.testing.assert_allclose(sub[1], goals[1], atol=1e-6)  # already near: unchanged
    np.testing.assert_array_equal(pol.goal_model, goals)  # what is measured / recorded stays the goal
    # explicit 0 turns it off: the model sees the goal as given
    off = loaded.policy(env.robot, {"subgoal_distance": 0.0})
    off.reset(obs, goals)
    assert "model_goal" not in off.plan(obs)
    # the prediction differs (the model is conditioned on the sub-goal, not the goal)
    assert not np.allclose(off.plan(obs)["pred_robot"][0], plan["pred_robot"][0])


def test_subgoal_needs_one_goal_point_per_particle_and_refuses_bad_values(ck):
    loaded = from_checkpoint(ck, task="rope")
    env = make_env("rope", num_envs=1, robot_num_points=96)
    obs = env.reset([0])
    pol = loaded.policy(env.robot, {"num_goal_points": 40})
    with pytest.raises(ValueError, match="one goal point per scene particle"):
        pol.reset(obs, np.asarray(obs.scene_points[0]))
    with pytest.raises(ValueError, match="subgoal_distance"):
        PolicyConfig(subgoal_distance=-0.01)
    assert CheckpointInfo.load(ck).subgoal_distance == pytest.approx(0.04)


def test_campaign_policy_settings_are_validated_used_in_evaluation_and_shipped(tmp_path):
    from defwam.campaign import CampaignConfig, make_policy

    with pytest.raises(ValueError, match="policy"):
        CampaignConfig(name="x", policy={"execute_steps": 3})  # the campaign's own field
    with pytest.raises(ValueError, match="subgoal_distance"):
        CampaignConfig(name="x", policy={"subgoal_distance": 2.0})
    cfg = CampaignConfig(name="x", policy={"subgoal_distance": 0.045}, execute_steps=3)
    env = make_env("rope", num_envs=1, robot_num_points=96)
    pol = make_policy(DefWAM(DefWAMConfig(preset="tiny", horizon=4)).eval(), env.robot, cfg)
    assert pol.cfg.subgoal_distance == pytest.approx(0.045) and pol.cfg.execute_steps == 3
