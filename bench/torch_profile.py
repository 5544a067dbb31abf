"""Where the time of a DefWAM training step goes: torch.profiler over forward + backward (+ AdamW step).

    python bench/torch_profile.py [--device cpu|cuda] [--presets tiny,small] [--scales rope,granular] [--batch 8]
                            [--steps 3] [--threads 1] [--amp] [--top 25] [--trace DIR]

For each preset x scale: a DefWAM (seeded init, train mode) on a synthetic batch shaped like ``bench/train.py``'s
(rope: 256 robot + 80 rope + 80 goal points per sample; granular: 256 + 1024 + 1024), 2 warm-up steps, then
``--steps`` profiled training steps. Prints (1) the top ``--top`` operators by self time (CPU; CUDA kernels too
on CUDA), (2) the time per phase from the ``record_function`` scopes of the backbone (``ptv3.*``: structure =
per-batch serialization, neighbour maps and patch layouts; embed / cpe / attn / mlp / pool / unpool) and
the model (``defwam.*``), and (3) forward vs backward vs optimizer wall time (measured without the profiler).
``--trace DIR`` also writes a Chrome trace per case. ``--ablate`` adds a component split: the CPU time (process
time; robust to other load) of forward + backward with, in turn, the patch attention replaced by its output
projection, the xCPE conv by its centre tap (no rulebooks), the MLP by the identity, and the whole backbone by its
input projection; the differences to the full step are the components' costs. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

_BENCH = Path(__file__).resolve().parent
# this file is named like the standard library's ``profile`` (which torch._dynamo imports): keep bench/ off sys.path
sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != _BENCH]
sys.path.insert(0, str(_BENCH.parent))

import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _phase_times(model, opt, batch, device, amp, runs=5):
    """Median ms of forward (loss), backward and optimizer step, without the profiler."""
    fw, bw, op = [], [], []
    for i in range(runs + 1):
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            loss, _ = model.loss(batch)
        _sync(device)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        _sync(device)
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        _sync(device)
        t3 = time.perf_counter()
        if i:
            fw.append(1e3 * (t1 - t0))
            bw.append(1e3 * (t2 - t1))
            op.append(1e3 * (t3 - t2))
    return statistics.median(fw), statistics.median(bw), statistics.median(op)


def profile_case(preset, scale, batch_size, steps, device, amp, top, trace_dir):
    import importlib.util

    spec = importlib.util.spec_from_file_location("_bench_train", _BENCH / "train.py")
    bench_train = importlib.util.module_from_spec(spec)
    sys.modules["_bench_train"] = bench_train
    spec.loader.exec_module(bench_train)
    synthetic_batch = bench_train.synthetic_batch

    from defwam.model import DefWAM, DefWAMConfig
    from defwam.train import make_optimizer

    torch.manual_seed(0)
    model = DefWAM(DefWAMConfig(preset=preset, velocity_feature=True)).to(device).train()
    opt = make_optimizer(model, lr=1e-4, weight_decay=0.05)
    batch = {k: v.to(device) for k, v in synthetic_batch(scale, batch_size, 8, seed=0).items()}
    amp = amp and device.type == "cuda"

    def step():
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            loss, _ = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    for _ in range(2):
        step()
    _sync(device)
    fw, bw, op = _phase_times(model, opt, batch, device, amp)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=acts, record_shapes=False) as prof:
        for _ in range(steps):
            step()
        _sync(device)
    if trace_dir:
        Path(trace_dir).mkdir(parents=True, exist_ok=True)
        prof.export_chrome_trace(str(Path(trace_dir) / f"trace_{preset}_{scale}_{device.type}.json"))
    ka = prof.key_averages()
    sort = "self_cpu_time_total"
    if device.type == "cuda":  # the attribute was renamed from *_cuda_* to *_device_* in torch 2.4+
        sort = "self_device_time_total" if hasattr(ka[0], "self_device_time_total") else "self_cuda_time_total"
    print(f"\n## {preset} @ {scale}, batch {batch_size}, {steps} profiled steps, device {device}"
          f"{' bf16' if amp else ''}: forward {fw:.1f} ms, backward {bw:.1f} ms, clip+AdamW {op:.1f} ms "
          f"({batch_size / ((fw + bw + op) / 1e3):.1f} samples/s)")
    print(ka.table(sort_by=sort, row_limit=top, max_name_column_width=48))
    # phases from our record_function scopes (inclusive CPU time; CUDA: device time of the kernels inside)
    scopes = {}
    for e in ka:
        if e.key.startswith(("ptv3.", "defwam.")):
            dev_t = getattr(e, "device_time_total", None) or getattr(e, "cuda_time_total", 0)
            scopes[e.key] = {"cpu_ms": e.cpu_time_total / 1e3 / steps, "device_ms": dev_t / 1e3 / steps,
                             "calls": e.count // steps}
    print(f"{'scope (per step, forward only)':34} {'calls':>5} {'cpu ms':>8} {'device ms':>9}")
    for k, v in sorted(scopes.items(), key=lambda kv: -kv[1]["cpu_ms"]):
        print(f"{k:34} {v['calls']:>5} {v['cpu_ms']:>8.2f} {v['device_ms']:>9.2f}")
    top_ops = []
    for e in sorted(ka, key=lambda e: -getattr(e, sort, 0))[:top]:
        row = {"op": e.key, "calls": e.count // steps, "self_cpu_ms": round(e.self_cpu_time_total / 1e3 / steps, 3)}
        if device.type == "cuda":
            row["self_device_ms"] = round(getattr(e, sort, 0) / 1e3 / steps, 3)
        top_ops.append(row)
    return {"preset": preset, "scale": scale, "batch": batch_size, "device": str(device), "amp": amp,
            "forward_ms": round(fw, 2), "backward_ms": round(bw, 2), "optim_ms": round(op, 2),
            "samples_per_s": round(batch_size / ((fw + bw + op) / 1e3), 2),
            "scopes": {k: {kk: round(vv, 3) for kk, vv in v.items()} for k, v in scopes.items()},
            "top_ops": top_ops}


def ablate(preset, scale, batch_size, device, runs=4):
    """CPU ms per forward + backward with components stubbed out (see the module docstring)."""
    import defwam.model.attention as A
    import defwam.model.ptv3 as P
    import defwam.model.sparse_conv as S
    from defwam.model import DefWAM, DefWAMConfig

    spec_train = sys.modules.get("_bench_train")
    batch = {k: v.to(device) for k, v in spec_train.synthetic_batch(scale, batch_size, 8, seed=0).items()}
    torch.manual_seed(0)
    model = DefWAM(DefWAMConfig(preset=preset, velocity_feature=True)).to(device).train()

    def cpu_ms():
        loss, _ = model.loss(batch)
        loss.backward()
        ts = []
        for _ in range(runs):
            _sync(device)
            t0 = time.process_time()
            loss, _ = model.loss(batch)
            loss.backward()
            _sync(device)
            ts.append(1e3 * (time.process_time() - t0))
        return statistics.median(ts)

    def bb_stub(self, point, extra=None):
        x = self.embed_proj(point.feat) + (0 if extra is None else extra)
        point.feat = torch.nn.functional.pad(x, (0, self.out_channels - x.shape[1])) if self.out_channels > x.shape[1] else x[:, : self.out_channels]
        return point

    stubs = {
        "attention": (A.SerializedAttention, "forward", lambda self, feat, point, oi: self.proj(feat)),
        "sparse_conv+rulebook": (S.SubMConv3d, "forward", lambda self, feat, rb, mode=None: feat @ self.weight[self.weight.shape[0] // 2]),
        "mlp": (P.MLP, "forward", lambda self, x: x),
        "backbone": (P.PTv3, "forward", bb_stub),
    }
    out = {"full": cpu_ms()}
    for name, (cls, attr, fn) in stubs.items():
        orig = getattr(cls, attr)
        orig_rb = P.build_rulebook
        setattr(cls, attr, fn)
        if name == "sparse_conv+rulebook":
            P.build_rulebook = lambda g, b, k: None
        try:
            out[f"without {name}"] = cpu_ms()
        finally:
            setattr(cls, attr, orig)
            P.build_rulebook = orig_rb
    full = out["full"]
    print(f"\n## ablation {preset} @ {scale}, batch {batch_size}: CPU ms per forward + backward (median of {runs})")
    print(f"{'variant':30} {'cpu ms':>8} {'component ms':>12} {'share':>6}")
    for k, v in out.items():
        comp = full - v
        print(f"{k:30} {v:>8.1f} {('' if k == 'full' else f'{comp:.1f}'):>12} {('' if k == 'full' else f'{100 * comp / full:.0f}%'):>6}")
    return {k: round(v, 2) for k, v in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--presets", default="tiny,small")
    p.add_argument("--scales", default="rope,granular")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--amp", action="store_true", help="bf16 autocast (CUDA only)")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--trace", default=None, help="directory for Chrome traces")
    p.add_argument("--ablate", action="store_true", help="also print the component split (CPU time)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"# DefWAM profile - {platform.node()}, torch {torch.__version__}, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else f", {args.threads} thread(s)"))
    results = []
    for preset in [s for s in args.presets.split(",") if s]:
        for scale in [s for s in args.scales.split(",") if s]:
            r = profile_case(preset, scale, args.batch, args.steps, device, args.amp, args.top, args.trace)
            if args.ablate:
                r["ablation_cpu_ms"] = ablate(preset, scale, args.batch, device)
            results.append(r)
    print(json.dumps({"bench": "profile", "device": str(device), "torch": torch.__version__, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
