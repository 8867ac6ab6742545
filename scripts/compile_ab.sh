#!/usr/bin/env bash
# The 2,000-episode evaluation (`ofjax run --episodes benchmark`) with the episodes already made
# and empty compile caches (cold), then again (warm), for BASELINE (an export of another
# commit's packages) and this tree side by side, with the chunk program's XLA compile or cache
# load time (JAX_LOG_COMPILES) and its cache entry's size; the rows are compared. What it
# isolates is the programs' cost: both trees read the episodes the baseline's first run made
# (their cache is shared; each tree has its own compile and program caches).
# Run from the repo root on the device machine (the mujoco wheels in .whl/ are installed
# first); results in $OUT. RUN_ARGS overrides the run's flags.
set -o pipefail
[ -n "$BASELINE" ] || { echo "BASELINE=DIR (an export of the packages to compare) is needed"; exit 2; }
python3 -m pip install -q --no-index --no-deps --no-cache-dir --upgrade \
  --target /tmp/site .whl/*.whl || exit 1
export PYTHONUNBUFFERED=1 JAX_LOG_COMPILES=1
out=${OUT:-/tmp/compile_ab}; mkdir -p "$out" /tmp/ab-episodes
args=${RUN_ARGS:---episodes benchmark --vlm semantic --batch 2000 --no-progress}
phases() {
  python3 -c "import json,sys; s=json.load(open(sys.argv[1])); print('  wall', round(s['wall_seconds'],1), {k: round(v,1) for k,v in s.get('phase_seconds',{}).items()}, 'SR', round(s['success_rate'],4), 'SPL', round(s['spl'],4), 'agent-steps/s', round(s['agent_steps_per_second']))" "$1/summary.json"
}
one() {  # $1: label, $2: tree
  mkdir -p "/tmp/ab-$1/ofjax"; ln -sfn /tmp/ab-episodes "/tmp/ab-$1/ofjax/episodes"
  for pass in cold warm; do
    local t0=$(date +%s.%N)
    (cd "$2" && XDG_CACHE_HOME=/tmp/ab-$1 PYTHONPATH=/tmp/site:$PWD python3 -m experiments.cli \
      run $args --out "/tmp/ab-run-$1-$pass" > "$out/$1-$pass.log" 2>&1)
    echo "$1 $pass: process $(python3 -c "import time;print(round(time.time()-$t0,1))") s"
    phases "/tmp/ab-run-$1-$pass"
    grep -o "Finished XLA compilation of jit(call) in [0-9.]* s" "$out/$1-$pass.log" | head -1
  done
  ls -l "/tmp/ab-$1/ofjax/xla" | sort -k5 -n | tail -1 | awk '{print "  largest compile cache entry", $5, "bytes"}'
}
{
  date -u; nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || nproc
  one base "$BASELINE"
  one new "$PWD"
  for pass in cold warm; do
    cmp "/tmp/ab-run-base-$pass/results.jsonl" "/tmp/ab-run-new-$pass/results.jsonl" \
      && echo "results.jsonl identical ($pass)"
  done
} 2>&1 | tee "$out/compile_ab.log"
