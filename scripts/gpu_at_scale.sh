#!/usr/bin/env bash
# The device-machine runs behind BENCHMARKS.md's experiments-at-scale figures, in one
# call of at most 10 minutes (repo root, mujoco wheels in .whl/; results in $OUT).
# 1. End-to-end agent-steps/s (experiments.bench.bench_run) over batch sizes, geometric detector +
#    map controller (SIZES1; REF_SIZES: sparse vs dense loop side by side) and FrontierNet +
#    PointNav network, random weights (SIZES2), FrontierNet in float32 and bfloat16.
#    STREAM_EPISODES (default 16384) episodes through STREAM_SIZES (default 4096) slots,
#    streamed (a slot takes the next episode as its own ends) vs batch by batch (part stream),
#    at each of STREAM_CHUNKS' chunk lengths (default "50 25 10"; batch by batch with the first
#    only; the episodes are generated once, then read from the cache).
# 2. The 2,000-episode hm3d-like evaluation (`ofjax run --episodes benchmark`), wall time with
#    episode generation and compilation, in one batch; then again from the caches; then from
#    the caches through each of EVAL_SLOTS' slot counts (default 1024).
# 3. A threshold x method sweep: side by side in one program vs one point after another.
# 4. Where a step's time goes (experiments.bench.profile_loop, PROFILE_BATCH episodes, command
#    buffers off so that every kernel keeps its HLO name): the first 50 steps, then a whole
#    batch traced from chunk TAIL_CHUNK on (the tail, where few episodes are left).
# BASELINE=DIR (an export of another commit's packages) times section 1's geometric + map
# batches, and the stream part's first chunk length, with that tree too, in the same call.
# 5. learned_trained: FrontierNet trained for TRAIN_ITERATIONS steps at input side TRAIN_INPUT
#    (scripts/gpu_train_frontiernet.sh, bfloat16, into RUN), then learned + PointNav (bfloat16) at SIZES2 and
#    LEARNED_RES with it and policies/weights/pointnav_mjx.
# LOCAL=1 skips installing the wheels; PARTS picks sections (default e2e,eval,sweep,profile;
# also stream, learned_trained);
# MAX_STEPS (default 500) and REPEATS (default 3 / 2) bound section 1 to fit a call.
set -o pipefail
[ -n "$LOCAL" ] || python3 -m pip install -q --no-index --no-deps --no-cache-dir \
  --upgrade --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
out=${OUT:-/tmp/gpu_at_scale}; mkdir -p "$out"
ofjax="python3 -m experiments.cli"
parts=${PARTS:-e2e,eval,sweep,profile}
{
  date -u; nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  if [[ $parts == *e2e* ]]; then
    echo "== end to end: geometric + map (REF_SIZES: also the dense loop, side by side)"
    [ -n "$REF_SIZES" ] && timeout "${T0:-240}" python3 -m experiments.bench.bench_run \
      --setups geometric+map --batch-sizes "$REF_SIZES" --repeats "${REPEATS:-3}" \
      --max-steps "${MAX_STEPS:-500}" --reference
    bench1="python3 -m experiments.bench.bench_run --setups geometric+map --batch-sizes
      ${SIZES1-256,1024,4096} --repeats ${REPEATS:-3} --max-steps ${MAX_STEPS:-500}"
    if [ -n "${SIZES1-256,1024,4096}" ]; then  # SIZES1= (empty) skips this setup
      [ -n "$BASELINE" ] && echo "-- $BASELINE" && (cd "$BASELINE" &&
        PYTHONPATH=/tmp/site:$PWD timeout "${T1:-150}" $bench1)
      echo "-- this tree"
      timeout "${T1:-150}" $bench1
    fi
    if [ -n "${SIZES2-256,1024,4096}" ]; then  # SIZES2= (empty) skips this setup
      # LEARNED_STREAM=N: N episodes streamed through each batch size instead of whole batches
      echo "== end to end: learned + pointnav (random weights; LEARNED_SETUPS); $(date -u +%T)"
      timeout "${T2:-150}" python3 -m experiments.bench.bench_run \
        --setups "${LEARNED_SETUPS:-learned-bf16+pointnav,learned+pointnav}" \
        --batch-sizes "${SIZES2-256,1024,4096}" --repeats "${REPEATS:-2}" \
        --max-steps "${MAX_STEPS:-500}" \
        ${LEARNED_STREAM:+--stream-episodes "$LEARNED_STREAM" --streamed-only}
    fi
  fi
  if [[ $parts == *learned_trained* ]]; then
    # keyframe detection runs on the keyframes only, so its cost follows their count, which the
    # weights drive: train FrontierNet first (scripts/gpu_train_frontiernet.sh, bfloat16), then time with it
    # at TRAIN_INPUT (default 160): the 160x120 sensor's side, not upsampled to 320 (4x the
    # pixels, no more information; the original's 320 crop comes from 640x480 frames)
    echo "== FrontierNet training at ${TRAIN_INPUT:-160}, ${TRAIN_ITERATIONS:-5000} steps; $(date -u +%T)"
    LOCAL=1 T=${TT:-300} MINUTES=${TRAIN_MINUTES:-4.6} ITERATIONS=${TRAIN_ITERATIONS:-5000} \
      INPUT=${TRAIN_INPUT:-160} DTYPE=bfloat16 EVAL_HOUSES=16 EVAL_KEYFRAMES=256 \
      bash scripts/gpu_train_frontiernet.sh
    # at LEARNED_RES (default 160x120, `ofjax run`'s default camera): the sensor FrontierNet
    # trains on, and the shipped PointNav policy reads 112 x 112 depth
    echo "== learned + pointnav with the trained weights at ${LEARNED_RES:-160x120}; $(date -u +%T)"
    timeout "${T2:-280}" python3 -m experiments.bench.bench_run --setups learned-bf16+pointnav \
      --batch-sizes "${SIZES2:-4096}" --repeats 1 --max-steps "${MAX_STEPS:-500}" \
      --learned-resolution "${LEARNED_RES:-160x120}" --weights policies/weights/pointnav_mjx \
      --frontier-weights "${RUN:-/tmp/frontiernet}/weights"
  fi
  if [[ $parts == *stream* ]]; then
    ways=${STREAM_ONLY:+--streamed-only}  # STREAM_ONLY=1: no batch-by-batch run beside
    for c in ${STREAM_CHUNKS:-50 25 10}; do
      echo "== ${STREAM_EPISODES:-16384} episodes streamed through the slots ($c-step chunks)" \
        "$([ -n "$ways" ] && echo alone || echo vs batch by batch); $(date -u +%T)"
      timeout "${T7:-300}" python3 -m experiments.bench.bench_run --setups geometric+map \
        --batch-sizes "${STREAM_SIZES:-4096}" --stream-episodes "${STREAM_EPISODES:-16384}" \
        --repeats 1 --max-steps "${MAX_STEPS:-500}" --chunk-steps "$c" $ways
      ways=--streamed-only
    done
    if [ -n "$BASELINE" ]; then  # the first chunk length in the BASELINE tree, streamed only
      c=$(set -- ${STREAM_CHUNKS:-50 25 10}; echo "$1")
      echo "-- $BASELINE, $c-step chunks, streamed only; $(date -u +%T)"
      (cd "$BASELINE" && PYTHONPATH=/tmp/site:$PWD timeout "${T7:-300}" python3 -m \
        experiments.bench.bench_run --setups geometric+map --batch-sizes "${STREAM_SIZES:-4096}" \
        --stream-episodes "${STREAM_EPISODES:-16384}" --repeats 1 --max-steps \
        "${MAX_STEPS:-500}" --chunk-steps "$c" --streamed-only)
    fi
  fi
  if [[ $parts == *eval* ]]; then
    # twice: the first run generates the episodes and compiles; the second reads both from the
    # caches (~/.cache/ofjax/episodes, ~/.cache/ofjax/xla), as a rerun or a sweep's next point
    TIMEFORMAT="wall %R s"
    for pass in first second; do
      echo "== hm3d-like benchmark split (2,000 episodes), one batch, $pass run"
      rm -rf /tmp/eval2000
      time timeout "${T3:-120}" $ofjax run --episodes benchmark --batch 2000 --vlm semantic \
        --no-progress --plots 0 --out /tmp/eval2000 | tail -3
      cp /tmp/eval2000/results.jsonl "/tmp/eval2000_$pass.jsonl"
      cp /tmp/eval2000/summary.json "$out/eval2000_${pass}_summary.json"
    done
    # deterministic per seed: the two runs' rows, field by field
    python3 - <<'PY'
import json
a, b = ([json.loads(l) for l in open(f"/tmp/eval2000_{p}.jsonl")] for p in ("first", "second"))
d = [x["episode_id"] for x, y in zip(a, b) if x != y]
print(f"rows that differ between the two runs: {len(d)} of {len(a)}", d[:5])
PY
    for slots in ${EVAL_SLOTS-1024}; do
      echo "== the same 2,000 episodes streamed through $slots slots, from the caches"
      rm -rf /tmp/eval2000
      time timeout "${T3:-120}" $ofjax run --episodes benchmark --batch "$slots" \
        --vlm semantic --no-progress --plots 0 --out /tmp/eval2000 | tail -3
      cp /tmp/eval2000/summary.json "$out/eval2000_slots${slots}_summary.json"
      cmp -s /tmp/eval2000/results.jsonl /tmp/eval2000_second.jsonl &&
        echo "rows identical to the one-batch run's" || echo "ROWS DIFFER from the one-batch run's"
    done
  fi
  if [[ $parts == *sweep* ]]; then
    echo "== sweep: 3 tau_merge x 3 T_stall x 2 methods, ${SWEEP_EPISODES:-256} episodes"
    timeout "${T4:-200}" $ofjax sweep hm3d-like --set run.episodes="${SWEEP_EPISODES:-256}" \
      --set run.width=160 --set run.height=120 --set run.plots=0 --no-progress \
      --grid manager.tau_merge=1.2,1.8,2.4 --grid manager.t_stall=10,15,20 \
      --grid run.method=openfrontier,nearest_frontier --out /tmp/sweep | tail -2
  fi
  if [[ $parts == *profile* ]]; then
    echo "== where the time goes, ${PROFILE_BATCH:-4096} episodes, the first 50 steps"
    XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout "${T5:-150}" python3 -m \
      experiments.bench.profile_loop --batch "${PROFILE_BATCH:-4096}" --max-steps 50 \
      --json "$out/profile_head.json"
    echo "== ... a whole batch, traced from chunk ${TAIL_CHUNK:-4}"
    XLA_FLAGS=--xla_gpu_enable_command_buffer= timeout "${T6:-240}" python3 -m \
      experiments.bench.profile_loop --batch "${PROFILE_BATCH:-4096}" --max-steps 500 \
      --trace-from-chunk "${TAIL_CHUNK:-4}" --json "$out/profile_tail.json"
  fi
} 2>&1 | grep -v -e "Failed to import" -e "exceeds the base limit" -e "rematerialization" \
  -e "bfc_allocator" | tee "$out/log.txt"
exit 0
