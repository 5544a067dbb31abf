#!/usr/bin/env bash
# Issue-11 seed sweeps on one GPU: many small `bench/learn.py --phase train --device cuda` runs side by side
# (the tiny preset at batch 8 leaves a card idle with one process; 12 at a time kept an H100 at 99 %).
# Training only: evaluate the returned checkpoints on the CPU with
#   bench/learn.py --phase eval --workdir DIR/<tag> --tag <tag> --heads <head> --seed <s>
#
# Prepare (on the CPU machine, once) in the ignored folder .gpu_learn/:
#   .gpu_learn/w/{train,heldout[,train_noise1..3]}   data made by `bench/learn.py --workdir .gpu_learn/w --steps 1 [--noise-variants 3]`
#   .gpu_learn/whl/*.whl   wheels the GPU image lacks (zarr, numcodecs, donfig, google_crc32c, safetensors, tqdm;
#                          `pip download --only-binary :all: --python-version 3.12 --no-deps ...`)
# Run there (device tool, carry [".gpu_learn"]):
#   RUNS="c_s2|--heads wta --seed 2;cr_s0|--heads regression --seed 0" WAIT=60 bash tools/gpu_learn_sweep.sh
# A run may name its data folder as a third field ("tag|args|.gpu_learn/wd"; default .gpu_learn/w).
# then keep the machine busy with calls that wait and tar /tmp/L into $OUT (checkpoints, logs).
set -u
R=$PWD
mkdir -p /tmp/site0 && python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site0 .gpu_learn/whl/*.whl
rm -rf /tmp/repo && mkdir -p /tmp/repo && tar -C "$R" -cf - . | tar -C /tmp/repo -xf -
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc
cd /tmp/repo
export PYTHONPATH=/tmp/site0:/tmp/repo OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
L=/tmp/L; mkdir -p $L
IFS=';' read -ra SPECS <<< "$RUNS"
for spec in "${SPECS[@]}"; do
  IFS='|' read -r tag a data <<< "$spec"
  mkdir -p "$L/$tag"; cp -r "${data:-.gpu_learn/w}"/* "$L/$tag/"
  # shellcheck disable=SC2086
  setsid nohup python3 bench/learn.py --phase train --tag "$tag" --workdir "$L/$tag" --device cuda $a > "$L/$tag.log" 2>&1 < /dev/null &
done
sleep "${WAIT:-60}"
for f in "$L"/*/run_*/log.csv; do echo "$f $(tail -1 "$f" | cut -d, -f1,3)"; done
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
