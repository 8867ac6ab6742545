#!/usr/bin/env bash
# The perception calibration probe: on EPISODES hm3d-like episodes (default 500, 160x120 RGB-D,
# the evaluation's resolution), sweeps of the verification false-accept rate (VFA values),
# each one compiled program:
#   - openfrontier over VLM quality q x VFA,
#   - the other methods and reference agents over VFA,
# then `ofjax report` of each (per method and point: SR, SPL with house-clustered intervals,
# failure modes). Run from the repo root (scripts/device_setup.sh: the wheels, LOCAL=1).
# Results in $OUT.
set -eo pipefail
source scripts/device_setup.sh
out=${OUT:-/tmp/calibration_probe}; mkdir -p "$out"
n=${EPISODES:-500}
vfa=${VFA:-0,0.03,0.06,0.1}
common=(--episodes "$n" --resolution 160x120 --set run.batch=4096 --no-compare --no-progress)
{
  date -u; nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || nproc
  $py -m experiments.cli sweep hm3d-like "${common[@]}" --grid method=openfrontier \
    --grid vlm_quality=0,0.25,0.5,0.75,1 --grid verify_false_accept="$vfa" \
    --out "$out/quality" | tail -4
  $py -m experiments.cli sweep hm3d-like "${common[@]}" \
    --grid method=exploration_only,nearest_frontier,random_frontier,oracle_vlm,gt_path,gt_semantics,random_actions \
    --grid verify_false_accept="$vfa" --out "$out/methods" | tail -4
  for s in quality methods; do
    $py -m experiments.cli report "$out/$s" --trajectories 0 > /dev/null
    cat "$out/$s/report/sweep_all.csv" "$out/$s/report/failure_modes.csv"
  done
  rm -rf "$out"/*/*/trajectories
} 2>&1 | tee "$out/probe.log"
