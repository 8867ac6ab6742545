#!/usr/bin/env bash
# The calibration runs of docs/runs/calibration/: every method and reference agent side by side
# on the same episodes of a split (one compiled program per split), and the VLM-quality sweep.
#   bash scripts/calibration_runs.sh hm3d        hm3d-like, 2,000 episodes, and the q sweep
#                                                (openfrontier, q = 0 .. 1, 1,000 episodes),
#                                                and openfrontier and exploration_only with the
#                                                VLM's floor cue off and on (1,000 episodes)
#   bash scripts/calibration_runs.sh mp3d        mp3d-like, 1,000 episodes
#   bash scripts/calibration_runs.sh ovon        ovon-like:val_unseen, 1,000 episodes
#   bash scripts/calibration_runs.sh context     hm3d-like, 1,000 episodes with relations
#                                                ("plant in the bathroom"), each beside its
#                                                twin told only the category, openfrontier and
#                                                exploration_only (does the context steer?)
#   bash scripts/calibration_runs.sh choice      hm3d-like, 1,000 episodes: the three ways of
#                                                choosing frontiers with the segmenter's false
#                                                detections off and at the default (is
#                                                random_frontier's lead all false positives?)
# (one device call each, or several in one: mp3d 111 s and context 136 s in process on an H200)
# EPISODES replaces every count (a smoke test: EPISODES=4). 160x120 RGB-D, the evaluation's
# resolution, batches of 4,096 slots. Run from the repo root (scripts/device_setup.sh: the
# wheels, LOCAL=1). Runs in $OUT/<split>/, each with its command in command.txt, results.jsonl
# gzipped. The device returns at most 8 files a call: `hm3d` writes more (the sweep's came
# back only from a second call), so copy what is missing from the warm machine at once.
set -eo pipefail
source scripts/device_setup.sh
out=${OUT:-/tmp/calibration}; mkdir -p "$out"
methods=openfrontier,exploration_only,nearest_frontier,random_frontier,oracle_vlm,gt_path,gt_semantics,random_actions
common=(--resolution 160x120 --no-progress)

record() {  # $1: folder under $out, then the CLI's arguments
  local dir=$out/$1; shift
  echo "ofjax $* --out $dir" | sed "s|$out|docs/runs/calibration|g" > "$out/${dir##*/}.command.txt"
  $py -m experiments.cli "$@" --out "$dir" | tail -3
  rm -rf "$dir"/trajectories "$dir"/*/trajectories
  mv "$out/${dir##*/}.command.txt" "$dir/command.txt"
  find "$dir" -name results.jsonl -exec gzip -9f {} \;
}

{
  date -u; nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || nproc
  case $1 in
    hm3d)
      record hm3d-like run --config hm3d-like --episodes "${EPISODES:-2000}" --method $methods \
        --batch 4096 --plots 0 "${common[@]}"
      record vlm_quality sweep hm3d-like --episodes "${EPISODES:-1000}" --grid method=openfrontier \
        --grid vlm_quality=0,0.25,0.5,0.75,1 --set run.batch=4096 --no-compare "${common[@]}"
      record room_cue sweep hm3d-like --episodes "${EPISODES:-1000}" \
        --grid method=openfrontier,exploration_only --grid vlm_room_cue=0,1 --set run.batch=4096 \
        --no-compare "${common[@]}" ;;
    mp3d)
      record mp3d-like run --config mp3d-like --episodes "${EPISODES:-1000}" --method $methods \
        --batch 4096 --plots 0 "${common[@]}" ;;
    ovon)
      record ovon-like run --config ovon-like --split ovon-like:val_unseen \
        --episodes "${EPISODES:-1000}" --method $methods --batch 4096 --plots 0 "${common[@]}" ;;
    context)
      record context run --config hm3d-like --episodes "${EPISODES:-1000}" --goal-context 1 \
        --context-twins --method openfrontier,exploration_only --batch 4096 \
        --plots 0 "${common[@]}" ;;
    choice)
      record frontier_choice sweep hm3d-like --episodes "${EPISODES:-1000}" \
        --grid method=openfrontier,nearest_frontier,random_frontier --grid seg_false=0,0.34 \
        --set run.batch=4096 --no-compare "${common[@]}" ;;
    *) echo "usage: $0 hm3d|mp3d|ovon|context|choice" >&2; exit 2 ;;
  esac
} 2>&1 | tee -a "$out/calibration_$1.log"
