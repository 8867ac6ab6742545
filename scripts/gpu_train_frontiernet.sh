#!/usr/bin/env bash
# FrontierNet training on the device machine, one call of at most 10 minutes. Run from
# the repo root with the mujoco wheels in .whl/. The run folder lives on the device's disk
# (RUN, default /tmp/frontiernet), so back-to-back calls on a warm machine resume one another;
# a run folder keeps its network: ENCODER, INPUT, BATCH, HOUSES must not change between calls.
# Stages, each optional:
#   T > 0 (default 540 s): train (resume) for MINUTES towards ITERATIONS optimiser steps in
#     total, BATCH keyframes each, from HOUSES training houses; ENCODER resnet34 | resnet18,
#     INPUT the network's input side (a multiple of 32), RESOLUTION the sensor (WxH), DTYPE
#     float32 or bfloat16 (mixed precision; checkpoints hold float32 weights either way).
#   WEIGHTS=1: return pieces of the weights folder as a tarball cut in 15 MB pieces (cat
#     weights.tgz.* | tar xz), right after training so that a call cut short still brings them.
#     A call returns 64 MiB at most, so four pieces: PIECES names them (default "aa ab ac ad");
#     ResNet-34's ~100 MB take a second call on the warm machine, T=0 WEIGHTS=1 PIECES="ae af
#     ag" (the pieces stay in RUN until the next training stage).
#   EVAL=1: score the current weights on EVAL_HOUSES held-out houses (EVAL_KEYFRAMES keyframes)
#     without training, unless the training stage has (it does once ITERATIONS are done).
#   COMPARE=N: ofjax run on the same N ObjectNav episodes with the geometric and with the
#     learned frontier detector (RUN's weights), semantic simulated VLM; both summaries and
#     per-episode rows land in $OUT.
#   DETECT=1: detection frames/s (experiments.bench.bench_frontiers) at batch 256 and 1,024,
#     geometric vs FrontierNet (DETECT_ENCODERS, INPUT; float32 and bfloat16) on the sensor's
#     keyframes, each row printed as it is measured.
# LOCAL=1 skips installing the wheels (already in /tmp/site).
# Returned in $OUT: log.jsonl, curves.png, summary.json (the last stage's). At most 8 files
# come back from a call: with COMPARE and DETECT, ask for no PIECES.
set -o pipefail
source scripts/device_setup.sh
run=${RUN:-/tmp/frontiernet}
out=${OUT:-/tmp/gpu_train_frontiernet}; mkdir -p "$out"
ofjax="python3 -m experiments.cli"
quiet() { grep -v -e "Failed to import" -e "rematerialization" -e "bfc_allocator"; }
net="--encoder ${ENCODER:-resnet34} --input-size ${INPUT:-320} --resolution ${RESOLUTION:-160x120}"
data="--houses ${HOUSES:-1024} --batch ${BATCH:-32}"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
if [ "${T:-540}" -gt 0 ]; then
  rm -f "$run"/weights.tgz.*
  timeout "${T:-540}" $ofjax frontiernet train --out "$run" --no-progress $net $data \
    --iterations "${ITERATIONS:-20000}" --minutes "${MINUTES:-8.5}" --dtype "${DTYPE:-float32}" \
    --eval-houses "${EVAL_HOUSES:-64}" --eval-keyframes "${EVAL_KEYFRAMES:-2048}" 2>&1 | quiet | tail -24
  tail -2 "$run/log.jsonl"
fi
if [ -n "$WEIGHTS" ]; then
  [ -e "$run/weights.tgz.aa" ] || tar czf - -C "$run" weights train_config.json |
    split -b 15m - "$run/weights.tgz."
  ls "$run"/weights.tgz.*
  for p in ${PIECES:-aa ab ac ad}; do cp "$run/weights.tgz.$p" "$out/"; done
fi
# (a training stage that reached ITERATIONS has scored the held-out houses already)
if [ -n "$EVAL" ] && ! grep -q '"eval/precision"' "$run/summary.json" 2>/dev/null; then
  # --iterations = the iterations done: no training, straight to the held-out evaluation
  done_its=$(tail -1 "$run/log.jsonl" | python3 -c "import json,sys; print(json.load(sys.stdin)['iteration'])")
  timeout "${TE:-300}" $ofjax frontiernet train --out "$run" --no-progress $net $data \
    --iterations "$done_its" --eval-houses "${EVAL_HOUSES:-64}" \
    --eval-keyframes "${EVAL_KEYFRAMES:-2048}" 2>&1 | quiet | tail -24
fi
cp "$run/log.jsonl" "$run/curves.png" "$run/summary.json" "$out/" 2>/dev/null
if [ -n "$DETECT" ]; then
  echo "== detection frames/s"
  timeout "${TD:-300}" python3 -m experiments.bench.bench_frontiers --batch-sizes "${DETECT_SIZES:-256,1024}" \
    --resolution "${RESOLUTION:-160x120}" --encoders "${DETECT_ENCODERS:-resnet34,resnet18}" \
    --input-size "${INPUT:-320}" 2>&1 | quiet | tee "$out/detect.txt"
fi
if [ -n "$COMPARE" ]; then
  for f in geometric learned; do
    echo "== ObjectNav, $COMPARE episodes, frontiers $f"
    w=; [ $f = learned ] && w="--frontier-weights $run/weights"
    timeout "${TC:-240}" $ofjax run --episodes "$COMPARE" --batch "$COMPARE" --vlm semantic \
      --frontiers $f $w --out "/tmp/objnav_$f" --no-progress --plots 0 2>&1 | quiet | tail -4
    cp "/tmp/objnav_$f/summary.json" "$out/objnav_$f.json"
    cp "/tmp/objnav_$f/results.jsonl" "$out/objnav_$f.jsonl"
  done
fi
exit 0
