"""Tests of defwam.robot: URDF points, FK (checked against pytorch-kinematics and trimesh), analytic
Jacobian (checked against autograd), point IK, grasp width, paddle robot, TCP helpers, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from defwam.robot import DLSIK, FINGER_MAX, HOME_TCP, IKConfig, RobotConfig, RobotModel, calibrate_grasp_threshold


@pytest.fixture(scope="module")
def grip():
    return RobotModel(RobotConfig(kind="gripper"))


@pytest.fixture(scope="module")
def paddle():
    return RobotModel(RobotConfig(kind="paddle"))


def random_q(robot, B, spread=0.4, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = robot.home_q + (torch.rand(B, robot.dof, generator=g) * 2 - 1) * spread
    if robot.kind == "gripper":
        q[:, -1] = torch.rand(B, generator=g) * FINGER_MAX
    return robot.clamp(q)


def pk_q(robot, q):
    """Actuated q -> pytorch-kinematics' joint vector (mimic finger filled in by hand: pk ignores mimic)."""
    if robot.kind == "gripper":
        return torch.cat([q, q[:, -1:]], 1)
    return q


# ---------------------------------------------------------------- FK


ARM_LINKS = ("panda_link0", "panda_link3", "panda_link5", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger")


@pytest.mark.parametrize("kind", ["gripper", "paddle", "gripper+arm"])
def test_fk_points_equal_meshes_moved_by_pytorch_kinematics(kind, grip, paddle):
    import trimesh

    if kind == "gripper+arm":
        robot = RobotModel(RobotConfig(kind="gripper", links=ARM_LINKS, num_points=160))
    else:
        robot = grip if kind == "gripper" else paddle
    # 1) the local points lie on the link's collision geometry (trimesh)
    for i, name in enumerate(robot.link_names):
        pts = robot.local_points[robot.point_link == i].double().numpy()
        mesh = robot.meshes[name]
        if name == "panda_rightfinger":  # mirror of the left finger's mesh (URDF: visual rotated pi about z)
            mesh = mesh.copy()
            mesh.apply_transform(trimesh.transformations.rotation_matrix(math.pi, [0, 0, 1]))
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
        assert dist.max() < 1e-6, (name, dist.max())
    # 2) fk_points == pytorch-kinematics link poses applied to the local points
    q = random_q(robot, 5, seed=1)
    T = robot.pk_chain.forward_kinematics(pk_q(robot, q))
    P = robot.fk_points(q)
    for i, name in enumerate(robot.link_names):
        M = T[name].get_matrix()  # (B, 4, 4)
        loc = robot.local_points[robot.point_link == i]
        ref = loc @ M[:, :3, :3].transpose(1, 2) + M[:, None, :3, 3]
        torch.testing.assert_close(P[:, robot.point_link == i], ref, atol=2e-6, rtol=0)
    # and all frames of the generic tree
    mine = robot.link_poses(q)
    for name, pose in mine.items():
        torch.testing.assert_close(pose, T[name].get_matrix(), atol=2e-6, rtol=0)


def test_mimic_finger_moves_with_finger_joint(grip):
    q = grip.home_q.clone()[None].repeat(2, 1)
    q[0, -1], q[1, -1] = 0.0, 0.03
    P = grip.fk_points(q)
    hand = grip.link_poses(q)["panda_hand"]
    # express in the hand frame: the left finger moves +y by 0.03, the right (mimic) finger -y by 0.03
    ph = torch.einsum("bij,bnj->bni", hand[:, :3, :3].transpose(1, 2), P - hand[:, None, :3, 3])
    dl = (ph[1, grip.left_finger_mask] - ph[0, grip.left_finger_mask]).mean(0)
    dr = (ph[1, grip.right_finger_mask] - ph[0, grip.right_finger_mask]).mean(0)
    torch.testing.assert_close(dl, torch.tensor([0.0, 0.03, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(dr, torch.tensor([0.0, -0.03, 0.0]), atol=1e-6, rtol=0)
    hand_pts = ~grip.finger_mask
    torch.testing.assert_close(P[1, hand_pts], P[0, hand_pts])
    # the finger points are the two fingers' only points, 50/50, exact mirrors
    assert grip.left_finger_mask.sum() == grip.right_finger_mask.sum() > 0
    assert not bool((grip.left_finger_mask & grip.right_finger_mask).any())


def test_analytic_jacobian_matches_autograd(grip):
    robot = RobotModel(RobotConfig(kind="gripper", links=("panda_link5", "panda_hand", "panda_leftfinger", "panda_rightfinger"), num_points=96), dtype=torch.float64)
    q = random_q(robot, 2, seed=3).double()
    P, J = robot.points_and_jacobian(q)
    for b in range(2):
        Ja = torch.autograd.functional.jacobian(lambda x: robot.fk_points(x)[0], q[b])  # (N, 3, dof)
        torch.testing.assert_close(J[b], Ja, atol=1e-10, rtol=0)
    # the arm-link points do not move with the wrist joints 6, 7 nor the fingers
    on5 = robot.point_link == 0
    assert float(J[:, on5][..., 5:].abs().max()) == 0.0
    # the generic tree path (used for URDFs the compiled fast path does not cover) gives the same
    P_fast = robot.fk_points(q)
    robot.fast.supported = False
    try:
        P_gen, J_gen = robot.points_and_jacobian(q)
        torch.testing.assert_close(robot.fk_points(q), P_fast, atol=1e-12, rtol=0)
        torch.testing.assert_close(P_gen, P, atol=1e-12, rtol=0)
        torch.testing.assert_close(J_gen, J, atol=1e-12, rtol=0)
        res = DLSIK(robot).solve(P_fast, robot.home_q)
        assert float(res.point_error.max()) < 1e-4
    finally:
        robot.fast.supported = True


@pytest.mark.parametrize("kind,links", [("gripper", None), ("paddle", None), ("gripper", ("panda_link3", "panda_link6", "panda_hand", "panda_leftfinger", "panda_rightfinger"))])
def test_gauss_newton_terms_from_moments_equal_explicit_jacobian(kind, links):
    robot = RobotModel(RobotConfig(kind=kind, links=links, num_points=128), dtype=torch.float64)
    assert robot.fast.supported and robot.fast.moments_ok  # the fast path is what the IK runs on
    q = random_q(robot, 3, seed=4).double()
    g = torch.Generator().manual_seed(1)
    target = robot.fk_points(q) + 0.02 * torch.randn(3, robot.num_points, 3, generator=g, dtype=torch.float64)
    r, E, JtJ, Jtr, aux = robot.gauss_newton_terms(q, target)
    _, J = robot.points_and_jacobian(q)  # (B, N, 3, dof)
    Jf = J.reshape(3, -1, robot.dof)
    N = robot.num_points
    torch.testing.assert_close(JtJ, Jf.transpose(1, 2) @ Jf / N, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(Jtr, (Jf.transpose(1, 2) @ r.reshape(3, -1, 1)).squeeze(-1) / N, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(E, (r * r).sum((1, 2)) / N)
    t2 = target + 0.01
    r2, E2, Jtr2 = robot.retarget(aux, t2)
    _, E2ref, _, Jtr2ref, _ = robot.gauss_newton_terms(q, t2)
    torch.testing.assert_close(E2, E2ref)
    torch.testing.assert_close(Jtr2, Jtr2ref, atol=1e-12, rtol=1e-9)


def test_points_deterministic_and_configurable():
    a = RobotModel(RobotConfig(seed=3, num_points=200))
    b = RobotModel(RobotConfig(seed=3, num_points=200))
    c = RobotModel(RobotConfig(seed=4, num_points=200))
    assert a.num_points == 200 and a.local_points.shape == (200, 3)
    torch.testing.assert_close(a.local_points, b.local_points, atol=0, rtol=0)
    assert not torch.allclose(a.local_points, c.local_points)
    counts = [int((a.point_link == i).sum()) for i in range(len(a.link_names))]
    assert min(counts) >= a.cfg.min_points_per_link and counts[0] > counts[1]  # hand has the largest area
    arm = RobotModel(RobotConfig(links=("panda_link6", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger")))
    assert arm.num_points == 256 and arm.link_names[0] == "panda_link6"
    cfg = RobotConfig(kind="paddle", num_points=128, seed=2, grasp_threshold=0.03)
    assert RobotConfig.from_dict(cfg.to_dict()) == cfg


def test_home_pose(grip, paddle):
    for robot in (grip, paddle):
        T = robot.tcp_pose(robot.home_q)[0]
        torch.testing.assert_close(T[:3, 3], torch.tensor(HOME_TCP), atol=1e-3, rtol=0)
        assert float(T[2, 2]) < -0.9999  # tool z axis points straight down
        assert bool(((robot.home_q >= robot.lower) & (robot.home_q <= robot.upper)).all())
    assert float(grip.home_q[-1]) == pytest.approx(FINGER_MAX)  # open


# ---------------------------------------------------------------- IK


def test_ik_recovers_random_configurations(grip):
    q_true = random_q(grip, 32, spread=0.4, seed=5)
    target = grip.fk_points(q_true)
    res = DLSIK(grip, IKConfig(max_iterations=50)).solve(target, grip.home_q.expand(32, -1))
    assert res.q.shape == (32, 1, grip.dof) and res.point_error.shape == (32, 1)
    assert float(res.point_error.mean()) < 1e-3 and float(res.point_error.max()) < 1e-3
    assert bool(((res.q >= grip.lower) & (res.q <= grip.upper)).all())
    # the finger joint is recovered from the finger points
    torch.testing.assert_close(res.q[:, 0, -1], q_true[:, -1], atol=2e-4, rtol=0)
    # reported error is the real error of the returned q
    err = (grip.fk_points(res.q[:, 0]) - target).norm(dim=-1).mean(1)
    torch.testing.assert_close(err, res.point_error[:, 0], atol=1e-6, rtol=0)


def test_ik_keeps_joint_limits_on_unreachable_targets():
    """Targets made by configurations 0.3 rad beyond a joint limit, IK warm-started at the limit (the
    operating regime: predicted motion runs into a limit): the IK stays inside the limits and gets as
    close as a bounded least-squares reference (scipy, trust-region reflective) from the same start."""
    from scipy.optimize import least_squares

    robot = RobotModel(RobotConfig(kind="gripper"), dtype=torch.float64)
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    g = torch.Generator().manual_seed(0)
    ik = DLSIK(robot, IKConfig(max_iterations=100))
    errs = []
    for j, side in ((3, +1), (1, +1), (0, -1), (5, +1)):
        q_bad = robot.home_q.clone()[None]
        q_bad[0, j] = (robot.upper[j] + 0.3) if side > 0 else (robot.lower[j] - 0.3)
        q_bad[0, :7] += 0.1 * torch.randn(7, generator=g, dtype=torch.float64)
        target = robot.fk_points(q_bad)
        q_start = robot.clamp(q_bad)
        res = ik.solve(target, q_start)
        assert bool(((res.q >= robot.lower - 1e-9) & (res.q <= robot.upper + 1e-9)).all())

        def f(x):
            return (robot.fk_points(torch.from_numpy(x)[None])[0] - target[0]).reshape(-1).numpy()

        def jac(x):
            return robot.points_and_jacobian(torch.from_numpy(x)[None])[1][0].reshape(-1, robot.dof).numpy()

        ref = least_squares(f, q_start[0].numpy(), jac=jac, bounds=(lo, hi))
        ref_err = float(np.linalg.norm(ref.fun.reshape(-1, 3), axis=1).mean())
        errs.append((float(res.point_error), ref_err))
        assert float(res.point_error) < 1.2 * ref_err + 2e-3, (j, float(res.point_error), ref_err)
    assert max(e[1] for e in errs) > 5e-3  # at least one target really is out of reach


@pytest.mark.parametrize("sigma", [0.002, 0.005])
def test_ik_noise_degrades_gracefully(grip, sigma):
    q_true = random_q(grip, 16, spread=0.3, seed=7)
    clean = grip.fk_points(q_true)
    g = torch.Generator().manual_seed(11)
    noisy = clean + sigma * torch.randn(clean.shape, generator=g)
    res = DLSIK(grip).solve(noisy, grip.home_q.expand(16, -1))
    expected = sigma * math.sqrt(8 / math.pi)  # mean norm of a 3-D N(0, sigma^2 I) vector
    ratio = res.point_error[:, 0] / expected
    assert bool(((ratio > 0.5) & (ratio < 1.5)).all()), ratio
    # the solution sits close to the truth: error to the CLEAN points well below the noise
    clean_err = (grip.fk_points(res.q[:, 0]) - clean).norm(dim=-1).mean(1)
    assert float(clean_err.max()) < 0.5 * expected
    assert bool(((res.q >= grip.lower) & (res.q <= grip.upper)).all())


@pytest.mark.parametrize("mode", ["sequential", "parallel"])
def test_horizon_ik_tracks_smooth_trajectory(grip, mode):
    B, H = 3, 8
    q0 = random_q(grip, B, spread=0.2, seed=9)
    g = torch.Generator().manual_seed(2)
    vel = (torch.rand(B, grip.dof, generator=g) * 2 - 1) * 0.04
    vel[:, -1] = -0.003
    qs = torch.stack([grip.clamp(q0 + vel * (h + 1)) for h in range(H)], 1)
    target = grip.fk_points(qs.reshape(-1, grip.dof)).reshape(B, H, grip.num_points, 3)
    res = DLSIK(grip, IKConfig(warm_start=mode)).solve(target, q0)
    assert res.q.shape == (B, H, grip.dof) and res.iterations.shape == (B, H)
    assert float(res.point_error.max()) < 1e-4
    steps = torch.cat([res.q[:, :1] - q0[:, None], res.q[:, 1:] - res.q[:, :-1]], 1)
    assert float(steps.abs().max()) < 0.15  # no jumps between consecutive steps (redundancy stays put)
    if mode == "sequential":
        assert int(res.iterations.max()) <= 4  # warm starts: few iterations per step


def test_batched_and_unbatched_agree(grip):
    q = random_q(grip, 4, seed=12)
    P = grip.fk_points(q)
    for b in range(4):
        torch.testing.assert_close(grip.fk_points(q[b]), P[b : b + 1], atol=1e-6, rtol=0)
    ik = DLSIK(grip)
    q0 = grip.home_q.expand(4, -1)
    res = ik.solve(P, q0)
    for b in range(4):
        one = ik.solve(P[b], grip.home_q)  # (N, 3) target, (dof,) q_init
        # same solution up to float32 round-off, which can drift along the arm's 1-D null space a little
        torch.testing.assert_close(one.q[0], res.q[b], atol=2e-3, rtol=0)
        torch.testing.assert_close(grip.fk_points(one.q[0, 0]), grip.fk_points(res.q[b, 0]), atol=2e-4, rtol=0)
        assert float(one.point_error.max()) < 1e-4 and float(res.point_error[b].max()) < 1e-4
    np.testing.assert_allclose(grip.gripper_width(P[0]).numpy(), grip.gripper_width(P)[:1].numpy(), atol=1e-7)


# ---------------------------------------------------------------- grasp


def test_gripper_width_and_grasp_threshold(grip):
    q = random_q(grip, 16, seed=13)
    P = grip.fk_points(q)
    torch.testing.assert_close(grip.gripper_width(P), 2 * q[:, -1], atol=2e-6, rtol=0)
    qq = grip.home_q.clone()[None].repeat(4, 1)
    qq[:, -1] = torch.tensor([0.035, 0.025, 0.015, 0.004])  # widths 0.07, 0.05 (open), 0.03, 0.008 (closed)
    pts = grip.fk_points(qq)
    assert grip.grasp_closed(pts).tolist() == [False, False, True, True]
    g = torch.Generator().manual_seed(0)
    noisy = pts + 0.003 * torch.randn(pts.shape, generator=g)  # 3 mm noise per point
    torch.testing.assert_close(grip.gripper_width(noisy), 2 * qq[:, -1], atol=2e-3, rtol=0)
    assert grip.grasp_closed(noisy).tolist() == [False, False, True, True]
    strict = RobotModel(RobotConfig(grasp_threshold=0.06))
    assert strict.grasp_closed(strict.fk_points(qq)).tolist() == [False, True, True, True]
    assert calibrate_grasp_threshold([0.08, 0.079], [0.01, 0.02]) == pytest.approx(0.0495)
    with pytest.raises(ValueError, match="overlap"):
        calibrate_grasp_threshold([0.03], [0.04])


def test_collision_boxes(grip, paddle):
    q = grip.home_q.clone()[None].repeat(2, 1)
    q[:, -1] = torch.tensor([0.01, 0.03])
    boxes = {name: (pose, he) for name, pose, he in grip.collision_boxes(q)}
    assert set(boxes) == {"left_finger_pad", "right_finger_pad"}
    (pl, hl), (pr, hr) = boxes["left_finger_pad"], boxes["right_finger_pad"]
    torch.testing.assert_close(hl, torch.tensor([0.00875, 0.0076, 0.00925]))
    # gap between the inner faces along the closing axis ~ 2 x finger joint (documented: within 0.04 mm)
    axis = grip.link_poses(q)["panda_hand"][:, :3, 1]
    centre_gap = ((pl[:, :3, 3] - pr[:, :3, 3]) * axis).sum(-1)
    torch.testing.assert_close(centre_gap - 2 * hl[1], 2 * q[:, -1], atol=5e-5, rtol=0)
    # pads sit around the TCP height (fingertips)
    tcp = grip.tcp_pose(q)
    assert float((pl[:, :3, 3] - tcp[:, :3, 3]).norm(dim=-1).max()) < 0.04
    (name, pose, he), = paddle.collision_boxes(paddle.home_q)
    assert name == "paddle_blade"
    torch.testing.assert_close(he, torch.tensor([0.06, 0.01, 0.03]))
    # blade lower edge centre = paddle TCP
    bottom = pose[0, :3, 3] + pose[0, :3, 2] * he[2]
    torch.testing.assert_close(bottom, paddle.tcp_pose(paddle.home_q)[0, :3, 3], atol=1e-6, rtol=0)


# ---------------------------------------------------------------- paddle + scripted helpers


def test_paddle_model(paddle):
    assert paddle.dof == 7 and len(paddle.joint_names) == 7
    assert paddle.link_names == ["panda_paddle"] and not bool(paddle.finger_mask.any())
    q_true = random_q(paddle, 8, spread=0.4, seed=21)
    res = DLSIK(paddle).solve(paddle.fk_points(q_true), paddle.home_q.expand(8, -1))
    assert float(res.point_error.max()) < 1e-3
    with pytest.raises(ValueError, match="fingers"):
        paddle.gripper_width(paddle.fk_points(q_true))
    # blade points span the 0.12 m blade
    P = paddle.fk_points(paddle.home_q)[0]
    assert 0.11 < float(P[:, 0].max() - P[:, 0].min()) < 0.125


@pytest.mark.parametrize("kind", ["gripper", "paddle"])
def test_solve_tcp_and_points_at_tcp(kind, grip, paddle):
    robot = grip if kind == "gripper" else paddle
    pos = torch.tensor([[0.45, 0.1, 0.15], [0.6, -0.15, 0.05], [0.4, 0.0, 0.3]])
    yaw = torch.tensor([0.0, 0.6, -1.0])
    q0 = robot.home_q.expand(3, -1)
    opening = torch.tensor([0.04, 0.01, 0.0]) if kind == "gripper" else None
    q = robot.solve_tcp(pos, yaw, q0, opening=opening)
    T = robot.tcp_pose(q)
    torch.testing.assert_close(T[:, :3, 3], pos, atol=1e-3, rtol=0)
    assert float(T[:, 2, 2].max()) < -0.999  # pointing down
    x_axis = T[:, :3, 0]
    torch.testing.assert_close(torch.atan2(x_axis[:, 1], x_axis[:, 0]), yaw, atol=2e-3, rtol=0)
    # points_at_tcp agrees with FK at the solution
    torch.testing.assert_close(robot.points_at_tcp(T, opening), robot.fk_points(q), atol=1e-5, rtol=0)
    if kind == "gripper":
        torch.testing.assert_close(q[:, -1], opening, atol=1e-4, rtol=0)
        keep = robot.solve_tcp(pos[0], 0.3, robot.home_q, pitch_down=False)
        Tk = robot.tcp_pose(keep)
        torch.testing.assert_close(Tk[0, :3, 3], pos[0], atol=1e-3, rtol=0)


# ---------------------------------------------------------------- validation


def test_input_validation(grip):
    with pytest.raises(ValueError, match="shape"):
        grip.fk_points(torch.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        grip.fk_points(torch.zeros(2, 3, grip.dof))
    with pytest.raises(ValueError, match="NaN"):
        grip.fk_points(torch.full((grip.dof,), float("nan")))
    ik = DLSIK(grip)
    P = grip.fk_points(grip.home_q)
    with pytest.raises(ValueError, match="target_points"):
        ik.solve(P[:, :10], grip.home_q)
    bad = P.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        ik.solve(bad, grip.home_q)
    with pytest.raises(ValueError, match="batch"):
        ik.solve(P.expand(3, -1, -1), grip.home_q.expand(2, -1))
    with pytest.raises(ValueError, match="points"):
        grip.gripper_width(torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="kind"):
        RobotConfig(kind="hand")
    with pytest.raises(ValueError, match="num_points"):
        RobotConfig(num_points=2)
    with pytest.raises(ValueError, match="grasp_threshold"):
        RobotConfig(grasp_threshold=0.5)
    with pytest.raises(ValueError, match="unknown link"):
        RobotModel(RobotConfig(links=("panda_link9",)))
    with pytest.raises(ValueError, match="warm_start"):
        IKConfig(warm_start="random")
    with pytest.raises(ValueError, match="damping"):
        IKConfig(damping=-1.0)


def test_cli_round_trip(capsys):
    from defwam.cli import main

    assert main(["robot", "--kind", "gripper", "--trials", "4"]) == 0
    out = capsys.readouterr().out
    assert "N_r = 256" in out and "mean point error" in out and "joint limits kept: True" in out
    assert main(["robot", "--kind", "paddle", "--trials", "2", "--num-points", "128"]) == 0
    assert main(["robot", "--trials", "0"]) == 2  # bad input: clear error, exit 2


def test_no_null_space_drift_over_a_long_rollout(grip):
    """Receding-horizon IK on a periodic TCP path: after each period the joints come back (the posture
    term holds the elbow, which the points cannot see); the point error stays at the tolerance level."""
    ik = DLSIK(grip)
    period, H = 25, 8

    def targets(k):
        Ts, ops = [], []
        for h in range(1, H + 1):
            a = 2 * math.pi * (k + h) / period
            pos = torch.tensor([[0.5 + 0.15 * math.cos(a), 0.2 * math.sin(2 * a), 0.15 + 0.08 * math.sin(a)]])
            Ts.append(grip.tcp_target(pos, torch.tensor([0.8 * math.sin(a)])))
            ops.append(0.02 + 0.015 * math.sin(a))
        return torch.stack([grip.points_at_tcp(T, torch.tensor([o])) for T, o in zip(Ts, ops)], 1)

    q = grip.home_q[None].clone()
    seen, worst = [], 0.0
    for k in range(3 * period):
        res = ik.solve(targets(k), q)
        q = res.q[:, 0]
        worst = max(worst, float(res.point_error[0, 0]))
        if k % period == period - 1:
            seen.append(q[0].clone())
    assert worst < 2e-4
    torch.testing.assert_close(seen[2], seen[1], atol=2e-3, rtol=0)
    assert float((seen[2][:7] - grip.home_q[:7]).abs().max()) < 1.0


def test_device_dtype_round_trip_and_rigid_tcp_check():
    robot = RobotModel(RobotConfig(kind="gripper", links=("panda_link6", "panda_hand", "panda_leftfinger", "panda_rightfinger"), num_points=96))
    q = random_q(robot, 2, seed=30)
    P32 = robot.fk_points(q)
    robot.to("cpu", torch.float64)
    assert robot.local_points.dtype == torch.float64 and robot.home_q.dtype == torch.float64
    P64 = robot.fk_points(q.double())
    assert P64.dtype == torch.float64
    torch.testing.assert_close(P64.float(), P32, atol=1e-6, rtol=0)
    # panda_link6 is not rigidly attached to the TCP: points_at_tcp must refuse
    with pytest.raises(ValueError, match="rigidly"):
        robot.points_at_tcp(robot.tcp_pose(q))
