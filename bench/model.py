"""DefWAM model benchmark: forward latency, peak memory and training-step time per preset and scale.

    python bench/model.py [--device cpu|cuda] [--presets tiny,small,base] [--threads 1,2] [--runs 30]

Scales (one sample; robot N_r = 256 points as ``defwam.robot`` samples them, two history frames):
  rope      N_r 256, N_s 160 rope points, N_g 160 goal points  -> 2*256 + 2*160 + 160 =  992 input points
  granular  N_r 256, N_s 1200 particles, N_g 1000 goal points  -> 2*256 + 2*1200 + 1000 = 3912 input points
Points are laid out like the tasks (robot arm + gripper over the table, rope on the table, a granular bed in a
tray) so voxel occupancy and pooling behave as in use. Forward: eval mode, no_grad, batch 1, median over
``--runs`` warm runs (after ``--warmup``). Peak memory: CPU = rise of the process high-water mark (VmHWM, reset
through /proc/self/clear_refs) during one forward, measured in a child process whose glibc returns every
allocation >= 64 KiB to the OS on free (mallopt M_MMAP_THRESHOLD, so the high-water mark follows live memory;
kept out of the timing process because it slows allocation); CUDA = ``torch.cuda.max_memory_allocated`` above the
baseline. Training step: forward + backward + AdamW step on a batch of ``--train-batch`` samples (median).
On CUDA the forward is timed in fp32 and under bf16 autocast. Prints a table; the last line is one JSON object.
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

# bench/ must not stay on sys.path: a bench script named like a stdlib module would shadow the standard library's ``profile``
sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from defwam.model import DefWAM, DefWAMConfig  # noqa: E402

SCALES = {"rope": (256, 160, 160), "granular": (256, 1200, 1000)}


def make_batch(scale: str, batch: int, horizon: int, seed: int = 0, sizes: tuple | None = None) -> dict:
    """Synthetic batch of ``scale``'s layout; ``sizes`` = (N_r, N_s, N_g) overrides the point counts."""
    n_r, n_s, n_g = sizes or SCALES[scale]
    g = torch.Generator().manual_seed(seed)
    out = {k: [] for k in ("robot_hist", "scene_hist", "goal", "robot_flow", "scene_flow")}
    for _ in range(batch):
        # robot: arm polyline base -> wrist (60%) + gripper box (40%) above the table
        n_arm = int(0.6 * n_r)
        tcp = torch.tensor([0.5, 0.0, 0.12]) + (torch.rand(3, generator=g) - 0.5) * 0.1
        knots = torch.stack([torch.tensor([0.0, 0.0, 0.05]), torch.tensor([0.0, 0.0, 0.6]), torch.tensor([0.3, 0.0, 0.65]), tcp + torch.tensor([0, 0, 0.1])])
        u = torch.rand(n_arm, generator=g) * 3
        i = u.floor().long().clamp(max=2)
        arm = knots[i] + (u - i)[:, None] * (knots[i + 1] - knots[i]) + (torch.rand(n_arm, 3, generator=g) - 0.5) * 0.08
        grip = tcp + (torch.rand(n_r - n_arm, 3, generator=g) - 0.5) * torch.tensor([0.02, 0.09, 0.1])
        robot = torch.cat([arm, grip])
        if scale == "rope":
            s = torch.linspace(-0.3, 0.3, n_s)
            scene = torch.stack([0.5 + 0.1 * torch.sin(3 * s), s, torch.full_like(s, 0.01)], 1)
            gs = torch.linspace(-0.3, 0.3, n_g)
            goal = torch.stack([0.45 + 0.1 * torch.cos(4 * gs), gs, torch.full_like(gs, 0.01)], 1)
        else:
            lo, hi = torch.tensor([0.35, -0.15, 0.0]), torch.tensor([0.65, 0.15, 0.04])
            scene = lo + torch.rand(n_s, 3, generator=g) * (hi - lo)
            goal = lo + torch.rand(n_g, 3, generator=g) * (hi - lo)
        v = (torch.rand(3, generator=g) - 0.5) * 0.02
        out["robot_hist"].append(torch.stack([robot - v, robot]))
        out["scene_hist"].append(torch.stack([scene, scene]))
        out["goal"].append(goal)
        out["robot_flow"].append(torch.arange(1, horizon + 1).float()[:, None, None] * v.expand(1, n_r, 3))
        out["scene_flow"].append(torch.zeros(horizon, n_s, 3))
    return {k: torch.stack(v) for k, v in out.items()}


def _hwm_kb() -> tuple[int, int]:
    rss = hwm = 0
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                hwm = int(line.split()[1])
            elif line.startswith("VmRSS:"):
                rss = int(line.split()[1])
    return rss, hwm


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_forward(model, batch, device, runs, warmup, amp=False):
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
        for _ in range(warmup):
            model(batch)
        _sync(device)
        ts = []
        for _ in range(runs):
            t0 = time.perf_counter()
            model(batch)
            _sync(device)
            ts.append((time.perf_counter() - t0) * 1000)
    return statistics.median(ts), min(ts)


def _cpu_peak_memory_child(preset: str, scale: str, horizon: int) -> float:
    """Peak extra resident memory (MB) of one batch-1 forward, in a fresh child process."""
    import subprocess

    code = (
        "import ctypes, json, sys; ctypes.CDLL('libc.so.6').mallopt(-3, 65536); ctypes.CDLL('libc.so.6').mallopt(-1, 0)\n"
        f"sys.argv = ['x']; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r})\n"
        "import torch; torch.set_num_threads(1)\n"
        "import model as bm\n"
        f"m = bm.DefWAM(bm.DefWAMConfig(preset={preset!r}, horizon={horizon})).eval()\n"
        f"b = bm.make_batch({scale!r}, 1, {horizon})\n"
        "with torch.no_grad(): m(b)\n"
        "print(json.dumps(bm.peak_memory_mb(m, b, torch.device('cpu'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        return float("nan")
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def peak_memory_mb(model, batch, device, amp=False):
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
            base = torch.cuda.memory_allocated(device)
            torch.cuda.reset_peak_memory_stats(device)
            model(batch)
            torch.cuda.synchronize(device)
            return (torch.cuda.max_memory_allocated(device) - base) / 2**20
        if not _reset_hwm():
            return float("nan")
        rss0, _ = _hwm_kb()
        model(batch)
        _, hwm = _hwm_kb()
        return max(0, hwm - rss0) / 1024


def time_train_step(model, batch, device, runs, warmup, amp=False):
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    ts = []
    for i in range(warmup + runs):
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            loss, _ = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        _sync(device)
        if i >= warmup:
            ts.append((time.perf_counter() - t0) * 1000)
    model.eval()
    return statistics.median(ts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--presets", default="tiny,small,base")
    p.add_argument("--scales", default="rope,granular")
    p.add_argument("--threads", default="1,2", help="CPU thread counts to try (CPU only)")
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--train-batch", type=int, default=4)
    p.add_argument("--train-runs", type=int, default=5)
    p.add_argument("--no-train", action="store_true", help="skip the training-step timing")
    p.add_argument("--horizon", type=int, default=8)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    presets = [s for s in args.presets.split(",") if s]
    scales = [s for s in args.scales.split(",") if s]
    threads = [int(t) for t in args.threads.split(",")] if device.type == "cpu" else [torch.get_num_threads()]
    results = []
    header = f"{'preset':6} {'scale':8} {'points':>6} {'thr':>3} {'params':>8} {'fwd ms':>8} {'min ms':>8} {'bf16 ms':>8} {'peak MB':>8} {'train ms':>9}"
    print(f"# DefWAM model benchmark - {platform.node()} {platform.processor() or platform.machine()}, torch {torch.__version__}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    print(header)
    print("-" * len(header))
    for preset in presets:
        torch.manual_seed(0)
        model = DefWAM(DefWAMConfig(preset=preset, horizon=args.horizon)).to(device).eval()
        n_params = sum(q.numel() for q in model.parameters())
        for scale in scales:
            batch1 = {k: v.to(device) for k, v in make_batch(scale, 1, args.horizon).items()}
            n_pts = 2 * batch1["robot_hist"].shape[2] + 2 * batch1["scene_hist"].shape[2] + batch1["goal"].shape[1]
            for th in threads:
                if device.type == "cpu":
                    torch.set_num_threads(th)
                med, mn = time_forward(model, batch1, device, args.runs, args.warmup)
                bf16 = time_forward(model, batch1, device, args.runs, args.warmup, amp=True)[0] if device.type == "cuda" else float("nan")
                if device.type == "cuda":
                    mem = peak_memory_mb(model, batch1, device)
                elif th == threads[0]:
                    mem = _cpu_peak_memory_child(preset, scale, args.horizon)
                train_ms = float("nan")
                if not args.no_train and not (device.type == "cpu" and preset == "base"):
                    tb = {k: v.to(device) for k, v in make_batch(scale, args.train_batch, args.horizon, seed=1).items()}
                    train_ms = time_train_step(model, tb, device, args.train_runs, 2, amp=device.type == "cuda")
                r = {"preset": preset, "scale": scale, "points": int(n_pts), "threads": th, "params": n_params,
                     "forward_ms_median": round(med, 3), "forward_ms_min": round(mn, 3),
                     "forward_bf16_ms_median": None if math.isnan(bf16) else round(bf16, 3),
                     "peak_mem_mb": None if math.isnan(mem) else round(mem, 2),
                     "train_step_ms_median": None if math.isnan(train_ms) else round(train_ms, 2),
                     "train_batch": args.train_batch}
                results.append(r)
                fmt = lambda v, w, d=1: f"{v:>{w}.{d}f}" if v == v else f"{'-':>{w}}"  # noqa: E731
                print(f"{preset:6} {scale:8} {n_pts:>6} {th:>3} {n_params / 1e6:>7.2f}M {fmt(med, 8)} {fmt(mn, 8)} "
                      f"{fmt(bf16, 8)} {fmt(mem, 8)} {fmt(train_ms, 9)}", flush=True)
    print(json.dumps({"bench": "model", "device": str(device), "torch": torch.__version__,
                      "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
                      "runs": args.runs, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
