#!/usr/bin/env bash
# The GPU runs behind BENCHMARKS.md's renderer figures, in one device call (run from the
# repo root with the mujoco wheels in .whl/, as scripts/gpu_simulated_vlms.sh; results in $OUT).
# 1. bench_stages at 4,096 houses over BLOCKS x SECTORS; the (block, sector) with the fastest
#    step is used below. 2. bench sim: cand / all / ref at SIZES1 (ref's ratio where it fits),
#    larger batches SIZES3 (the largest that fits), 640x480 at SIZES4. Empty SIZES* skips.
set -o pipefail
python3 -m pip install -q --no-index --no-deps --no-cache-dir --upgrade \
  --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
out=${OUT:-/tmp/gpu_renderer}; mkdir -p "$out"
ofjax="python3 -m experiments.cli"  # a variable, not a function: timeout runs it
{
  date -u; nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  echo "== stages, 4,096 houses, 160x120"
  timeout "${T0:-200}" python3 -m experiments.bench.bench_stages --batch-sizes "${STAGE_SIZES-4096}" \
    --blocks "${BLOCKS-8,16}" --sectors "${SECTORS-4,8,16}" --repeats 5 | tee "$out/stages.txt"
  best=$(awk '$1 ~ /^[0-9]+$/ && NF == 9 {print $NF, $2, $3}' "$out/stages.txt" | sort -g | head -1)
  blk=$(echo "$best" | cut -d' ' -f2); sec=$(echo "$best" | cut -d' ' -f3)
  blk=${blk:-16}; sec=${sec:-8}
  echo "== fastest step: block $blk sector $sec"
  fast="--block $blk --sector $sec"
  echo "== 160x120: candidate vs every-box vs mjx.ray"
  timeout "${T1:-200}" $ofjax bench sim --batch-sizes "${SIZES1-1024,4096}" --resolution 160x120 \
    --repeats 3 --paths "${PATHS1-cand,all,ref}" $fast
  if [ -n "${SIZES3-8192,16384,32768}" ]; then
    echo "== 160x120, larger batches (houses repeated past 4,096): the largest that fits"
    timeout "${T3:-120}" $ofjax bench sim --batch-sizes "${SIZES3-8192,16384,32768}" \
      --resolution 160x120 --repeats 3 --paths cand $fast
  fi
  if [ -n "${SIZES4-64,512}" ]; then
    echo "== 640x480"
    timeout "${T4:-120}" $ofjax bench sim --batch-sizes "${SIZES4-64,512}" --resolution 640x480 \
      --repeats 3 --paths cand,all $fast
  fi
} 2>&1 | grep -v -e "Failed to import" -e "exceeds the base limit" -e "rematerialization" \
  -e "bfc_allocator" -e "EXECUTION FAILED" | tee "$out/log.txt"
exit 0
