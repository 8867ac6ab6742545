#!/usr/bin/env bash
# Time to the first result: the 2,000-episode hm3d-like evaluation
# (`ofjax run --episodes benchmark`) from fresh caches (cold) and again from the caches it
# filled (warm), with summary.json's phase_seconds; the warm run also under cProfile (the top
# of its cumulative table). BASELINE=DIR (an export of another commit's packages) runs the same
# two runs with that tree first, in the same call, and the results files are compared.
# Run from the repo root. On the device machine the mujoco wheels in .whl/ are installed first
# (LOCAL=1: already installed, PYTHON the interpreter that has them, an absolute path, e.g. $PWD/.venv/bin/python with
# JAX_PLATFORMS=cpu RUN_ARGS=--no-progress for the default CPU job); results in $OUT.
# RUN_ARGS overrides the run's flags (default: semantic VLM, one batch of 2,000 slots).
# JAX_LOG_COMPILES=1 puts each program's compile time in the runs' logs ($OUT/LABEL-PASS.log);
# NEW_XLA_FLAGS replaces XLA_FLAGS for this tree's runs only (BASELINE=$PWD compares flags);
# NO_PROFILE=1 skips the profiled warm runs.
# VARIANTS="LABEL=DIR[@XLA_FLAGS] ..." runs each tree (its own XLA_FLAGS after @) in turn instead of
# BASELINE and this tree, and compares every results file with the first variant's.
set -o pipefail
py=${PYTHON:-python3}
[ -n "$LOCAL" ] || $py -m pip install -q --no-index --no-deps --no-cache-dir \
  --upgrade --target /tmp/site .whl/*.whl || exit 1
export PYTHONUNBUFFERED=1
out=${OUT:-/tmp/first_result}; mkdir -p "$out"
args=${RUN_ARGS:---episodes benchmark --vlm semantic --batch 2000 --no-progress}
phases() {
  python3 -c "import json,sys; s=json.load(open(sys.argv[1])); print('  wall', round(s['wall_seconds'],1), {k: round(v,1) for k,v in s.get('phase_seconds',{}).items()}, 'SR', round(s['success_rate'],4), 'SPL', round(s['spl'],4))" "$1/summary.json"
}
both() {  # $1: tree, $2: label
  local tree=$1 label=$2 cache=/tmp/cache-$2
  rm -rf "$cache" "/tmp/run-$label-cold" "/tmp/run-$label-warm"
  for pass in cold warm; do
    local t0=$(date +%s.%N)
    local prof=()  # PROFILE_COLD=1: the cold pass under cProfile too (slower, for attribution)
    [ "$pass" = cold ] && [ -n "$PROFILE_COLD" ] && prof=(-m cProfile -o "$out/$label-cold.prof")
    local flags=${3-$XLA_FLAGS}; [ "$label" = new ] && flags=${NEW_XLA_FLAGS:-$flags}
    (cd "$tree" && XLA_FLAGS=$flags XDG_CACHE_HOME=$cache PYTHONPATH=/tmp/site:$PWD \
      $py "${prof[@]}" -m experiments.cli run $args --out "/tmp/run-$label-$pass" \
      > "$out/$label-$pass.log" 2>&1)
    echo "$label $pass: process $(python3 -c "import time;print(round(time.time()-$t0,1))") s"
    phases "/tmp/run-$label-$pass"
  done
  [ -n "$NO_PROFILE" ] && return
  (cd "$tree" && XDG_CACHE_HOME=$cache PYTHONPATH=/tmp/site:$PWD $py -m cProfile -o \
    "$out/$label-warm.prof" -m experiments.cli run $args --out "/tmp/run-$label-prof" \
    > /dev/null 2>&1)
  for p in "$out/$label"-*.prof; do
    python3 -c "import pstats,sys; pstats.Stats(sys.argv[1]).sort_stats('cumulative').print_stats(60)" \
      "$p" | sed -n '1,95p' | cut -c1-160 > "${p%.prof}-profile.txt"
  done
}
{
  date -u; nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || nproc
  $py -c "import jax; print('jax', jax.__version__, jax.devices())"
  if [ -n "$VARIANTS" ]; then
    first=
    for v in $VARIANTS; do
      label=${v%%=*} spec=${v#*=}; dir=${spec%%@*}
      if [ "$dir" = "$spec" ]; then both "$dir" "$label"; else both "$dir" "$label" "${spec#*@}"; fi
      [ -z "$first" ] && { first=$label; continue; }
      for pass in cold warm; do
        cmp "/tmp/run-$first-$pass/results.jsonl" "/tmp/run-$label-$pass/results.jsonl" \
          && echo "results.jsonl identical ($first, $label, $pass)"
      done
    done
  else
    [ -n "$BASELINE" ] && both "$BASELINE" base
    both "$PWD" new
    if [ -n "$BASELINE" ]; then
      for pass in cold warm; do
        cmp "/tmp/run-base-$pass/results.jsonl" "/tmp/run-new-$pass/results.jsonl" \
          && echo "results.jsonl identical ($pass)"
      done
    fi
  fi
  cat "$out"/*-profile.txt 2>/dev/null
} 2>&1 | tee "$out/first_result.log"
