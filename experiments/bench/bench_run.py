"""`python -m experiments.bench.bench_run`: end-to-end throughput of the whole method.

Agent-steps/s of complete episodes (render, detect, simulated VLM and segmenter, frontier
manager, controller, physics, metrics: ``experiments.eval.loop`` as ``ofjax run`` compiles it) over
batch sizes, for these setups:

  geometric+map       the geometric frontier detector and the map-based controller
  learned+pointnav    FrontierNet and the PointNav policy network (weights from
                      --frontier-weights / --weights, else random ones of the default
                      architectures), at --learned-resolution: the policy reads 224 x 224
                      depth, more than 160 x 120 has. A step's arithmetic does not depend
                      on the weights, but the run's does: detection runs on the keyframes
                      only, and the weights steer the episodes (random ones take ~50 steps
                      and many rotation keyframes; scripts/gpu_at_scale.sh PARTS=learned_trained
                      times trained ones)
  learned-bf16+pointnav  the same with FrontierNet computing in bfloat16
                      (``run.network_dtype``)

Each batch is B episodes of the split under the simulated semantic VLM, run from reset until
every episode is done or ``--max-steps``, as ``ofjax run``'s batch loop runs them
(``experiments.eval.batches``: chunks of steps, poses back to the host after each, sharded over the
local devices). The program is compiled once per (setup, B), run once to warm up, then timed
``--repeats`` times (``jax.block_until_ready``); the figure is the median. agent-steps counts
the steps episodes actually took (a finished episode stops counting).

With ``--stream-episodes N`` each (setup, B) instead runs N episodes through B slots two
ways, alternately, with the same compiled program: streamed (``batches.sim_stream``: a slot
takes the next episode when its own ends, ``ofjax run``'s default) and batch after batch
(``run.refill=false``: each batch until its longest episode ends); the row gives both rates
and their ratio (``--streamed-only``: the streamed way alone). ``--chunk-steps`` sets the steps
per compiled chunk, which is also how long a streamed slot whose episode ended waits for the
next one.

Usage: ``python -m experiments.bench.bench_run --batch-sizes 256,1024,4096 --setups all``.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

from experiments.eval import loop, runner
from experiments.eval.batches import Batches, sim_batch, sim_stream
from ofjax import frontiernet as fnet
from ofjax import frontiernet_convert
from policies import pointnav, pointnav_convert

SETUPS = {
    "geometric+map": dict(),
    "learned+pointnav": dict(frontiers="learned", controller="pointnav"),
    "learned-bf16+pointnav": dict(frontiers="learned", controller="pointnav",
                                  network_dtype="bfloat16"),
}


def _learned(setup: str) -> bool:
    return SETUPS[setup].get("frontiers") == "learned"


def random_weights(root: str) -> tuple[str, str]:
    """(pointnav folder, FrontierNet folder) of randomly initialised default networks."""
    pn, fr = os.path.join(root, "pointnav"), os.path.join(root, "frontiernet")
    pcfg = pointnav.PointNavConfig()
    pointnav_convert.save_params(pointnav.init_params(jax.random.key(0), pcfg), pcfg, pn)
    fcfg = fnet.FrontierNetConfig()
    frontiernet_convert.save_params(fnet.init_variables(jax.random.key(0), fcfg), fcfg, fr)
    return pn, fr


def dense(lcfg: loop.LoopConfig) -> loop.LoopConfig:
    """The loop without its sparse steps (every episode computes every step): the reference."""
    never = sys.maxsize
    return dataclasses.replace(lcfg, sparse_min_batch=never, planner=dataclasses.replace(
        lcfg.planner, sparse_min_batch=never))


def first_batch(cfg: runner.RunConfig, reference: bool = False):
    """``cfg``'s first batch of ``cfg.batch`` episodes as ``ofjax run`` builds and compiles it:
    (program, (model, truth, state, params), loop config, prepare s, compile s).
    ``reference``: the dense loop (``dense``)."""
    t0 = time.perf_counter()
    inp = runner.prepare(cfg)
    prepare_s = time.perf_counter() - t0
    lcfg = cfg.loop_config(inp.truth.goal_field.shape[-2:])
    if reference:
        lcfg = dense(lcfg)
    batches = Batches(inp.truth, inp.start, inp.keys, inp.manager, lcfg, cfg.batch,
                      runner.network_weights(cfg))
    _, model, tr, s0, params = batches.inputs(0)
    t0 = time.perf_counter()
    program, _ = batches.compile(model, tr, s0, params)
    return program, (model, tr, s0, params), lcfg, prepare_s, time.perf_counter() - t0


def bench_batch(cfg: runner.RunConfig, repeats: int, reference: bool = False) -> dict:
    """Times full batches of ``cfg.batch`` episodes; returns one table row. ``reference``:
    the dense loop (``dense``)."""
    program, (model, tr, s0, params), lcfg, _, compile_s = first_batch(cfg, reference)

    def episodes():
        s, _ = sim_batch(program, model, tr, s0, params, lcfg)
        return jax.block_until_ready(s)

    s = episodes()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        s = episodes()
        times.append(time.perf_counter() - t0)
    steps = int(np.minimum(np.asarray(s.t), cfg.max_steps).sum())
    sec = statistics.median(times)
    return dict(episodes=cfg.episodes, agent_steps=steps, seconds=sec,
                agent_steps_per_s=steps / sec, compile_s=compile_s,
                steps_per_episode=steps / cfg.episodes)


def bench_stream(cfg: runner.RunConfig, repeats: int, batches: bool = True) -> dict:
    """Times ``cfg.episodes`` episodes through ``cfg.batch`` slots streamed and (``batches``)
    batch after batch, alternately (medians of ``repeats`` each, after one warm-up chunk); one
    table row. Each way's time includes making its batches' inputs (resets, transfers).
    ``full_*``: the streamed run up to the first chunk end that leaves a slot empty (every slot
    held an episode until then; the drain follows), from its start: seconds, agent-steps (the
    same in every run) and their rate. ``host_s``: seconds from a chunk's results reaching the
    host to the next chunk's launch, summed over the ``chunks`` chunks (``sim_stream``).
    ``admit_s``: one admission block of ``admit_rows`` episodes gathered on the host, moved
    and reset into the batch, to its end on the device (median of 3 after one)."""
    inp = runner.prepare(cfg)
    lcfg = cfg.loop_config(inp.truth.goal_field.shape[-2:])
    b = Batches(inp.truth, inp.start, inp.keys, inp.manager, lcfg, cfg.batch,
                runner.network_weights(cfg))
    n = cfg.episodes
    first = b.inputs_of(np.arange(min(n, b.slots)))
    t0 = time.perf_counter()
    program, _ = b.compile(*first)
    b.compile_admit(*first)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(program(*first))
    # one admission block, from the host's gather to the device's reset (no prefetch): what
    # a chunk end pays per block beyond the first
    rows = np.arange(min(b.refill_rows, n, b.slots))
    admit_s = []
    for _ in range(4):
        t0 = time.perf_counter()
        jax.block_until_ready(b.admit(*first, rows, rows))
        admit_s.append(time.perf_counter() - t0)

    full = []  # per streamed run: (seconds, agent-steps) while every slot held an episode
    host = []  # ... (seconds the device waited on the host at chunk ends, chunks)

    def streamed() -> int:
        t0, steps, started, at = time.perf_counter(), [0], [min(n, b.slots)], []

        def on_ended(eps, slots, state, poses):
            steps[0] += int(np.asarray(state.t)[slots].sum())

        def on_chunk(state, active):
            # the first chunk end whose freed slots the queue cannot all refill: the drain
            # (the batch emptying, with no episode left to admit) starts here
            free = int((~active).sum())
            if not at and free > n - started[0]:
                at.append((time.perf_counter() - t0,
                           steps[0] + int(np.asarray(state.t)[active].sum())))
            started[0] += min(free, n - started[0])
        counts = sim_stream(b, program, b.inputs_of(np.arange(min(n, b.slots))), np.arange(n),
                            on_ended, on_chunk)
        full.append(at[0])
        host.append((counts["host_s"], counts["chunks"]))
        return steps[0]

    def batch_by_batch() -> int:
        steps = 0
        for lo in range(0, n, b.size):
            hi, model, tr, s, params = b.inputs(lo)
            s, _ = sim_batch(program, model, tr, s, params, lcfg)
            steps += int(np.asarray(s.t)[: hi - lo].sum())
        return steps

    times = {streamed: [], batch_by_batch: []} if batches else {streamed: []}
    steps = {}
    for _ in range(repeats):
        for way in times:
            t0 = time.perf_counter()
            steps[way] = way()
            times[way].append(time.perf_counter() - t0)
    total = steps[streamed]
    if batches and total != steps[batch_by_batch]:
        raise AssertionError(f"the two ways took {total} and {steps[batch_by_batch]} "
                             "agent-steps: the same episodes must take the same steps")
    sec = statistics.median(times[streamed])
    row = dict(episodes=n, agent_steps=total, seconds=sec, agent_steps_per_s=total / sec,
               compile_s=compile_s, steps_per_episode=total / n, chunk_steps=cfg.chunk_steps,
               times=times[streamed], full_seconds=statistics.median(f[0] for f in full),
               full_agent_steps_per_s=statistics.median(f[1] / f[0] for f in full),
               full_agent_steps=full[0][1], chunks=host[0][1],
               host_s=statistics.median(h[0] for h in host), admit_rows=int(rows.size),
               admit_s=statistics.median(admit_s[1:]))
    if batches:
        ref = statistics.median(times[batch_by_batch])
        row.update(batches_seconds=ref, batches_agent_steps_per_s=total / ref,
                   speedup=ref / sec, batches_times=times[batch_by_batch])
    return row


def bench(batch_sizes, setups, resolutions: dict, max_steps: int, repeats: int,
          weights: str = "", frontier_weights: str = "", split: str = "hm3d-like",
          reference: bool = False, stream_episodes: int = 0,
          chunk_steps: int = runner.RunConfig.chunk_steps,
          streamed_only: bool = False) -> list[dict]:
    """One row per (setup, batch); ``resolutions``: setup -> (width, height). ``reference``:
    also the dense loop, right after each sparse row (its row's setup ends in "/dense", and
    the sparse row gets ``speedup`` = the ratio of the two agent-steps/s).
    ``stream_episodes``: rows of ``bench_stream`` with that many episodes instead (the
    streamed way alone if ``streamed_only``). ``chunk_steps``: steps per compiled chunk."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if any(map(_learned, setups)) and not (weights and frontier_weights):
            pn, fr = random_weights(tmp)
            weights, frontier_weights = weights or pn, frontier_weights or fr
        for name in setups:
            nets = (dict(weights=weights, frontier_weights=frontier_weights)
                    if _learned(name) else {})
            width, height = resolutions[name]
            for b in batch_sizes:
                cfg = runner.RunConfig(episodes=stream_episodes or b, batch=b, vlm="semantic",
                                       width=width, height=height, split=split,
                                       max_steps=max_steps, progress=False, plots=0,
                                       chunk_steps=chunk_steps, **SETUPS[name], **nets)
                timed = (bench_stream(cfg, repeats, not streamed_only) if stream_episodes
                         else bench_batch(cfg, repeats))
                row = dict(setup=name, batch=b, resolution=f"{width}x{height}", **timed)
                rows.append(row)
                if reference:
                    ref = dict(row, setup=name + "/dense", **bench_batch(cfg, repeats, True))
                    row["speedup"] = row["agent_steps_per_s"] / ref["agent_steps_per_s"]
                    rows.append(ref)
                    print(format_row(row), flush=True)
                    print(format_row(ref), flush=True)
                else:
                    print(format_row(row), flush=True)
    return rows


HEADER = (f"{'setup':24s} {'res':>7s} {'batch':>6s} {'agent-steps/s':>14s} {'s/batch':>8s} "
          f"{'steps/ep':>8s} {'compile s':>9s}")


def _full(r: dict) -> str:
    return (f"all slots full for {r['full_seconds']:.1f} s: {r['full_agent_steps_per_s']:,.0f}"
            f" agent-steps/s; host {r['host_s']:.2f} s at {r['chunks']} chunk ends; admitting"
            f" {r['admit_rows']} episodes {1e3 * r['admit_s']:.1f} ms")


def format_row(r: dict) -> str:
    if "batches_seconds" in r:
        each = "/".join(f"{a:.1f}" for a in r["times"])
        each_ref = "/".join(f"{a:.1f}" for a in r["batches_times"])
        speedup = (f"  {r['episodes']} episodes ({each} s; {_full(r)}); batch by batch "
                   f"{r['batches_seconds']:.2f} s ({each_ref} s, "
                   f"{r['batches_agent_steps_per_s']:,.0f}/s): {r['speedup']:.2f}x")
    elif "times" in r:
        each = "/".join(f"{a:.1f}" for a in r["times"])
        speedup = (f"  {r['episodes']} episodes streamed ({each} s; {_full(r)}), "
                   f"{r['chunk_steps']}-step chunks")
    elif "speedup" in r:
        speedup = f"  {r['speedup']:.2f}x vs dense"
    else:
        speedup = ""
    return (f"{r['setup']:24s} {r['resolution']:>7s} {r['batch']:6d} "
            f"{r['agent_steps_per_s']:14,.0f} "
            f"{r['seconds']:8.2f} {r['steps_per_episode']:8.1f} {r['compile_s']:9.1f}{speedup}")


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch-sizes", default="4,16")
    p.add_argument("--setups", default="all", help=f"all, or some of {', '.join(SETUPS)}")
    p.add_argument("--resolution", default="160x120", help="geometric+map's WxH")
    p.add_argument("--learned-resolution", default="320x240", help="the learned setups' WxH")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--split", default="hm3d-like")
    p.add_argument("--weights", default="", help="PointNav weights (default: random)")
    p.add_argument("--frontier-weights", default="", help="FrontierNet weights (default: random)")
    p.add_argument("--reference", action="store_true",
                   help="also time the dense loop (no sparse steps) after each row: the ratio")
    p.add_argument("--stream-episodes", type=int, default=0,
                   help="N: time N episodes through each batch size streamed vs batch by batch")
    p.add_argument("--streamed-only", action="store_true",
                   help="with --stream-episodes: the streamed way alone")
    p.add_argument("--chunk-steps", type=int, default=runner.RunConfig.chunk_steps,
                   help="steps per compiled chunk (also a freed slot's wait when streaming)")
    a = p.parse_args(argv)
    setups = list(SETUPS) if a.setups == "all" else a.setups.split(",")
    unknown = set(setups) - set(SETUPS)
    if unknown:
        p.error(f"unknown setup {sorted(unknown)[0]!r}; choose from {', '.join(SETUPS)}")
    res = {s: tuple(int(v) for v in (a.learned_resolution if _learned(s) else a.resolution)
                    .split("x")) for s in SETUPS}
    print(f"{jax.devices()[0].device_kind}, {a.split}, max {a.max_steps} steps, median of "
          f"{a.repeats}")
    print(HEADER)
    return bench([int(b) for b in a.batch_sizes.split(",")], setups, res, a.max_steps,
                 a.repeats, a.weights, a.frontier_weights, a.split, a.reference,
                 a.stream_episodes, a.chunk_steps, a.streamed_only)


if __name__ == "__main__":
    main()
