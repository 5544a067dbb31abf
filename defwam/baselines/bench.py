"""Benchmark of the diffusion baselines: parameters, training step and DDIM sampling time per method / preset.

    .venv/bin/python -m defwam.baselines.bench [--device cpu|cuda] [--threads 1] [--presets tiny,small]
        [--batch 32] [--scene-points 80] [--robot-points 256] [--repeats 5]

Synthetic inputs of the rope task's sizes (80 scene points, 256 robot points, 80 goal points, dof 8, H 16).
Prints a table; the LAST line is one JSON object with the figures (medians, milliseconds).
"""

from __future__ import annotations

import argparse


def main(argv=None) -> int:
    import json
    import statistics
    import time

    import torch

    from .model import DiffusionConfig, GoalDiffusionPolicy  # lazy: torch, as the imports above: only when the benchmark runs

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--methods", default="gc-dp3,sculptdiff")
    p.add_argument("--presets", default="tiny,small")
    p.add_argument("--batch", type=int, default=32, help="training batch size")
    p.add_argument("--sample-batches", default="1,10", help="batch sizes of the sampling rows (E envs)")
    p.add_argument("--scene-points", type=int, default=80)
    p.add_argument("--goal-points", type=int, default=80)
    p.add_argument("--robot-points", type=int, default=256)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def batch(B):
        g = torch.Generator().manual_seed(0)
        r = lambda *s: (torch.rand(*s, generator=g) * 0.4 + torch.tensor([0.3, -0.2, 0.0])).to(dev)  # noqa: E731
        return {"robot_hist": r(B, 2, args.robot_points, 3), "scene_hist": r(B, 2, args.scene_points, 3),
                "goal": r(B, args.goal_points, 3), "joints_hist": torch.rand(B, 2, 8, generator=g).to(dev),
                "grasp_hist": torch.zeros(B, 2, device=dev), "action_joints": torch.rand(B, 16, 8, generator=g).to(dev),
                "action_grasp": torch.zeros(B, 16, device=dev)}

    def timed(fn, n):
        fn()
        sync()
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            sync()
            ts.append(1e3 * (time.perf_counter() - t0))
        return statistics.median(ts)

    sample_bs = [int(x) for x in args.sample_batches.split(",") if x]
    rows = []
    for method in args.methods.split(","):
        for preset in args.presets.split(","):
            torch.manual_seed(0)
            net = GoalDiffusionPolicy(DiffusionConfig(method=method, preset=preset)).to(dev)
            opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
            b = batch(args.batch)

            def step():
                loss, _ = net.loss(b, torch.Generator().manual_seed(1))
                opt.zero_grad()
                loss.backward()
                opt.step()

            net.train()
            row = {"method": method, "preset": preset, "params_M": sum(x.numel() for x in net.parameters()) / 1e6,
                   "train_step_ms": timed(step, args.repeats)}
            for E in sample_bs:
                sb = {k: v[:E] if v.shape[0] >= E else v.repeat(E, *([1] * (v.ndim - 1)))[:E] for k, v in batch(max(E, 1)).items()}
                row[f"sample_ms_E{E}"] = timed(lambda: net.sample(sb, torch.Generator().manual_seed(0)), args.repeats)
            rows.append(row)
    hdr = ["method", "preset", "params (M)", f"train step B={args.batch} (ms)"] + [f"DDIM sample E={E} (ms)" for E in sample_bs]
    print(f"device {args.device}, threads {args.threads}, {args.scene_points} scene + {args.robot_points} robot + "
          f"{args.goal_points} goal points, H 16, 10 DDIM steps; medians of {args.repeats}")
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for r in rows:
        print(f"| {r['method']} | {r['preset']} | {r['params_M']:.2f} | {r['train_step_ms']:.1f} | "
              + " | ".join(f"{r[f'sample_ms_E{E}']:.1f}" for E in sample_bs) + " |")
    print(json.dumps({"device": args.device, "threads": args.threads, "batch": args.batch, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
