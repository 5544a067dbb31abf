"""Simulator throughput: control frames/s and substeps/s for rope and granular, default size and 10x
particles, E = 1 / 16 / 64 batched environments (full Env.step: kinematic robot + FK + physics + grasp +
observation), plus the physics alone (sim.step_frame).

    .venv/bin/python bench/sim.py [--device cpu|cuda] [--threads 1] [--budget 3.0] [--tasks rope,granular]
        [--sizes 1,10] [--envs 1,16,64]

"env frames/s" = E x (Env.step calls per second): simulated 0.1 s frames of one environment per wall
second; "cpu" columns divide by this process's CPU time instead of wall time (on a shared, loaded machine
they approximate one uncontended core: Warp's CPU kernels and torch with --threads 1 are single-threaded).
10x rope: 800 beads on the same 0.5 m rope. 10x sand: 30000 particles with the grid refined by
10^(1/3) (same particles per cell) and the substeps raised to keep the CFL number. Prints a table, then one
JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _config(task: str, size: int) -> dict:
    from defwam.tasks import get_task

    if size == 1:
        return {}
    if get_task(task).material == "sand":
        s = size ** (1.0 / 3.0)
        from defwam.sim.config import GranularConfig

        g = GranularConfig()
        interior_xy = (g.grid_res - 2 * g.pad) * s
        interior_z = (g.grid_res_z - 2 * g.pad) * s
        return {"granular": {"num_particles": g.num_particles * size, "grid_res": int(round(interior_xy)) + 2 * g.pad,
                             "grid_res_z": int(round(interior_z)) + 2 * g.pad, "substeps": int(math.ceil(g.substeps * s)), "settle_frames": 1}}
    from defwam.sim.config import RopeConfig

    return {"rope": {"num_particles": RopeConfig().num_particles * size}}


def bench_one(task: str, size: int, E: int, device: str, budget: float) -> dict:
    import numpy as np
    import torch

    from defwam.sim import Action
    from defwam.tasks import get_task, make_env

    over = _config(task, size)
    if get_task(task).material == "sand":
        over.setdefault("granular", {})
        over["granular"]["settle_frames"] = 1
    env = make_env(task, num_envs=E, device=device, **over)
    with torch.no_grad():
        q_low = env.robot.solve_tcp(torch.tensor([0.5, 0.0, 0.03], dtype=torch.float64), 0.0, torch.from_numpy(env.home_q))[0].numpy()
    env.reset(seed=0, scene_config={"q": q_low})
    rng = np.random.default_rng(0)

    def action():
        tg = q_low[None] + rng.uniform(-0.15, 0.15, size=(E, env.dof))
        if env.is_gripper:
            tg[:, -1] = rng.uniform(0, 0.04, size=E)
        return Action(np.clip(tg, env.lower, env.upper).astype(np.float32), rng.uniform(size=E) < 0.5)

    env.step(action())  # warm-up (kernel load)
    times, cpu = [], []
    t_end = time.perf_counter() + budget
    while True:
        a = action()
        t0, c0 = time.perf_counter(), time.process_time()
        env.step(a)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if time.perf_counter() > t_end or len(times) >= 200:
            break
    phys, pcpu = [], []
    t_end = time.perf_counter() + budget / 2
    while True:
        t0, c0 = time.perf_counter(), time.process_time()
        env.sim.step_frame()
        env.sim.positions()  # sync
        phys.append(time.perf_counter() - t0)
        pcpu.append(time.process_time() - c0)
        if time.perf_counter() > t_end or len(phys) >= 200:
            break
    substeps = get_task(task).material_config(env.cfg).substeps
    med, cmed = statistics.median(times), statistics.median(cpu)
    pmed, pcmed = statistics.median(phys), statistics.median(pcpu)
    return {
        "task": task, "size": f"{size}x", "particles": env.num_scene_points, "E": E, "substeps": substeps,
        "step_ms": 1e3 * med, "step_cpu_ms": 1e3 * cmed, "steps_per_s": 1.0 / med, "env_frames_per_s": E / med,
        "env_frames_per_cpu_s": E / cmed, "substeps_per_s": E * substeps / med, "substeps_per_cpu_s": E * substeps / cmed,
        "physics_env_frames_per_s": E / pmed, "physics_env_frames_per_cpu_s": E / pcmed, "samples": len(times),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (Warp CPU kernels are single-threaded)")
    ap.add_argument("--budget", type=float, default=3.0, help="seconds of timing per configuration (at least one step)")
    ap.add_argument("--tasks", default="rope,granular")
    ap.add_argument("--sizes", default="1,10")
    ap.add_argument("--envs", default="1,16,64")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    rows = []
    for task in args.tasks.split(","):
        for size in [int(s) for s in args.sizes.split(",")]:
            for E in [int(e) for e in args.envs.split(",")]:
                r = bench_one(task, size, E, args.device, args.budget)
                rows.append(r)
                print(f"{r['task']:9s} {r['size']:>4s} N={r['particles']:6d} E={E:3d} | step {r['step_ms']:9.2f} ms wall {r['step_cpu_ms']:9.2f} ms cpu | "
                      f"env frames/s {r['env_frames_per_s']:8.1f} wall {r['env_frames_per_cpu_s']:8.1f} cpu | substeps/s {r['substeps_per_s']:9.0f} wall "
                      f"{r['substeps_per_cpu_s']:9.0f} cpu | physics-only env frames/s {r['physics_env_frames_per_s']:8.1f} wall "
                      f"{r['physics_env_frames_per_cpu_s']:8.1f} cpu (n={r['samples']})", flush=True)
    print(json.dumps({"bench": "sim", "device": args.device, "threads": args.threads, "machine": platform.processor() or platform.machine(),
                      "rows": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()} for r in rows]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
