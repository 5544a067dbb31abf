"""Steering logic (defwam.policy.steering / collision) with a scripted predictor whose futures are known."""

import numpy as np
import pytest
import torch

from defwam.policy.collision import collision_flags, nearest_obstacle_distance
from defwam.policy.steering import SteeringConfig, imagine, steer


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


class ConstantVelocity:
    """Scripted predictor: every robot and scene point continues with the robot's mean velocity
    (cur - prev), flow_h = h * v. A perturbation delta of the previous robot frame therefore changes the
    imagined velocity to v - delta, exactly."""

    def __init__(self, horizon=4):
        self.H = horizon
        self.calls = []

    def predict(self, robot_hist, scene_hist, goal):
        self.calls.append((robot_hist.clone(), scene_hist.clone(), goal.clone()))
        B, _, N_r, _ = robot_hist.shape
        N_s = scene_hist.shape[2]
        v = (robot_hist[:, 1] - robot_hist[:, 0]).mean(1)                 # (B, 3)
        h = torch.arange(1, self.H + 1, dtype=v.dtype).view(1, self.H, 1, 1)
        flow = h * v[:, None, None, :]                                   # (B, H, 1, 3)
        return flow.expand(B, self.H, N_r, 3).clone(), flow.expand(B, self.H, N_s, 3).clone()


def _scene(B=1, N_r=20, N_s=12, v=(0.01, 0.0, 0.0), seed=0):
    g = torch.Generator().manual_seed(seed)
    cur_r = torch.tensor([0.5, 0.0, 0.2]) + 0.005 * torch.randn(B, N_r, 3, generator=g)
    cur_s = torch.tensor([0.5, 0.0, 0.15]) + 0.005 * torch.randn(B, N_s, 3, generator=g)
    v = torch.tensor(v)
    robot_hist = torch.stack([cur_r - v, cur_r], 1)
    scene_hist = torch.stack([cur_s - 0.5 * v, cur_s], 1)
    goal = torch.rand(B, 30, 3, generator=g)
    return robot_hist, scene_hist, goal


def _brute_flags(points, obstacles, margin):
    p = points.reshape(-1, 3).double().numpy()
    o = np.asarray(obstacles, dtype=np.float64)
    d = np.linalg.norm(p[:, None] - o[None], axis=-1).min(1)
    return torch.from_numpy(d < margin).reshape(points.shape[:-1])


def _patch(center, half=0.012, spacing=0.004, axis_free=(1, 2)):
    """A square patch of obstacle points (a wall segment) through ``center`` spanning two axes."""
    ax = np.arange(-half, half + 1e-9, spacing)
    a, b = np.meshgrid(ax, ax, indexing="ij")
    pts = np.tile(np.asarray(center, dtype=np.float64), (a.size, 1))
    pts[:, axis_free[0]] += a.ravel()
    pts[:, axis_free[1]] += b.ravel()
    return pts


def test_perturbation_only_moves_the_previous_robot_frame_and_is_one_batched_forward_per_depth():
    robot_hist, scene_hist, goal = _scene(B=2)
    pred = ConstantVelocity(horizon=4)
    cfg = SteeringConfig(samples=5, sigma=0.02, depth=3, seed=7)
    res = steer(pred, robot_hist, scene_hist, goal, [np.zeros((0, 3))] * 2, cfg)
    assert len(pred.calls) == cfg.depth                         # D forwards per steering step
    for r, s, g in pred.calls:
        assert r.shape[0] == s.shape[0] == g.shape[0] == 2 * 5   # batch = B * K
    r0, s0, g0 = pred.calls[0]
    r0 = r0.reshape(2, 5, 2, 20, 3)
    # current robot frame, the whole scene history and the goal are untouched in every sample
    assert torch.equal(r0[:, :, 1], robot_hist[:, None, 1].expand(2, 5, 20, 3))
    assert torch.equal(s0.reshape(2, 5, 2, 12, 3), scene_hist[:, None].expand(2, 5, 2, 12, 3))
    assert torch.equal(g0.reshape(2, 5, 30, 3), goal[:, None].expand(2, 5, 30, 3))
    # the previous robot frame moved by ONE global offset per sample (the same for every point)
    off = r0[:, :, 0] - robot_hist[:, None, 0]                   # (B, K, N_r, 3)
    assert torch.allclose(off, res.deltas[:, :, None, :].expand_as(off), atol=1e-7)
    assert torch.all(res.deltas[:, 0] == 0)                      # sample 0 unperturbed
    assert torch.all(res.deltas[:, 1:].abs().sum(-1) > 0)
    # offsets are ~N(0, sigma^2): a loose check on magnitude
    assert 0.002 < res.deltas[:, 1:].std().item() < 0.06
    # same seed, same offsets; other seed, other offsets
    res2 = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [np.zeros((0, 3))] * 2, cfg)
    assert torch.equal(res.deltas, res2.deltas)
    res3 = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [np.zeros((0, 3))] * 2,
                 SteeringConfig(samples=5, sigma=0.02, depth=3, seed=8))
    assert not torch.equal(res.deltas, res3.deltas)


@pytest.mark.parametrize("advance", [None, 1, 3])
def test_autoregressive_feedback_next_history_is_the_predicted_consecutive_pair(advance):
    robot_hist, scene_hist, goal = _scene()
    pred = ConstantVelocity(horizon=4)
    im_r, im_s = imagine(pred, robot_hist, scene_hist, goal, depth=3, advance=advance)
    assert im_r.shape == (1, 3, 4, 20, 3) and im_s.shape == (1, 3, 4, 12, 3)
    s = 4 if advance is None else advance
    for d in range(1, 3):
        r_in, s_in, _ = pred.calls[d]
        prev_r = robot_hist[:, 1] if s == 1 else im_r[:, d - 1, s - 2]
        assert torch.equal(r_in[:, 1], im_r[:, d - 1, s - 1])   # depth-d input "current" = depth d-1 output
        assert torch.equal(r_in[:, 0], prev_r if d == 1 or s > 1 else im_r[:, d - 2, s - 1])
        assert torch.equal(s_in[:, 1], im_s[:, d - 1, s - 1])
    # known answer: constant velocity v = 1 cm/step along x; depth d step h is (d * s + h) steps ahead
    v = torch.tensor([0.01, 0.0, 0.0])
    for d in range(3):
        for h in range(1, 5):
            expect = robot_hist[:, 1] + (d * s + h) * v
            assert torch.allclose(im_r[:, d, h - 1], expect, atol=1e-6)


def test_collision_flags_match_brute_force_and_backends_agree():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3, 4, 50, 3, generator=g) * 0.2
    obs = torch.rand(300, 3, generator=g).double() * 0.2
    for margin in (0.0, 0.01, 0.03):
        f_kd = collision_flags(pts, obs, margin, backend="kdtree")
        f_cd = collision_flags(pts, obs, margin, backend="cdist")
        brute = _brute_flags(pts, obs, margin)
        assert f_kd.shape == (3, 4, 50)
        assert torch.equal(f_kd, brute) and torch.equal(f_cd, brute)
    assert collision_flags(pts, obs, 0.03).any() and not collision_flags(pts, obs, 0.0).any()
    d_small = nearest_obstacle_distance(pts, obs, backend="cdist", max_pairs=1000)   # many chunks
    assert torch.allclose(d_small, nearest_obstacle_distance(pts, obs, backend="kdtree"), atol=1e-6)
    assert not collision_flags(pts, torch.zeros(0, 3), 1.0).any()
    with pytest.raises(ValueError):
        collision_flags(pts, obs, -0.1)
    with pytest.raises(ValueError):
        collision_flags(pts[..., :2], obs, 0.01)


def test_sample_zero_collides_and_the_first_free_later_sample_is_executed():
    robot_hist, scene_hist, goal = _scene()
    # a wall patch straight ahead of the nominal (+x) motion, at the robot's height
    obstacle = _patch([0.53, 0.0, 0.2])
    cfg = SteeringConfig(samples=16, sigma=0.02, depth=2, robot_margin=0.006, scene_margin=0.006, seed=3)
    res = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [obstacle], cfg)
    # per-point flags equal brute force on the imagined points
    assert torch.equal(res.robot_collision[0], _brute_flags(res.imagined_robot[0], obstacle, 0.006))
    assert torch.equal(res.scene_collision[0], _brute_flags(res.imagined_scene[0], obstacle, 0.006))
    count = res.robot_collision[0].flatten(1).sum(1) + res.scene_collision[0].flatten(1).sum(1)
    assert torch.equal(res.collision_count[0], count)
    assert count[0] > 0, "the unperturbed sample must drive into the wall"
    free = torch.nonzero(count == 0).flatten()
    assert len(free) > 0 and len(free) < 16
    k = int(res.chosen[0])
    assert k == int(free[0]) and k > 0
    assert not bool(res.fallback[0])
    # the executed plan is sample k's depth-0 future; its velocity is v - delta_k
    v = torch.tensor([0.01, 0.0, 0.0]) - res.deltas[0, k]
    h = torch.arange(1, 5, dtype=torch.float32).view(4, 1, 1)
    assert torch.allclose(res.robot_flow[0], (h * v).expand(4, 20, 3), atol=1e-6)
    assert torch.allclose(res.scene_flow[0], (h * v).expand(4, 12, 3), atol=1e-6)
    info = res.info(0)
    assert info["chosen"] == k and info["fallback"] is False
    assert info["imagined_robot"].shape == (16, 2, 4, 20, 3) and info["scene_collision"].dtype == bool


def test_no_obstacle_executes_sample_zero_unchanged():
    robot_hist, scene_hist, goal = _scene()
    res = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [np.zeros((0, 3))],
                SteeringConfig(samples=4, sigma=0.05, depth=1))
    assert int(res.chosen[0]) == 0 and not bool(res.fallback[0])
    plain_r, plain_s = ConstantVelocity(4).predict(robot_hist, scene_hist, goal)
    assert torch.allclose(res.robot_flow, plain_r, atol=1e-6)
    assert torch.allclose(res.scene_flow, plain_s, atol=1e-6)
    assert not res.robot_collision.any() and not res.scene_collision.any()


def test_fallback_takes_the_least_colliding_sample_and_says_so():
    robot_hist, scene_hist, goal = _scene()
    # a thick slab filling x in [0.52, 0.70] around the robot: every forward-moving sample enters it;
    # slower samples enter later and collide at fewer (point, step) pairs
    xs = np.arange(0.52, 0.70, 0.004)
    slab = np.concatenate([_patch([x, 0.0, 0.2], half=0.03) for x in xs])
    cfg = SteeringConfig(samples=6, sigma=0.002, depth=2, robot_margin=0.004, check_scene=False, seed=1)
    res = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [slab], cfg)
    count = res.collision_count[0]
    assert torch.all(count > 0)
    assert len(torch.unique(count)) > 1
    assert bool(res.fallback[0])
    assert int(res.chosen[0]) == int(torch.argmin(count))
    assert not res.scene_collision.any()                        # scene not checked
    # ties go to the lowest index: with sigma = 0 every sample is identical -> sample 0
    res0 = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [slab],
                 SteeringConfig(samples=3, sigma=0.0, depth=1, robot_margin=0.004, check_scene=False))
    assert bool(res0.fallback[0]) and int(res0.chosen[0]) == 0


def test_scene_points_are_checked_with_their_own_margin():
    robot_hist, scene_hist, goal = _scene()
    obstacle = _patch([0.53, 0.0, 0.15])          # in the scene's path, below the robot
    cfg = SteeringConfig(samples=1, sigma=0.0, depth=1, robot_margin=0.006, scene_margin=0.006)
    res = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [obstacle], cfg)
    assert res.scene_collision.any() and not res.robot_collision.any()
    res_off = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [obstacle],
                    SteeringConfig(samples=1, sigma=0.0, depth=1, scene_margin=0.0))
    assert not res_off.scene_collision.any()


def test_points_already_in_contact_can_be_ignored():
    robot_hist, scene_hist, goal = _scene()
    # an obstacle patch touching the current scene points: every imagined scene step starts in contact
    obstacle = np.concatenate([_patch([0.5, 0.0, 0.15], half=0.02), _patch([0.53, 0.0, 0.2])])
    base = dict(samples=1, sigma=0.0, depth=1, robot_margin=0.006, scene_margin=0.006)
    res = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [obstacle], SteeringConfig(**base))
    cur = _brute_flags(scene_hist[0, 1], obstacle, 0.006)
    assert cur.any() and res.scene_collision[0, 0, 0, 0][cur].any()
    res2 = steer(ConstantVelocity(4), robot_hist, scene_hist, goal, [obstacle],
                 SteeringConfig(**base, ignore_current_contacts=True))
    assert not res2.scene_collision[0][..., cur].any()                       # current contacts cleared
    assert torch.equal(res2.scene_collision[0][..., ~cur], res.scene_collision[0][..., ~cur])
    assert res2.robot_collision.any()                                        # new robot contacts still count


def test_config_validation():
    for bad in (dict(samples=0), dict(sigma=-1.0), dict(depth=0), dict(advance=0), dict(robot_margin=float("nan")),
                dict(check_robot=False, check_scene=False)):
        with pytest.raises(ValueError):
            SteeringConfig(**bad)
    cfg = SteeringConfig(samples=3, advance=2)
    assert SteeringConfig.from_dict(cfg.to_dict()) == cfg
    robot_hist, scene_hist, goal = _scene()
    with pytest.raises(ValueError):
        imagine(ConstantVelocity(4), robot_hist, scene_hist, goal, depth=1, advance=5)
    with pytest.raises(ValueError):
        steer(ConstantVelocity(4), robot_hist[:, :1], scene_hist, goal, [np.zeros((0, 3))], cfg)
