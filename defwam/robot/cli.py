"""``defwam robot``: print the robot model summary and run an FK -> IK round trip on random configurations."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", choices=["gripper", "paddle"], default="gripper", help="robot (default: gripper)")
    parser.add_argument("--num-points", type=int, default=256, help="N_r robot points (default 256)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the point sampling and the random configs")
    parser.add_argument("--trials", type=int, default=16, help="random configurations for the IK round trip (default 16)")
    parser.add_argument("--spread", type=float, default=0.3, help="rad; configs are home + U(-spread, spread) per joint, clamped")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")


def run(args: argparse.Namespace) -> int:
    if args.trials < 1 or args.trials > 100_000:
        raise ValueError(f"--trials must be in [1, 100000], got {args.trials}")
    if not (0.0 <= args.spread <= 3.0):
        raise ValueError(f"--spread must be in [0, 3] rad, got {args.spread}")
    import time

    import torch

    from defwam.robot import DLSIK, IKConfig, RobotConfig, RobotModel

    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but CUDA is not available")
    robot = RobotModel(RobotConfig(kind=args.kind, num_points=args.num_points, seed=args.seed), device=args.device)
    print(robot.summary())
    g = torch.Generator().manual_seed(args.seed)
    q_true = robot.clamp(robot.home_q.cpu() + (torch.rand(args.trials, robot.dof, generator=g) * 2 - 1) * args.spread).to(robot.device)
    if robot.kind == "gripper":
        q_true[:, -1] = torch.rand(args.trials, generator=g).to(robot.device) * 0.04
    target = robot.fk_points(q_true)
    ik = DLSIK(robot, IKConfig(max_iterations=100))
    t0 = time.perf_counter()
    res = ik.solve(target, robot.home_q.expand(args.trials, -1))
    dt = time.perf_counter() - t0
    err = res.point_error[:, 0]
    print(f"\nFK -> IK round trip: {args.trials} random configs (home +- {args.spread} rad), IK from home_q")
    print(f"{'trial':>5} {'point err [mm]':>15} {'iters':>6} {'max |dq| [rad]':>15}" + ("  width true/est [mm]" if robot.kind == "gripper" else ""))
    widths = robot.gripper_width(target) if robot.kind == "gripper" else None
    for i in range(args.trials):
        line = f"{i:>5} {1000 * err[i].item():>15.4f} {int(res.iterations[i, 0]):>6} {(res.q[i, 0] - q_true[i]).abs().max().item():>15.4f}"
        if widths is not None:
            line += f"  {2000 * q_true[i, -1].item():8.3f} / {1000 * widths[i].item():8.3f}"
        print(line)
    inside = bool(((res.q >= robot.lower - 1e-6) & (res.q <= robot.upper + 1e-6)).all())
    print(f"mean point error {1000 * err.mean().item():.4f} mm, max {1000 * err.max().item():.4f} mm, "
          f"joint limits kept: {inside}, IK time {1000 * dt:.1f} ms for B={args.trials}")
    return 0 if (err.max().item() < 1e-3 and inside) else 1
