#!/usr/bin/env bash
# Issue 12 throughput benchmarks on a GPU machine, all output under "$OUT" (6 files), ~6 minutes at most.
#
#   OUT=/path/to/out bash tools/gpu_bench.sh            # GPU (torch 2.11, Python 3.12, H100/H200)
#   QUICK=1 OUT=/tmp/x PY=.venv/bin/python bash tools/gpu_bench.sh   # smoke test on the CPU (~2-3 min)
#
# Files: env.txt (GPU, torch, git rev), parity.txt (CUDA vs CPU numerics of the new kernels),
# train.txt (bench/train.py tables), model.txt (bench/model.py forward latency), profile.txt (bench/torch_profile.py
# on CUDA), summary.jsonl (the last JSON line of every bench, one per line, with a "run" label).
# Every bench runs under its own `timeout` and a failure is recorded as {"run": ..., "failed": rc} in
# summary.jsonl and never stops the script. Env: PY (python, default python3), DEVICE (default cuda; cpu with
# QUICK=1), BUDGET_S (overall seconds, default 330: benches that would start later are skipped).
set -u
OUT="${OUT:?set OUT to the output directory}"
PY="${PY:-python3}"
QUICK="${QUICK:-0}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
if [ "$QUICK" = "1" ]; then DEVICE="${DEVICE:-cpu}"; else DEVICE="${DEVICE:-cuda}"; fi
BUDGET_S="${BUDGET_S:-330}"
START=$(date +%s)
SUMMARY="$OUT/summary.jsonl"
: > "$SUMMARY"
: > "$OUT/train.txt"
export PYTHONUNBUFFERED=1

left() { echo $(( BUDGET_S - ($(date +%s) - START) )); }

# run LABEL FILE TIMEOUT CMD...: append CMD's output to FILE, its last JSON line (labelled) to summary.jsonl
run() {
  local label="$1" file="$2" t="$3"; shift 3
  local rem; rem=$(left)
  if [ "$rem" -lt 15 ]; then
    echo "{\"run\": \"$label\", \"skipped\": \"time budget\"}" >> "$SUMMARY"; return 0
  fi
  if [ "$t" -gt "$rem" ]; then t="$rem"; fi
  echo "### $label ($(date -u +%H:%M:%S), timeout ${t}s): $*" >> "$file"
  local tmp; tmp=$(mktemp)
  timeout -k 5 "$t" "$@" > "$tmp" 2>&1
  local rc=$?
  cat "$tmp" >> "$file"
  local last; last=$(grep '^{' "$tmp" | tail -n 1)
  if [ "$rc" -eq 0 ] && [ -n "$last" ]; then
    echo "{\"run\": \"$label\", ${last#\{}" >> "$SUMMARY"
  else
    echo "failed ($label, rc $rc)" >> "$file"
    echo "{\"run\": \"$label\", \"failed\": $rc}" >> "$SUMMARY"
  fi
  rm -f "$tmp"
  return 0
}

{
  echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
  echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo unknown) $(git status --porcelain 2>/dev/null | wc -l) modified"
  echo "host: $(hostname) cores: $(nproc)"
  nvidia-smi --query-gpu=name,memory.total,driver_version,utilization.gpu --format=csv 2>&1 || echo "no nvidia-smi"
  "$PY" -c "import sys, torch; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())" 2>&1
} > "$OUT/env.txt"

# numerics of the new kernels on this device (fp32) against the CPU, and a bf16 training step
run parity "$OUT/parity.txt" 90 "$PY" - "$DEVICE" <<'EOF'
import json, sys
import torch
sys.path.insert(0, ".")
torch.set_num_threads(1)
dev = torch.device(sys.argv[1])
from defwam.model import load_checkpoint
from defwam.model.sparse_conv import build_rulebook, submanifold_conv
out = {"device": str(dev)}
# sparse conv: dense (CUDA default) vs pairs (CPU default), forward and backward, with shared voxels
g = torch.Generator().manual_seed(0)
grid = torch.randint(0, 12, (3000, 3), generator=g); batch = torch.sort(torch.randint(0, 4, (3000,), generator=g)).values
rb_cpu = build_rulebook(grid, batch, 3); rb_dev = build_rulebook(grid.to(dev), batch.to(dev), 3)
x = torch.randn(3000, 32, generator=g); w = torch.randn(27, 32, 48, generator=g) * 0.05; b = torch.randn(48, generator=g)
res = {}
for name, rb, d in (("cpu_pairs", rb_cpu, torch.device("cpu")), ("dev_default", rb_dev, dev)):
    xx, ww, bb = (t.to(d).requires_grad_() for t in (x, w, b))
    y = submanifold_conv(xx, rb, ww, bb)
    (y * torch.linspace(-1, 1, y.numel(), device=d).view_as(y)).sum().backward()
    res[name] = [t.detach().cpu() for t in (y, xx.grad, ww.grad, bb.grad)]
out["conv_max_abs_diff"] = [float((p - q).abs().max()) for p, q in zip(res["cpu_pairs"], res["dev_default"])]
# shipped rope checkpoint: predictions on the device vs the CPU
m_cpu, _ = load_checkpoint("static/checkpoints/rope", "cpu")
m_dev, _ = load_checkpoint("static/checkpoints/rope", dev)
rh = torch.rand(2, 2, 256, 3, generator=g) * 0.3 + torch.tensor([0.35, -0.15, 0.0])
sh = torch.rand(2, 2, 80, 3, generator=g) * 0.3 + torch.tensor([0.35, -0.15, 0.0])
gl = torch.rand(2, 80, 3, generator=g) * 0.3 + torch.tensor([0.35, -0.15, 0.0])
a = m_cpu.predict(rh, sh, gl); c = m_dev.predict(rh, sh, gl)
out["ckpt_predict_max_abs_diff_m"] = [float((p.cpu() - q.cpu()).abs().max()) for p, q in zip(a, c)]
# one bf16-autocast training step on the device (finite loss and gradients)
if dev.type == "cuda":
    import importlib.util
    spec = importlib.util.spec_from_file_location("_bt", "bench/train.py"); bt = importlib.util.module_from_spec(spec); spec.loader.exec_module(bt)
    from defwam.model import DefWAM, DefWAMConfig
    m = DefWAM(DefWAMConfig(preset="small")).to(dev).train()
    batch_ = {k: v.to(dev) for k, v in bt.synthetic_batch("rope", 8, 8).items()}
    with torch.autocast("cuda", dtype=torch.bfloat16):
        loss, _ = m.loss(batch_)
    loss.backward()
    out["bf16_loss"] = float(loss)
    out["bf16_grads_finite"] = all(bool(torch.isfinite(p.grad).all()) for p in m.parameters() if p.grad is not None)
ok = max(out["conv_max_abs_diff"]) < 1e-2 and max(out["ckpt_predict_max_abs_diff_m"]) < 1e-4 and out.get("bf16_grads_finite", True)
out["ok"] = bool(ok)
print(json.dumps(out))
EOF

if [ "$QUICK" = "1" ]; then
  TR="--steps 4 --warmup 1 --forward-runs 3 --max-seconds 8"
  run train_tiny_rope_b8 "$OUT/train.txt" 90 "$PY" bench/train.py --device "$DEVICE" --preset tiny --scale rope --batch 8 $TR
  run train_tiny_rope_b16 "$OUT/train.txt" 90 "$PY" bench/train.py --device "$DEVICE" --preset tiny --scale rope --batch 16 $TR
  run train_tiny_granular_b4 "$OUT/train.txt" 90 "$PY" bench/train.py --device "$DEVICE" --preset tiny --scale granular --batch 4 $TR
  run model "$OUT/model.txt" 90 "$PY" bench/model.py --device "$DEVICE" --presets tiny --scales rope --runs 3 --warmup 1 --no-train --threads 1
  run profile "$OUT/profile.txt" 90 "$PY" bench/torch_profile.py --device "$DEVICE" --presets tiny --scales rope --batch 4 --steps 1 --top 15
else
  TR="--steps 30 --warmup 3 --forward-runs 10 --max-seconds 12 --amp --threads 4"
  # issue-12 targets first: small @ rope >= 3000 samples/s, small @ granular >= 800, base @ rope >= 1000
  run train_small_rope_b128 "$OUT/train.txt" 60 "$PY" bench/train.py --device "$DEVICE" --preset small --scale rope --batch 128 $TR
  run train_small_rope_b512 "$OUT/train.txt" 60 "$PY" bench/train.py --device "$DEVICE" --preset small --scale rope --batch 512 $TR
  run train_small_granular_b64 "$OUT/train.txt" 60 "$PY" bench/train.py --device "$DEVICE" --preset small --scale granular --batch 64 $TR
  run train_base_rope_b128 "$OUT/train.txt" 60 "$PY" bench/train.py --device "$DEVICE" --preset base --scale rope --batch 128 $TR
  run train_tiny_rope_b128 "$OUT/train.txt" 50 "$PY" bench/train.py --device "$DEVICE" --preset tiny --scale rope --batch 128 $TR
  run train_tiny_rope_b512 "$OUT/train.txt" 50 "$PY" bench/train.py --device "$DEVICE" --preset tiny --scale rope --batch 512 $TR
  run train_small_rope_b32 "$OUT/train.txt" 50 "$PY" bench/train.py --device "$DEVICE" --preset small --scale rope --batch 32 $TR
  run model "$OUT/model.txt" 60 "$PY" bench/model.py --device "$DEVICE" --presets tiny,small,base --scales rope,granular --runs 20 --warmup 3 --no-train
  run profile "$OUT/profile.txt" 60 "$PY" bench/torch_profile.py --device "$DEVICE" --presets small --scales rope,granular --batch 32 --steps 3 --amp --top 30 --threads 4
  # torch.compile of the blocks (compile time counts against the timeout; last, as it is the least certain)
  run train_small_rope_b128_compile "$OUT/train.txt" 120 "$PY" bench/train.py --device "$DEVICE" --preset small --scale rope --batch 128 $TR --compile
fi
echo "total $(( $(date +%s) - START )) s" >> "$OUT/env.txt"
exit 0
