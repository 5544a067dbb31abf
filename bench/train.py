"""Training throughput of DefWAM: samples/s of the real ``DefWAM.loss`` + backward + grad clip + AdamW step.

    python bench/train.py [--device cpu|cuda] [--preset tiny] [--batch 16] [--scale rope|granular]
                          [--steps 20] [--warmup 3] [--threads 1] [--amp] [--compile] [--forward-runs 20]

Synthetic batches shaped like the play-data samples (layout as ``bench/model.py``: a robot arm + gripper above
the table, a rope on the table or a sand bed in a tray; each step gets a different batch from a pool of 4):
  rope      N_r 256 robot, N_s 80 rope particles, N_g 80 goal points  (2*256 + 2*80 + 80 = 752 points/sample)
  granular  N_r 256 robot, N_s 1024 particles, N_g 1024 goal points  (2*256 + 2*1024 + 1024 = 3584 points/sample)
(the shipped rope / granular checkpoints' data configs). The step is ``defwam.train.train_step`` (the one the
training loop runs: bf16 autocast on CUDA with ``--amp``, ``torch.compile`` of the backbone blocks with
``--compile``). Samples/s = batch * steps / wall time of ``--steps`` timed steps after ``--warmup`` (synchronised on
CUDA). Also: eval forward latency at batch 1 and at ``--batch`` (median of ``--forward-runs``). CUDA GPU
utilisation is sampled with ``torch.cuda.utilization()`` (NVML) every 50 ms during the timed steps; ``null`` where
unavailable. On the CPU ``samples_per_cpu_s`` divides by the process's CPU time instead of wall time (robust to
other jobs on a shared machine; with --threads 1 it is the single-core rate). Prints a table; the last line is
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

_BENCH = Path(__file__).resolve().parent
# bench/ must not stay on sys.path: a bench script named like a stdlib module would shadow the standard library's ``profile``
sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != _BENCH]
sys.path.insert(0, str(_BENCH.parent))

import torch  # noqa: E402

SCALES = {"rope": (256, 80, 80), "granular": (256, 1024, 1024)}


def synthetic_batch(scale: str, batch: int, horizon: int, seed: int = 0, robot_points: int | None = None) -> dict:
    """A training batch (robot_hist, scene_hist, goal, robot_flow, scene_flow) of ``scale`` (CPU tensors);
    ``robot_points`` overrides the scale's N_r (the campaigns' play data has 96)."""
    sizes = SCALES[scale] if robot_points is None else (robot_points, *SCALES[scale][1:])
    return _sibling("model").make_batch(scale, batch, horizon, seed=seed, sizes=sizes)


def _sibling(name: str):
    """Import bench/<name>.py by path (bench/ is kept off sys.path)."""
    import importlib.util

    key = f"_bench_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, _BENCH / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        spec.loader.exec_module(mod)
    return sys.modules[key]


class _UtilSampler:
    """GPU utilisation (percent) sampled during the timed steps: ``torch.cuda.utilization()`` (NVML through
    pynvml) every 50 ms in a thread, else ``nvidia-smi -lms 100`` in a subprocess, else nothing (``mean() is None``)."""

    def __init__(self, device, period: float = 0.05):
        self.device, self.period, self.values, self._stop = device, period, [], threading.Event()
        self.mode = None
        try:
            torch.cuda.utilization(device)
            self.mode = "nvml"
        except Exception:  # pynvml missing or no NVML
            import shutil

            if shutil.which("nvidia-smi"):
                self.mode = "smi"

    def __enter__(self):
        if self.mode == "nvml":
            self._t = threading.Thread(target=self._run, daemon=True)
            self._t.start()
        elif self.mode == "smi":
            import subprocess

            idx = self.device.index if self.device.index is not None else torch.cuda.current_device()
            self._p = subprocess.Popen(["nvidia-smi", "-i", str(idx), "--query-gpu=utilization.gpu",
                                        "--format=csv,noheader,nounits", "-lms", "100"],
                                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            self._t = threading.Thread(target=self._read, daemon=True)
            self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            try:
                self.values.append(float(torch.cuda.utilization(self.device)))
            except Exception:
                return
            time.sleep(self.period)

    def _read(self):
        for line in self._p.stdout:
            try:
                self.values.append(float(line.strip()))
            except ValueError:
                pass

    def __exit__(self, *exc):
        self._stop.set()
        if self.mode == "smi":
            self._p.terminate()
            try:
                self._p.wait(timeout=2)
            except Exception:
                self._p.kill()
        if self.mode is not None:
            self._t.join(timeout=2)

    def mean(self):
        return round(statistics.fmean(self.values), 1) if self.values else None


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "base"])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--scale", default="rope", choices=sorted(SCALES))
    p.add_argument("--steps", type=int, default=20, help="timed training steps")
    p.add_argument("--warmup", type=int, default=3, help="untimed training steps first (compile happens here)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="stop the timed steps after this many seconds (at least 2 steps; samples/s from the steps done)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--amp", action="store_true", help="bf16 autocast (CUDA only)")
    p.add_argument("--compile", action="store_true", help="torch.compile the backbone blocks")
    p.add_argument("--forward-runs", type=int, default=20, help="eval forward latency runs (0 = skip)")
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--velocity-feature", action="store_true", help="model with the velocity input (as shipped)")
    p.add_argument("--robot-points", type=int, default=None, help="N_r instead of the scale's 256 (campaign data: 96)")
    p.add_argument("--history-tokens", type=int, default=2, choices=[1, 2],
                   help="DefWAMConfig.history_tokens: 1 = tokens at t only (implies --velocity-feature)")
    p.add_argument("--model", default=None,
                   help="JSON of further DefWAMConfig fields, e.g. the scale recipe: '{\"head\": \"wta\", "
                        "\"change_features\": true, \"contact_features\": true, \"coord_fourier\": 6, "
                        "\"global_context\": true}'")
    args = p.parse_args(argv)
    for name in ("batch", "steps", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda but CUDA is not available")
    from defwam.model import DefWAM, DefWAMConfig
    from defwam.train import make_optimizer, train_step

    torch.manual_seed(0)
    extra = json.loads(args.model) if args.model else {}
    model = DefWAM(DefWAMConfig(**{"preset": args.preset, "horizon": args.horizon,
                                   "velocity_feature": args.velocity_feature or args.history_tokens == 1,
                                   "history_tokens": args.history_tokens, **extra}))
    model.to(device).train()
    opt = make_optimizer(model, lr=1e-4, weight_decay=0.05, betas=(0.9, 0.999))
    step_fn = train_step(model, opt, device, amp=args.amp, compile=args.compile, grad_clip=1.0)
    pool = [{k: v.to(device) for k, v in synthetic_batch(args.scale, args.batch, args.horizon, seed=s,
                                                                robot_points=args.robot_points).items()}
            for s in range(4)]
    n_pts = (args.history_tokens * (pool[0]["robot_hist"].shape[2] + pool[0]["scene_hist"].shape[2])
             + pool[0]["goal"].shape[1])
    t_warm = time.perf_counter()
    for i in range(args.warmup):
        step_fn(pool[i % len(pool)])
    _sync(device)
    warm_s = time.perf_counter() - t_warm
    util = _UtilSampler(device) if device.type == "cuda" else None
    step_ms = []
    losses = []
    with util if util is not None else _Null():
        t0 = time.perf_counter()
        c0 = time.process_time()
        for i in range(args.steps):
            ts = time.perf_counter()
            loss = step_fn(pool[i % len(pool)])[0]
            if device.type == "cpu":
                step_ms.append((time.perf_counter() - ts) * 1000)
            losses.append(loss)
            if args.max_seconds is not None and i >= 1 and time.perf_counter() - t0 > args.max_seconds:
                break
        steps_done = len(losses)
        _sync(device)
        wall = time.perf_counter() - t0
        cpu_s = time.process_time() - c0
    final_loss = float(torch.stack([x.detach().float() for x in losses]).mean())
    sps = args.batch * steps_done / wall
    # CPU: samples per second of this process's CPU time (all threads) -- robust to other load on a shared machine
    sps_cpu = args.batch * steps_done / cpu_s if device.type == "cpu" and cpu_s > 0 else None
    # eval forward latency
    fwd1 = fwdb = None
    if args.forward_runs > 0:
        model.eval()
        res = []
        for bsz in (1, args.batch):
            b = {k: v[:bsz] for k, v in pool[0].items() if k in ("robot_hist", "scene_hist", "goal")}
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=args.amp and device.type == "cuda"):
                for _ in range(3):
                    model(b)
                _sync(device)
                ts = []
                for _ in range(args.forward_runs):
                    t1 = time.perf_counter()
                    model(b)
                    _sync(device)
                    ts.append((time.perf_counter() - t1) * 1000)
            res.append(statistics.median(ts))
        fwd1, fwdb = res
        model.train()
    gpu_util = util.mean() if util is not None else None
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or platform.machine())
    print(f"# DefWAM training throughput - {platform.node()} {dev_name}, torch {torch.__version__}, "
          f"device {device}, threads {args.threads}")
    header = (f"{'preset':6} {'scale':8} {'pts/smp':>7} {'batch':>5} {'amp':>3} {'cmp':>3} {'samples/s':>9} "
              f"{'/cpu-s':>7} {'step ms':>8} {'fwd1 ms':>8} {'fwdB ms':>8} {'gpu %':>5} {'warm s':>6}")
    print(header)
    print("-" * len(header))
    fmt = lambda v, w, d=1: f"{v:>{w}.{d}f}" if v is not None else f"{'-':>{w}}"  # noqa: E731
    print(f"{args.preset:6} {args.scale:8} {n_pts:>7} {args.batch:>5} {int(args.amp):>3} {int(args.compile):>3} "
          f"{sps:>9.1f} {fmt(sps_cpu, 7)} {1000 * wall / steps_done:>8.1f} {fmt(fwd1, 8, 2)} {fmt(fwdb, 8, 2)} {fmt(gpu_util, 5)} "
          f"{warm_s:>6.1f}")
    out = {"bench": "train", "samples_per_s": round(sps, 2),
           "samples_per_cpu_s": None if sps_cpu is None else round(sps_cpu, 2), "device": str(device), "device_name": dev_name,
           "preset": args.preset, "batch": args.batch, "scale": args.scale, "points_per_sample": int(n_pts),
           "history_tokens": args.history_tokens, "model_overrides": extra,
           "gpu_util": gpu_util, "amp": bool(args.amp), "compile": bool(args.compile), "threads": args.threads,
           "steps": steps_done, "step_ms_mean": round(1000 * wall / steps_done, 2),
           "step_ms_median": round(statistics.median(step_ms), 2) if step_ms else None,
           "forward_ms_b1": None if fwd1 is None else round(fwd1, 3),
           "forward_ms_batch": None if fwdb is None else round(fwdb, 3), "warmup_s": round(warm_s, 2),
           "mean_loss": round(final_loss, 5), "torch": torch.__version__}
    print(json.dumps(out))
    return 0


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":
    sys.exit(main())
