#!/usr/bin/env bash
# PointNav training on the device machine, one call of at most 10 minutes. Run from
# the repo root with the mujoco wheels in .whl/. The run folder lives on the device's disk
# (RUN, default /tmp/pointnav), so back-to-back calls on a warm machine resume one another.
# Stages, each optional:
#   T > 0 (default 540 s): train (resume) for MINUTES with ENVS environments (INIT: a weights
#     folder to start from when RUN holds no checkpoint).
#   EVAL=1: score the current weights on the held-out houses (EVAL_HOUSES) without training
#     (T=0 with INIT and no run folder yet: INIT's weights).
#   COMPARE=N: ofjax run on the same N ObjectNav episodes with the map-based controller and
#     with the trained policy; both summaries land in $OUT.
# LOCAL=1 skips installing the wheels (already in /tmp/site).
# Returned in $OUT: log.jsonl, curves.png, summary.json (the last stage's), and (WEIGHTS=1)
# the weights folder as a tarball cut in 15 MB pieces (cat weights.tgz.* | tar xz).
set -o pipefail
source scripts/device_setup.sh
run=${RUN:-/tmp/pointnav}
out=${OUT:-/tmp/gpu_train_pointnav}; mkdir -p "$out"
ofjax="python3 -m experiments.cli"
quiet() { grep -v -e "Failed to import" -e "rematerialization" -e "bfc_allocator"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
if [ "${T:-540}" -gt 0 ]; then
  timeout "${T:-540}" $ofjax pointnav train --out "$run" --no-progress --envs "${ENVS:-256}" \
    --iterations "${ITERATIONS:-2000}" --minutes "${MINUTES:-8.5}" ${INIT:+--init "$INIT"} \
    ${ROLLOUT:+--rollout-steps "$ROLLOUT"} 2>&1 | quiet | tail -20
  tail -2 "$run/log.jsonl"
  # before the slower stages, so a call cut short still brings the weights back
  [ -n "$WEIGHTS" ] && tar czf - -C "$run" weights train_config.json | split -b 15m - "$out/weights.tgz."
fi
if [ -n "$EVAL" ]; then
  # --iterations = the iterations done: no training, straight to the held-out evaluation (with
  # T=0 on a fresh machine: INIT's weights, iteration 0)
  done_its=0
  [ -e "$run/log.jsonl" ] && done_its=$(tail -1 "$run/log.jsonl" |
    python3 -c "import json,sys; print(json.load(sys.stdin)['iteration'])")
  timeout "${TE:-240}" $ofjax pointnav train --out "$run" --no-progress --envs "${ENVS:-256}" \
    --iterations "$done_its" --eval-houses "${EVAL_HOUSES:-64}" ${INIT:+--init "$INIT"} \
    ${ROLLOUT:+--rollout-steps "$ROLLOUT"} 2>&1 |
    quiet | tail -14
fi
cp "$run/log.jsonl" "$run/curves.png" "$run/summary.json" "$out/" 2>/dev/null
if [ -n "$COMPARE" ]; then
  for c in map pointnav; do
    echo "== ObjectNav, $COMPARE episodes, controller $c"
    w=; [ $c = pointnav ] && w="--weights $run/weights"
    rm -rf "/tmp/objnav_$c"  # a fresh run each call, not a resume of an older one
    # the policy reads 224 x 224 depth: both controllers see the same 320 x 240 camera
    timeout "${TC:-200}" $ofjax run --episodes "$COMPARE" --batch "$COMPARE" --controller $c $w \
      --resolution 320x240 --vlm semantic --out "/tmp/objnav_$c" --no-progress --plots 0 2>&1 \
      | quiet | tail -4
    cp "/tmp/objnav_$c/summary.json" "$out/objnav_$c.json"
  done
fi
exit 0
