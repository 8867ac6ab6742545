"""`python -m experiments.bench.bench_vlm`: how close the VLM queue gets to a server's capacity.

Starts ``experiments.bench.chat_server`` in a separate process (so its CPU time is not counted) with
``--capacity`` concurrent slots of ``--latency`` s each: capacity / latency requests per second
at most. Submits ``--queries`` frontier queries at once through ``VLMQueue`` + ``OpenAIBackend``
and reports the achieved throughput as a share of that capacity, latency percentiles, and the
queue's own CPU time per query (this process's CPU time over the run, divided by the queries),
then the same queries again from the disk cache.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

from ofjax.serving.cache import AnswerCache
from ofjax.serving.openai_backend import OpenAIBackend, OpenAIConfig
from ofjax.serving.query import Query
from ofjax.serving.queue import QueueConfig, VLMQueue


def _queries(n: int, width: int, height: int) -> list[Query]:
    rng = np.random.default_rng(0)
    # Smooth noise compresses like a rendered frame (tens of kB), not like white noise.
    small = rng.integers(0, 256, (height // 16, width // 16, 3), np.uint8)
    base = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    prompt = "Assume the labeled frontiers A, B, C represent possible places to go."
    out = []
    for i in range(n):
        img = base.copy()
        img[0, 0] = (i % 256, i // 256 % 256, i // 65536)  # distinct images, realistic sizes
        out.append(Query(prompt, (cv2.imencode(".jpg", img)[1].tobytes(),)))
    return out


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process (Linux /proc), s."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _run(queue: VLMQueue, queries) -> tuple[float, float, list]:
    c0, t0 = time.process_time(), time.perf_counter()
    results = [f.result() for f in queue.submit_many(queries)]
    return time.perf_counter() - t0, time.process_time() - c0, results


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--capacity", type=int, default=64)
    p.add_argument("--latency", type=float, default=0.3)
    p.add_argument("--queries", type=int, default=2000)
    p.add_argument("--concurrency", type=int, default=64)
    p.add_argument("--resolution", default="640x480", help="image size of every query")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.resolution.split("x"))
    server = subprocess.Popen(
        [sys.executable, "-m", "experiments.bench.chat_server", "--port", "0", "--capacity",
         str(args.capacity), "--latency", str(args.latency)], stdout=subprocess.PIPE, text=True)
    try:
        url = server.stdout.readline().split()[-1]
        queries = _queries(args.queries, width, height)
        backend = OpenAIBackend(OpenAIConfig(url, "sim-vlm", timeout=30.0))
        with tempfile.TemporaryDirectory() as tmp:
            cfg = QueueConfig(max_concurrency=args.concurrency)
            with VLMQueue(backend, cfg, AnswerCache(tmp)) as q:
                wall, cpu, results = _run(q, queries)
                m = q.metrics()
            with VLMQueue(backend, cfg, AnswerCache(tmp)) as q:
                wall_c, cpu_c, _ = _run(q, queries)
                hits = q.metrics()["cache_hits"]
        server_cpu = _cpu_seconds(server.pid)
    finally:
        server.terminate()
        server.wait()
    capacity = args.capacity / args.latency
    answered = sum(r.ok for r in results)
    row = dict(queries=args.queries, answered=answered, capacity_per_s=capacity,
               throughput_per_s=answered / wall, share_of_capacity=answered / wall / capacity,
               cpu_ms_per_query=1e3 * cpu / args.queries, latency_p50_s=m["latency_p50"],
               latency_p99_s=m["latency_p99"], cached_per_s=hits / wall_c,
               cached_cpu_ms_per_query=1e3 * cpu_c / args.queries,
               # the cached rerun asks the server nothing
               server_cpu_ms_per_query=1e3 * server_cpu / m["calls"],
               image_kb=len(queries[0].images[0]) / 1e3)
    print(json.dumps(row, indent=1))


if __name__ == "__main__":
    main()
