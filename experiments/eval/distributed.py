"""One `ofjax run` over several processes (hosts) through ``jax.distributed``.

``ofjax run ... --num-processes N --process-id I --coordinator HOST:PORT`` starts process I of
N; all N are started with the same flags (the same ``--out``, on a file system they share) and
process 0's HOST:PORT. The scheme is the simplest that gives the single-process run's files:

1. Every process calls ``initialize`` first, before anything else uses JAX.
2. Every process draws all of the run's episodes (they are a function of the flags) and checks
   ``--out`` (read only); then all meet at a barrier, and only process 0 writes config.json.
3. The run's device batches (of ``--batch`` episodes, as in a single-process run) are dealt
   round-robin: batch b goes to process b % N, which runs the episodes of its batches on its
   own local devices (streamed through one batch's slots, or batch by batch; sharded over the
   devices when it has several: ``runner.run_batches``) and appends its rows to its own part
   file ``results.p<I>.jsonl`` and its timings to ``timing.p<I>.json``. Each process writes
   the trajectory pictures of its own episodes (distinct files).
4. All meet at a second barrier; process 0 merges the part files into results.jsonl in episode
   order (each row names its episode ``index``), deletes them and writes
   summary.json from the whole results.jsonl, as a single-process run does. results.jsonl is
   byte for byte the single-process run's; summary.json differs in timing fields and
   ``environment`` only.

No array crosses processes: each process's programs run on its local devices alone. The
barriers are ``jax.experimental.multihost_utils.sync_global_devices``, a tiny all-reduce; on
CPU, jax 0.10.2 does cross-process collectives through gloo by default (set here explicitly).
``--resume`` continues a killed multi-process run when started with the same N (config.json
records N; another N is refused as another config). If results.jsonl is there, the merge was
done and nothing is rerun. Otherwise each process cuts a torn last line off its part file and
runs the rest of its share: the episodes whose rows are missing (batch by batch: a batch with
rows still missing runs whole again, the same seed giving the same rows, and only the missing
rows are appended); the merge then gives the uninterrupted run's results.jsonl.
It runs the simulated VLMs inside the compiled loop only (an external VLM is refused).
"""
from __future__ import annotations

import json
import os
import re

from experiments.eval import report
PART_NAME = "results.p{}.jsonl"
TIMING_NAME = "timing.p{}.json"
INIT_TIMEOUT_S = 300  # how long a process waits for the others to connect


def check_flags(num_processes, process_id, coordinator) -> None:
    """ValueError (one line) unless the three flags come together and fit each other."""
    given = [num_processes is not None, process_id is not None, bool(coordinator)]
    if not any(given):
        return
    if not all(given):
        raise ValueError("--num-processes, --process-id and --coordinator go together")
    if num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    if not re.fullmatch(r"\[?[\w.:-]+\]?:\d{1,5}", coordinator) or not (
            0 < int(coordinator.rsplit(":", 1)[1]) < 65536):
        raise ValueError(f"bad --coordinator {coordinator!r}: expected HOST:PORT")


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Joins the process group (blocks until all ``num_processes`` have connected). Must come
    before any other JAX use. One process (N = 1) needs no group and starts none."""
    if num_processes <= 1:
        return
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id,
                                   initialization_timeout=INIT_TIMEOUT_S)
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"--coordinator {coordinator}: cannot join the {num_processes}-"
                         f"process group: {first}") from None


def process() -> tuple[int, int]:
    """(this process's index, process count)."""
    import jax

    return jax.process_index(), jax.process_count()


def barrier(name: str) -> None:
    """Waits until every process of the group has come here (no-op for one process)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def owned(starts, index: int, count: int) -> list:
    """The batch starts (episode indices, in run order) dealt to process ``index``."""
    return [lo for b, lo in enumerate(starts) if b % count == index]


def part_path(out: str, index: int) -> str:
    return os.path.join(out, PART_NAME.format(index))


def write_timing(out: str, index: int, timing: list, compile_s: float, memory,
                 resumed: int = 0) -> None:
    """This process's timing rows (``resumed``: the rows an earlier, killed run wrote)."""
    path = os.path.join(out, TIMING_NAME.format(index))
    with open(path + ".tmp", "w") as f:
        json.dump(dict(timing=timing, compile_seconds=compile_s, memory=memory,
                       resumed=resumed), f)
    os.replace(path + ".tmp", path)


def remove_parts(out: str, count: int) -> None:
    for i in range(count):
        for path in (part_path(out, i), os.path.join(out, TIMING_NAME.format(i))):
            if os.path.exists(path):
                os.remove(path)


def merge(out: str, total: int, count: int):
    """Process 0, after the last barrier: the part files -> results.jsonl (episode order,
    ``report.write_in_order``); the parts' timings -> (this invocation's timing rows, process
    by process, compile seconds (the slowest process's), memory plan, episodes whose rows an
    earlier invocation wrote). Deletes the part files once results.jsonl is whole."""
    lines, timings = [], []
    for i in range(count):
        with open(part_path(out, i), "rb") as f:
            lines += f.read().split(b"\n")[:-1]
        with open(os.path.join(out, TIMING_NAME.format(i))) as f:
            timings.append(json.load(f))
    batches = [row for t in timings for row in t["timing"]]
    report.write_in_order(os.path.join(out, "results.jsonl"), lines, total)
    remove_parts(out, count)
    compile_s = max(t["compile_seconds"] for t in timings)
    memory = next((t["memory"] for t in timings if t["memory"] is not None), None)
    return batches, compile_s, memory, sum(t["resumed"] for t in timings)
