"""Robot model benchmark: FK points, FK + Jacobian, and point IK (one step and H-step warm-started).

    .venv/bin/python bench/robot.py [--device cpu|cuda] [--threads 1] [--kind gripper|paddle]

Prints a table, then one JSON object with every figure as the last line. Times are medians over
``--repeats`` calls (after a warm-up). "IK H=8" is one control step of the policy: 8 target point sets
along a smooth joint trajectory (consecutive steps ~1.5 cm apart at the TCP), solved from the current
joints with per-step warm starts; "noisy" adds N(0, sigma^2) per-point noise to the targets (as in a
predicted robot flow).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--kind", choices=["gripper", "paddle"], default="gripper")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--batches", default="1,16,64")
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--noise", type=float, default=0.002, help="metres, per-point noise of the 'noisy' IK case")
    args = ap.parse_args()

    import torch

    from defwam.robot import DLSIK, IKConfig, RobotConfig, RobotModel

    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda requested but CUDA is not available")
    sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
    robot = RobotModel(RobotConfig(kind=args.kind), device=dev)
    batches = [int(b) for b in args.batches.split(",")]
    H = args.horizon

    mins = {}

    def timeit(fn, n=args.repeats, key=None):
        fn()
        sync()
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            sync()
            ts.append(time.perf_counter() - t0)
        if key:
            mins[key] = min(ts) * 1e3  # on a shared machine the minimum shows the unpreempted cost
        return statistics.median(ts) * 1e3

    g = torch.Generator().manual_seed(0)

    def rand_q(B, spread):
        q = robot.home_q.cpu() + (torch.rand(B, robot.dof, generator=g) * 2 - 1) * spread
        if robot.kind == "gripper":
            q[:, -1] = torch.rand(B, generator=g) * 0.04
        return robot.clamp(q.to(dev))

    rows, fig = [], {"device": str(dev), "threads": args.threads, "kind": args.kind, "num_points": robot.num_points,
                     "dof": robot.dof, "horizon": H, "torch": torch.__version__, "machine": platform.machine()}
    for B in batches:
        q = rand_q(B, 0.3)
        pkq = torch.cat([q, q[:, -1:]], 1) if robot.kind == "gripper" else q
        t_fk = timeit(lambda: robot.fk_points(q))
        t_fkj = timeit(lambda: robot.points_and_jacobian(q))
        t_pk = timeit(lambda: robot.pk_chain.to(device=dev).forward_kinematics(pkq))
        tgt0 = robot.fk_points(q)
        t_gn = timeit(lambda: robot.gauss_newton_terms(q, tgt0))
        # one IK step: target = FK of a config ~one control step away (0.05 rad per joint), from q
        q_next = robot.clamp(q + (torch.rand(B, robot.dof, generator=g).to(dev) * 2 - 1) * 0.05)
        tgt1 = robot.fk_points(q_next)
        ik = DLSIK(robot)
        r1 = ik.solve(tgt1, q)
        t_ik1 = timeit(lambda: ik.solve(tgt1, q))
        # H-step trajectory (smooth joint velocity), warm-started
        vel = (torch.rand(B, robot.dof, generator=g).to(dev) * 2 - 1) * 0.03
        if robot.kind == "gripper":
            vel[:, -1] = -0.002
        qs = torch.stack([robot.clamp(q + vel * (h + 1)) for h in range(H)], 1)
        tgtH = robot.fk_points(qs.reshape(-1, robot.dof)).reshape(B, H, robot.num_points, 3)
        noisy = tgtH + args.noise * torch.randn(tgtH.shape, generator=g).to(dev)
        res = {}
        for mode in ("sequential", "parallel", "auto"):
            ikm = DLSIK(robot, IKConfig(warm_start=mode))
            rH = ikm.solve(tgtH, q)
            rN = ikm.solve(noisy, q)
            res[mode] = dict(
                t=timeit(lambda: ikm.solve(tgtH, q), max(5, args.repeats // 3), key=f"{mode}{B}"),
                t_noisy=timeit(lambda: ikm.solve(noisy, q), max(5, args.repeats // 3)),
                iters=float(rH.iterations.float().mean()), iters_max=int(rH.iterations.max()),
                err=float(rH.point_error.mean()), err_max=float(rH.point_error.max()),
                iters_noisy=float(rN.iterations.float().mean()), err_noisy=float(rN.point_error.mean()),
            )
        # cold start: random configs (home +- 0.4 rad) from home
        qc = rand_q(B, 0.4)
        tc = robot.fk_points(qc)
        ikc = DLSIK(robot, IKConfig(max_iterations=100))
        rc = ikc.solve(tc, robot.home_q.expand(B, -1))
        fig[f"B{B}"] = dict(
            fk_ms=t_fk, fk_jac_ms=t_fkj, gn_terms_ms=t_gn, pk_fk_all_frames_ms=t_pk, ik_step_ms=t_ik1,
            ik_step_iters=float(r1.iterations.float().mean()), ik_step_err_m=float(r1.point_error.mean()),
            ikH_seq_ms=res["sequential"]["t"], ikH_seq_min_ms=mins[f"sequential{B}"], ikH_par_min_ms=mins[f"parallel{B}"], ikH_seq_iters_per_step=res["sequential"]["iters"],
            ikH_seq_iters_max=res["sequential"]["iters_max"], ikH_seq_err_m=res["sequential"]["err"],
            ikH_seq_err_max_m=res["sequential"]["err_max"], ikH_seq_noisy_ms=res["sequential"]["t_noisy"],
            ikH_seq_noisy_iters=res["sequential"]["iters_noisy"], ikH_seq_noisy_err_m=res["sequential"]["err_noisy"],
            ikH_par_ms=res["parallel"]["t"], ikH_par_iters_per_step=res["parallel"]["iters"],
            ikH_par_err_m=res["parallel"]["err"], ikH_par_noisy_ms=res["parallel"]["t_noisy"],
            ikH_par_noisy_err_m=res["parallel"]["err_noisy"],
            ikH_auto_ms=res["auto"]["t"], ikH_auto_min_ms=mins[f"auto{B}"], ikH_auto_err_m=res["auto"]["err"],
            ikH_auto_noisy_ms=res["auto"]["t_noisy"],
            cold_iters=float(rc.iterations.float().mean()), cold_iters_max=int(rc.iterations.max()),
            cold_err_m=float(rc.point_error.mean()), cold_err_max_m=float(rc.point_error.max()),
        )
        rows.append((B, fig[f"B{B}"]))

    print(f"robot benchmark: kind={args.kind} N_r={robot.num_points} dof={robot.dof} device={dev} threads={args.threads} "
          f"H={H} noise={args.noise} m torch={torch.__version__}")
    hdr = f"{'B':>3} | {'FK':>7} {'FK+J':>7} {'GN':>7} {'pk FK':>7} | {'IK 1 step':>9} {'it':>4} {'err um':>7} | " \
          f"{'IK H seq':>8} {'it/st':>5} {'err um':>7} {'noisy':>7} {'err um':>7} | {'IK H par':>8} {'it/st':>5} {'err um':>7} | {'IK H auto':>9} {'noisy':>7} | {'cold it':>7} {'err um':>7}"
    print("times in ms (median), errors = mean point error in micrometres; FK = fk_points, FK+J = points + explicit "
          "Jacobian, GN = points + J^T J, J^T r from moments (one IK iteration's evaluation), pk FK = pytorch-kinematics "
          "forward_kinematics (all frames); it/st = LM iterations per horizon step")
    print(hdr)
    print("-" * len(hdr))
    for B, f in rows:
        print(f"{B:>3} | {f['fk_ms']:7.3f} {f['fk_jac_ms']:7.3f} {f['gn_terms_ms']:7.3f} {f['pk_fk_all_frames_ms']:7.3f} | {f['ik_step_ms']:9.2f} "
              f"{f['ik_step_iters']:4.1f} {1e6 * f['ik_step_err_m']:7.2f} | {f['ikH_seq_ms']:8.2f} {f['ikH_seq_iters_per_step']:5.2f} "
              f"{1e6 * f['ikH_seq_err_m']:7.2f} {f['ikH_seq_noisy_ms']:7.2f} {1e6 * f['ikH_seq_noisy_err_m']:7.0f} | {f['ikH_par_ms']:8.2f} "
              f"{f['ikH_par_iters_per_step']:5.2f} {1e6 * f['ikH_par_err_m']:7.2f} | {f['ikH_auto_ms']:9.2f} {f['ikH_auto_noisy_ms']:7.2f} | {f['cold_iters']:7.1f} {1e6 * f['cold_err_m']:7.2f}")
    exp = args.noise * math.sqrt(8 / math.pi)
    print(f"(noisy: expected mean point error of the noise alone {1e6 * exp:.0f} um; target: IK H={H}, B=1 <= 20 ms; "
          f"min over repeats, IK H seq / par / auto: " + ", ".join(f"B={B} {f['ikH_seq_min_ms']:.2f} / {f['ikH_par_min_ms']:.2f} / {f['ikH_auto_min_ms']:.2f}" for B, f in rows) + " ms)")
    print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
