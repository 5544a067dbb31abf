"""Play-data generation throughput: episodes per minute per env (one process, E batched envs).

    .venv/bin/python bench/datagen.py [--envs rope,rope-hang,granular] [--episodes 4] [--steps 100]
        [--batch 1] [--device cpu|cuda] [--threads 1] [--repeats 1]

Each (env, batch) row builds the env once (warm-up episode batch not timed: Warp compiles / caches
kernels), then times ``repeats`` runs of ``episodes`` episodes written to a temporary zarr dataset
(simulation + scripted policy + IK + compressed writes) and reports the median. The last line is one
JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", default="rope,rope-hang,granular")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per timed run")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batch", default="1", help="comma list of E values, e.g. 1,4,16")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from defwam.data import storage
    from defwam.data.generate import DatagenConfig, generate_ids, make_env_and_robot, run_batch

    rows = []
    for task in [t for t in args.envs.split(",") if t]:
        for E in [int(b) for b in args.batch.split(",") if b]:
            tmp = tempfile.mkdtemp(prefix=f"bench_datagen_{task}_")
            try:
                cfg = DatagenConfig(task=task, episodes=max(args.episodes, E), out=tmp, steps=args.steps, batch=E,
                                    device=args.device, threads=args.threads)
                t0 = time.perf_counter()
                env, robot = make_env_and_robot(cfg, E)
                t_build = time.perf_counter() - t0
                t0 = time.perf_counter()
                run_batch(env, robot, cfg, list(range(10_000, 10_000 + E)))  # warm-up (kernel compile / caches)
                t_warm = time.perf_counter() - t0
                del env
                times, grasps, eps_done = [], [], 0
                for r in range(args.repeats):
                    sub = os.path.join(tmp, f"run{r}")
                    storage.ensure_root(sub)
                    cfg_r = DatagenConfig(**{**cfg.to_dict(), "out": sub})
                    t0 = time.perf_counter()
                    c = generate_ids(cfg_r, list(range(args.episodes)))
                    times.append(time.perf_counter() - t0)
                    eps_done = c["written"]
                    st = storage.summarize(sub)
                    grasps.append(st["grasp_events"] / max(1, st["episodes"]))
                med = statistics.median(times)
                rows.append({
                    "env": task, "batch": E, "device": args.device, "episodes": args.episodes, "steps": args.steps,
                    "written": eps_done, "seconds_median": round(med, 3),
                    "episodes_per_min": round(60.0 * args.episodes / med, 2),
                    "steps_per_s": round(args.episodes * args.steps / med, 1),
                    "grasps_per_episode": round(statistics.median(grasps), 2),
                    "build_s": round(t_build, 2), "warmup_s": round(t_warm, 2),
                })
            finally:
                shutil.rmtree(tmp, ignore_errors=True)

    print(f"datagen throughput  ({platform.node()}, {os.cpu_count()} cpus, torch threads {args.threads}, device {args.device})")
    hdr = f"{'env':<10} {'E':>4} {'episodes':>8} {'steps':>5} {'s (median)':>10} {'ep/min':>8} {'steps/s':>8} {'grasps/ep':>9}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['env']:<10} {r['batch']:>4} {r['episodes']:>8} {r['steps']:>5} {r['seconds_median']:>10.2f} "
              f"{r['episodes_per_min']:>8.2f} {r['steps_per_s']:>8.1f} {r['grasps_per_episode']:>9.2f}")
    print(json.dumps({"bench": "datagen", "device": args.device, "threads": args.threads, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
