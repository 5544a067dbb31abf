"""Benchmark: DefWAM policy control step (predict + IK) and steering steps (K samples x D depth).

Rope scale by default: N_r robot points (RobotModel default), 80 rope particles, 80 goal points, H = 8.
The model is a randomly initialised DefWAM of ``--preset`` (or ``--checkpoint``); timings do not depend
on the weights. A control step = one ``DefWAMPolicy.plan`` (predict + H-step warm-started IK + grasp);
a steering step = one ``steer`` call (D batched forwards of K samples + point-space collision checks
against ``--obstacle-points`` obstacle points) and then the same IK.

    .venv/bin/python bench/policy.py [--device cuda] [--threads 2] [--preset small] [--repeats 7]

Prints a table (wall-time median and min over repeats, and the median process CPU time, which other load
on a shared machine disturbs least; on CUDA the CPU time is not the GPU time) and,
as the last line, one JSON object of the figures (milliseconds).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", default="small", choices=["tiny", "small", "base"])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--scene-points", type=int, default=80)
    ap.add_argument("--goal-points", type=int, default=80)
    ap.add_argument("--obstacle-points", type=int, default=384)
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--samples", default="1,4,16")
    ap.add_argument("--depths", default="1,4")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from defwam.model import DefWAM, DefWAMConfig, load_checkpoint
    from defwam.policy.policy import DefWAMPolicy, PolicyConfig
    from defwam.policy.steering import SteeringConfig, steer
    from defwam.robot import RobotConfig, RobotModel
    from defwam.sim.types import Observation

    dev = torch.device(args.device)
    if args.checkpoint:
        model, _ = load_checkpoint(args.checkpoint, device=args.device)
    else:
        torch.manual_seed(0)
        model = DefWAM(DefWAMConfig(preset=args.preset, horizon=args.horizon)).to(dev).eval()
    robot = RobotModel(RobotConfig(kind="gripper"), device=args.device)
    rng = np.random.default_rng(0)
    q = robot.home_q[None]
    rp = robot.fk_points(q).cpu().numpy()
    N_s = args.scene_points
    scene = (np.array([0.5, 0.0, 0.01]) + rng.normal(0, 0.05, (1, N_s, 3))).astype(np.float32)
    obst = (np.array([0.5, 0.2, 0.15]) + rng.normal(0, 0.03, (1, args.obstacle_points, 3))).astype(np.float32)
    obs = Observation(robot_points=rp, scene_points=scene, visible=np.ones((1, N_s), bool), obstacle_points=obst,
                      joints=q.cpu().numpy(), grasp=np.zeros(1, bool), held=np.zeros((1, N_s), bool),
                      particle_vel=np.zeros((1, N_s, 3), np.float32), t=0)
    goal = (np.array([0.5, 0.0, 0.01]) + rng.normal(0, 0.05, (args.goal_points, 3))).astype(np.float32)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def timeit(fn, repeats):
        fn()  # warm-up
        fn()
        ts, cs = [], []
        for _ in range(repeats):
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            sync()
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
        mins.append(1e3 * min(ts))
        cpus.append(1e3 * statistics.median(cs))
        return 1e3 * statistics.median(ts)

    rows = []
    mins: list[float] = []
    cpus: list[float] = []  # process CPU time (all threads): robust to other load on a shared machine
    pol = DefWAMPolicy(model, robot, PolicyConfig(device=args.device))
    pol.reset(obs, goal)
    parts = {}

    def control():
        p = pol.plan(obs)
        parts.setdefault("predict", []).append(p["predict_s"])
        parts.setdefault("ik", []).append(p["ik_s"])

    t_ctrl = timeit(control, args.repeats)
    pred_ms = 1e3 * statistics.median(parts["predict"])
    ik_ms = 1e3 * statistics.median(parts["ik"])
    rows.append(("control step (predict + IK)", 1, 1, t_ctrl, mins[-1], cpus[-1], pred_ms, ik_ms))
    results = {"control_step_ms": t_ctrl, "control_step_min_ms": mins[-1], "control_step_cpu_ms": cpus[-1], "predict_ms": pred_ms, "ik_ms": ik_ms, "steer": {}}

    r = torch.from_numpy(rp).to(dev)
    s = torch.from_numpy(scene).to(dev)
    robot_hist = torch.stack([r, r], 1)
    scene_hist = torch.stack([s, s], 1)
    g = torch.from_numpy(goal).to(dev)[None]
    for D in [int(x) for x in args.depths.split(",")]:
        base, base_cpu = None, None
        ks = [int(x) for x in args.samples.split(",")]
        first_k = ks[0]
        for K in ks:
            cfg = SteeringConfig(samples=K, depth=D, sigma=0.02)
            t = timeit(lambda: steer(model, robot_hist, scene_hist, g, [obst[0]], cfg), args.repeats)
            base = base or t
            rows.append(("steering (predict + collision)", K, D, t, mins[-1], cpus[-1], float("nan"), float("nan")))
            results["steer"][f"K{K}_D{D}_ms"] = t
            results["steer"][f"K{K}_D{D}_min_ms"] = mins[-1]
            results["steer"][f"K{K}_D{D}_cpu_ms"] = cpus[-1]
            base_cpu = cpus[-1] if K == first_k else base_cpu
            results["steer"][f"K{K}_D{D}_ratio_vs_K1"] = t / base
            results["steer"][f"K{K}_D{D}_cpu_ratio_vs_K1"] = cpus[-1] / base_cpu
        # the whole steering control step: steer + IK through the policy
        pol_s = DefWAMPolicy(model, robot, PolicyConfig(device=args.device, steer=True,
                                                           steering=SteeringConfig(samples=16, depth=D)))
        pol_s.reset(obs, goal)
        t = timeit(lambda: pol_s.plan(obs), args.repeats)
        rows.append(("steered control step (K=16) + IK", 16, D, t, mins[-1], cpus[-1], float("nan"), float("nan")))
        results["steer"][f"control_K16_D{D}_ms"] = t

    dev_name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or platform.machine()
    print(f"policy benchmark: device {args.device} ({dev_name}), torch threads {args.threads}, "
          f"preset {'checkpoint' if args.checkpoint else args.preset}, N_r {robot.num_points}, N_s {N_s}, "
          f"N_g {args.goal_points}, N_o {args.obstacle_points}, H {args.horizon}, median of {args.repeats}")
    print(f"{'what':36s} {'K':>3s} {'D':>3s} {'median ms':>10s} {'min ms':>8s} {'cpu ms':>8s} {'predict':>8s} {'IK':>6s}")
    for name, K, D, t, mn, cpu, p, i in rows:
        print(f"{name:36s} {K:3d} {D:3d} {t:10.1f} {mn:8.1f} {cpu:8.1f} {p:8.1f} {i:6.1f}")
    results.update({"device": args.device, "threads": args.threads, "preset": None if args.checkpoint else args.preset,
                    "num_robot_points": robot.num_points, "num_scene_points": N_s, "horizon": args.horizon})
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
