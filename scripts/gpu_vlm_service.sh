#!/usr/bin/env bash
# The device-machine runs behind BENCHMARKS.md's VLM service figures, in one call
# (repo root, mujoco wheels in .whl/, transformers 5.27.1 and what it needs in .whl/hf/; results
# in $OUT). Its 16 cores let the queue and the stand-in server run without sharing 2 cores.
# 1. The HF backend's tests, with a CUDA device present (test_on_the_gpu_when_present runs).
# 2. bench_vlm: the queue against a 64-slot x 300 ms server at QUERIES queries, both resolutions.
# 3. ofjax run --vlm openai, EPISODES episodes, lockstep, twice against one server with faults,
#    each run with its own fresh cache (so both ask the server): the results must be identical.
# LOCAL=1 skips the wheels (a dry run here); RUN_ARGS adds flags to both runs; PARTS picks
# sections (default hf,queue,runs); PARALLEL=1 makes the two runs at once; SERVER sets the runs' server (reproducibility does not need
# its latency: a faster one keeps the pair inside one call).
set -o pipefail
[ -n "$LOCAL" ] || python3 -m pip install -q --no-index --no-deps --no-cache-dir --upgrade \
  --target /tmp/site .whl/*.whl $(ls .whl/hf/*.whl 2>/dev/null) || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
out=${OUT:-/tmp/gpu_vlm_service}; mkdir -p "$out"
ofjax="python3 -m experiments.cli"
episodes=${EPISODES:-256}
{
  date -u; nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc
  python3 -c "import transformers, torch, aiohttp; print('transformers', transformers.__version__,
'torch', torch.__version__, 'aiohttp', aiohttp.__version__)"
  parts=${PARTS:-hf,queue,runs}
  if [[ $parts == *hf* ]]; then
  echo "== HF backend tests on a machine with a GPU"
  timeout "${T1:-150}" python3 -m pytest -q -p no:cacheprovider -rs tests/test_hf_backend.py \
    2>&1 | tail -4
  fi
  [[ $parts == *queue* ]] && for res in 160x120 640x480; do
    echo "== queue vs 64 x 300 ms server, $res"
    timeout "${T2:-60}" python3 -m experiments.bench.bench_vlm --queries "${QUERIES:-8000}" \
      --resolution "$res"
  done
  [[ $parts == *runs* ]] || exit 0
  echo "== $episodes episodes, openai backend, lockstep, two runs; server ${SERVER:-default}"
  python3 -m experiments.bench.chat_server --port 0 ${SERVER:---capacity 64 --latency 0.3} \
    --fault 429=0.03 --fault 500=0.03 > "$out/server.txt" &
  server=$!
  sleep 3; url=$(awk '{print $NF}' "$out/server.txt")
  one_run() {
    timeout "${T3:-200}" $ofjax run --episodes "$episodes" --batch "$episodes" --vlm openai \
      --vlm-url "$url" --vlm-model sim-vlm --vlm-cache "/tmp/cache_$1" --out "/tmp/run_$1" \
      --no-progress --plots 0 $RUN_ARGS > "/tmp/run_$1.txt" 2>&1
    tail -3 "/tmp/run_$1.txt"
  }
  if [ -n "$PARALLEL" ]; then  # two processes sharing the GPU: the runs wait on the server
    export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.4}
    one_run a & a=$!
    one_run b & b=$!
    wait $a $b  # not a bare wait: the server is a background job too
  else
    one_run a; one_run b
  fi
  kill $server
  python3 - <<'EOF'
import json
rows = [[json.loads(l) for l in open(f"/tmp/run_{r}/results.jsonl")] for r in "ab"]
svc = [json.load(open(f"/tmp/run_{r}/summary.json"))["vlm_service"] for r in "ab"]
print("episodes", len(rows[0]), len(rows[1]), "identical:", rows[0] == rows[1])
print("differing rows:", sum(x != y for x, y in zip(*rows)))
for r, s in zip("ab", svc):
    q = s["queue"]
    print(r, {k: q[k] for k in ("queries", "cache_hits", "answered", "failed", "calls",
                                "retries")}, "loop", s["loop"])
EOF
} 2>&1 | grep -v -e "Failed to import" -e "exceeds the base limit" -e "rematerialization" \
  -e "bfc_allocator" | tee "$out/log.txt"
exit 0
