"""`python -m experiments.bench.bench_program`: how big the episode loop's chunk program is, and
what compiling and loading it costs.

The chunk program (``experiments.eval.loop.run_chunk`` under vmap, as ``ofjax run`` compiles it) is
most of a run's compile time, and its size is set by how often each stage is copied: every
block size of a ``sparse_batch`` cond or loop is one more copy of what it runs. For a run's
shapes (``--split``, ``--batch``, the run's loop settings, from stand-in inputs) this prints
the jaxpr equations per named stage (render, detect, agent, controller, ...), the StableHLO
op and while-loop counts, the lowering and XLA compile times, the optimized module's fusion
count, and the serialized executable's size and load time (what a warm run reads from the
persistent compile cache).

Usage: ``python -m experiments.bench.bench_program --batch 2000``. On a CPU ``--batch 128`` has the
block structure of any larger batch: its smallest block (a quarter) still holds
``sparse_min_batch`` episodes, so every nested cond and loop is as sparse as at 2,000.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import re
import tempfile
import time

import jax
import numpy as np
from jax.extend import core as jcore

from experiments.eval import runner
from experiments.eval.batches import Batches

STAGES = ("render", "detect", "vlm_segmenter", "agent", "controller", "physics", "metrics")


def stage_counts(jaxpr) -> collections.Counter:
    """Equations per named stage of ``jaxpr`` (a ClosedJaxpr), sub-jaxprs expanded where they
    are used: what lowering copies into the program."""
    counts = collections.Counter()

    def walk(j, stack):
        for e in j.eqns:
            names = stack + str(e.source_info.name_stack).split("/")
            subs = [v for v in e.params.values() if isinstance(v, (jcore.ClosedJaxpr, jcore.Jaxpr))]
            subs += [x for v in e.params.values() if isinstance(v, (tuple, list))
                     for x in v if isinstance(x, (jcore.ClosedJaxpr, jcore.Jaxpr))]
            if subs:
                for sub in subs:
                    walk(sub.jaxpr if isinstance(sub, jcore.ClosedJaxpr) else sub, names)
            else:
                counts[next((s for s in STAGES if s in names), "other")] += 1
    walk(jaxpr.jaxpr, [])
    return counts


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--split", default="hm3d-like")
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--resolution", default="160x120")
    p.add_argument("--no-compile", action="store_true", help="count only (no XLA compile)")
    p.add_argument("--sparse", default="", metavar="LEVELS:RATIO",
                   help="the loop's sparse block sizes (LoopConfig.sparse_levels, sparse_ratio) "
                        "instead of the run's: what one level less or more costs")
    p.add_argument("--group", type=int, default=None, metavar="ROWS",
                   help="run the finished-episode skipping in groups of ROWS "
                        "(LoopConfig.sparse_group; 0: the block sizes) instead of the run's")
    a = p.parse_args(argv)
    # the load is timed as a warm run does it: from a persistent cache entry, here a fresh one
    cache = tempfile.mkdtemp(prefix="bench-program-")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    w, h = (int(v) for v in a.resolution.split("x"))
    cfg = runner.RunConfig(split=a.split, episodes=a.batch, batch=a.batch, width=w, height=h,
                           vlm=("semantic",), progress=False)
    inp = runner.standin_inputs(cfg)
    lcfg = cfg.loop_config(inp.truth.goal_field.shape[-2:])
    if a.sparse:
        levels, ratio = (int(v) for v in a.sparse.split(":"))
        lcfg = dataclasses.replace(lcfg, sparse_levels=levels, sparse_ratio=ratio)
    if a.group is not None:
        lcfg = dataclasses.replace(lcfg, sparse_group=a.group)
    b = Batches(inp.truth, inp.start, inp.keys, inp.manager, lcfg, a.batch,
                runner.network_weights(cfg))
    args = b.inputs_of(np.arange(1))
    counts = stage_counts(jax.make_jaxpr(b._chunk)(*args))
    print(f"{a.split}, batch {a.batch}, {a.resolution}, sparse levels {lcfg.sparse_levels} "
          f"ratio {lcfg.sparse_ratio} group {lcfg.sparse_group}, on "
          f"{jax.devices()[0].device_kind}")
    print(f"jaxpr equations {sum(counts.values())}: "
          + ", ".join(f"{k} {v}" for k, v in counts.most_common()))
    t = time.perf_counter()
    lowered = b._chunk.lower(*args)
    text = lowered.as_text()
    print(f"lowering {time.perf_counter() - t:.1f} s: StableHLO ops {text.count(' = ')}, "
          f"while loops {text.count('stablehlo.while')}")
    if a.no_compile:
        return
    before = set(os.listdir(cache))
    t = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    fusions = len(re.findall(r"^\s*\S+ = \S+ fusion\(", compiled.as_text(), re.M))
    entry = max((os.path.join(cache, f) for f in set(os.listdir(cache)) - before),
                key=os.path.getsize)
    jax.clear_caches()  # the next compile of the same program reads the entry
    t = time.perf_counter()
    b._chunk.lower(*args).compile()
    load_s = time.perf_counter() - t
    print(f"XLA compile {compile_s:.1f} s: {fusions} fusions; cache entry "
          f"{os.path.getsize(entry) / 1e6:.2f} MB, read back (lowering included) in {load_s:.2f} s")


if __name__ == "__main__":
    main()
