#!/usr/bin/env bash
# The GPU runs behind BENCHMARKS.md's figures of the whole loop under each simulated VLM, in
# one device call (the device tool runs it from the repo root with the mujoco wheels in .whl/
# and writes results to $OUT).
# .whl/ is made here first: bash ../shared/tools/device-wheels.sh and
# pip download --no-deps tqdm==4.70.1 -d .whl (the device image has no tqdm).
set -o pipefail
python3 -m pip install -q --no-index --no-deps --no-cache-dir --upgrade \
  --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
out=${OUT:-/tmp/gpu_simulated_vlms}; mkdir -p "$out"
log="$out/log.txt"
ofjax="python3 -m experiments.cli"  # a variable, not a function: timeout runs it
{
  date -u; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
  # 512 episodes under each backend = 1,536 in two batches of 1,024 slots: the first batch
  # (full) gives the agent-steps/s at 1,024 episodes, summary.json "batches"[0].
  echo "== oracle, semantic, constant on the same 512 episodes, batch 1024"
  timeout ${RUN_TIMEOUT:-330} $ofjax run --episodes 512 --batch 1024 --vlm oracle,semantic,constant \
    --resolution 160x120 --out /tmp/cmp --plots 2
  # copied at once: a later stage cut off by the call's limit must not lose these
  for f in summary.json results.jsonl config.json; do cp "/tmp/cmp/$f" "$out/$f"; done
  cp "$(ls /tmp/cmp/trajectories/*.png | head -1)" "$out/trajectory.png"
  echo "== bench sim"
  timeout ${BENCH_TIMEOUT:-150} $ofjax bench sim --batch-sizes ${BENCH_SIZES:-1,64,1024} --resolution 160x120 --repeats 3
} 2>&1 | tee "$log"
exit 0
