"""``defwam sim``: step a simulator with a scripted motion; optionally record a .viser file / PNG snapshot.

    defwam sim --task rope --seed 0 --record out.viser [--steps N] [--snapshot out.png] [--partial]

rope: grasp a third along the rope, lift, drag, lower, release. rope-hang: grasp the middle, carry it
across the peg, release (draped). granular: one paddle push stroke through the sand.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from defwam.tasks import task_names

    p.add_argument("--task", "--env", dest="task", choices=task_names(), default="rope",
                   help="task (--env: the old name, still accepted)")
    p.add_argument("--seed", type=int, default=0, help="reset seed")
    p.add_argument("--steps", type=int, default=None, help="control steps (default: the whole scripted motion; more steps hold the last target)")
    p.add_argument("--record", type=str, default=None, help="write a viser recording (.viser) here")
    p.add_argument("--snapshot", type=str, default=None, help="write a PNG with 5 frames of the episode here")
    p.add_argument("--partial", action="store_true", help="partial observation (camera-visible particles; hidden ones grey)")
    p.add_argument("--device", type=str, default="cpu", help='"cpu" or "cuda"')
    p.add_argument("--num-particles", type=int, default=None, help="override the particle count")


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np
    import torch

    from defwam.sim.scripted import run_plan
    from defwam.tasks import get_task

    if args.steps is not None and not (1 <= args.steps <= 100000):
        raise ValueError(f"--steps={args.steps}: in [1, 100000]")
    if args.record is not None and not args.record.endswith(".viser"):
        raise ValueError(f"--record={args.record!r}: the file name must end in .viser")
    torch.set_num_threads(1)
    task = get_task(args.task)
    over = task.num_particles_override(args.num_particles) if args.num_particles is not None else {}
    env = task.make_env(device=args.device, partial=args.partial, **over)
    obs0 = env.reset(args.seed)
    plan = task.demo_plan(env, obs0)
    if args.steps is not None:
        total = sum(w.steps for w in plan)
        if args.steps < total:  # truncate the plan
            left, cut = args.steps, []
            for w in plan:
                if left <= 0:
                    break
                w.steps = min(w.steps, left)
                left -= w.steps
                cut.append(w)
            plan = cut
        elif args.steps > total:
            import copy

            hold = copy.deepcopy(plan[-1])
            hold.steps = args.steps - total
            plan.append(hold)
    t0 = time.perf_counter()
    observations = [obs0] + run_plan(env, plan)
    dt = time.perf_counter() - t0
    x = np.stack([o.scene_points[0] for o in observations])
    print(f"task={args.task} seed={args.seed} scene={env.scene_info[0]} steps={len(observations) - 1} wall={dt:.2f}s (incl. IK)")
    print(f"finite={bool(np.isfinite(x).all())} scene points N_s={x.shape[1]} robot points N_r={env.num_robot_points} obstacle points N_o={env.num_obstacle_points}")
    if task.material == "rope":
        seg = np.linalg.norm(np.diff(x, axis=1), axis=2) / env.cfg.rope.segment_length
        held = [int(o.held[0].sum()) for o in observations]
        print(f"segment length / rest: min {seg.min():.3f} max {seg.max():.3f}; max beads held {max(held)}; max rope height {x[:, :, 2].max():.3f} m")
    else:
        print(f"sand centre of mass: start {np.round(x[0].mean(0), 4).tolist()} end {np.round(x[-1].mean(0), 4).tolist()}; max height {x[-1, :, 2].max():.3f} m")
    if args.partial:
        print(f"visible fraction: first {observations[0].visible.mean():.3f} last {observations[-1].visible.mean():.3f}")
    if args.record:
        from defwam.sim.record import write_viser

        path = write_viser(args.record, env, observations)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB, {len(observations)} frames at 10 Hz)")
    if args.snapshot:
        from defwam.sim.record import snapshot_png

        n = len(observations)
        path = snapshot_png(args.snapshot, env, observations, sorted({0, n // 4, n // 2, (3 * n) // 4, n - 1}), title=f"{args.task} seed {args.seed}",
                            elev=20.0)
        print(f"wrote {path}")
    return 0
