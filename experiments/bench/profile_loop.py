"""`python -m experiments.bench.profile_loop`: where the device time of the episode loop goes.

Runs the chunk program ``ofjax run`` compiles (``experiments.eval.batches``) on B real episodes, from
reset until every episode is done or ``--max-steps``: once to warm up, once untraced, chunk by
chunk (each chunk's wall time and the episodes still running at its start: how the cost of a
step falls, or does not, as episodes finish), and once with the chunks from
``--trace-from-chunk`` on under ``jax.profiler`` (0: all; a later one profiles a batch's tail,
where few episodes are left). Every device op in the trace (a GPU kernel, a
CPU thunk) is attributed to the named scopes it was traced under (``SCOPES``: the loop's
``jax.named_scope`` labels, e.g. ``act/controller/relax``) through the compiled HLO's op
metadata, and its time summed per scope chain. Time is exclusive: an op that contains others
(a CPU while-loop thunk) counts only what its children do not.

The table ranks scope chains by device time; ``% of ops`` is their share of all attributed op
time, ``ms / step`` divides by the loop steps traced (batch steps, not agent-steps). Ops without
one of the scopes are ``(loop)``: the scan's own bookkeeping, key splits, the finished-episode
selects. On a GPU the ops of one stream run one after another, so their sum against the wall
time tells how busy the device was; the rest is launch latency and host work. XLA executes
runs of small GPU kernels as CUDA graphs ("command buffers"), which the trace shows as one op
each with no HLO name ("(runtime)"); for a complete attribution profile with
``XLA_FLAGS=--xla_gpu_enable_command_buffer=`` (the untraced time then runs without them too).

Usage: ``python -m experiments.bench.profile_loop --batch 1024 --max-steps 500 --trace-from-chunk 4
--json out.json``.
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import re
import tempfile
import time

import jax
import numpy as np

from experiments.eval import runner
from experiments.bench.bench_run import first_batch, random_weights

# The loop's named scopes (experiments/eval/loop.py, policies/mapping_planner.py, sparse_batch), in
# no particular order: an op's label is the chain of these found in its op_name path.
SCOPES = ("observe", "render", "detect", "vlm_segmenter", "act", "agent", "controller",
          "inflate", "warm_start", "relax_window", "relax", "descend", "physics", "metrics",
          "sparse_gather", "sparse_scatter")
_WRAPPED = re.compile(r"^\w+\((.*)\)$")  # vmap(render), jit(detect), ...
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = ")
_HEADER = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+) .*\{\s*$")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_CALLS = re.compile(r"calls=%?([\w.\-]+)")


def scope_chain(op_name: str) -> str:
    """'jit(f)/vmap()/while/body/act/cond/branch_1_fun/vmap(controller)/relax/add' ->
    'act/controller/relax'; '(loop)' when no component is one of ``SCOPES``."""
    found = []
    for part in op_name.split("/"):
        while (m := _WRAPPED.match(part)) is not None:
            part = m.group(1)
        if part in SCOPES and (not found or found[-1] != part):
            found.append(part)
    return "/".join(found) or "(loop)"


def hlo_scopes(hlo_text: str) -> dict[str, str]:
    """Instruction name -> scope chain, from optimised HLO text (``Compiled.as_text()``).

    An instruction's own op_name decides; one without (XLA adds layout copies and wraps ops
    in fusions with no metadata) takes the commonest chain of the computation it calls, else
    of the computation it sits in. Names are also keyed with '.' and '-' as '_' (GPU kernels
    are named so)."""
    comp, comps, own, calls, home = None, collections.defaultdict(list), {}, {}, {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m is None:
            h = _HEADER.match(line)
            comp = h.group(1) if h else comp
            continue
        name = m.group(1)
        home[name] = comp
        op = _OP_NAME.search(line)
        if op:
            own[name] = scope_chain(op.group(1))
            comps[comp].append(own[name])
        c = _CALLS.search(line)
        if c:
            calls[name] = c.group(1)
    common = {c: collections.Counter(v).most_common(1)[0][0] for c, v in comps.items()}
    out = {}
    for name, comp in home.items():
        chain = own.get(name) or common.get(calls.get(name)) or common.get(comp, "(loop)")
        out[name] = chain
        out.setdefault(name.replace(".", "_").replace("-", "_"), chain)
    return out


def _exclusive(events):
    """[(start, duration, name)] of one trace line -> [(name, exclusive ns)]: nested events
    (those inside another's span) are subtracted from their parent."""
    out, stack = [], []  # stack of [end, name, exclusive]
    for start, dur, name in sorted(events, key=lambda e: (e[0], -e[1])):
        while stack and stack[-1][0] <= start:
            _, n, ex = stack.pop()
            out.append((n, ex))
        if stack:
            stack[-1][2] -= dur
        stack.append([start + dur, name, dur])
    out.extend((n, ex) for _, n, ex in stack)
    return out


def op_times(trace_dir: str) -> dict[str, float]:
    """Exclusive device seconds per HLO op name over every ``*.xplane.pb`` under
    ``trace_dir``: the device planes' ops (GPU), else the host's XLA thunks (CPU)."""
    per_op = collections.defaultdict(float)
    for path in glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True):
        planes = list(jax.profiler.ProfileData.from_file(path).planes)
        device = [p for p in planes if p.name.startswith("/device:")]
        for plane in device or [p for p in planes if p.name == "/host:CPU"]:
            for line in plane.lines:
                events = []
                for e in line.events:
                    stats = dict(e.stats)
                    if "hlo_op" in stats or device:
                        events.append((e.start_ns, e.duration_ns,
                                       str(stats.get("hlo_op", e.name))))
                # a GPU stream's ops follow one another; a CPU thunk may hold others
                for name, ns in (_exclusive(events) if not device else
                                 [(n, d) for _, d, n in events]):
                    per_op[name] += ns * 1e-9
    return dict(per_op)


def attribute(per_op: dict[str, float], scopes: dict[str, str]) -> dict[str, float]:
    """Seconds per scope chain; ops the HLO does not name (memcpy, runtime kernels) are
    '(runtime)'."""
    out = collections.defaultdict(float)
    for name, sec in per_op.items():
        out[scopes.get(name, scopes.get(name.replace(".", "_"), "(runtime)"))] += sec
    return dict(out)


def _run_chunks(program, model, tr, s, params, lcfg, max_steps: int, trace_from: int = 0,
                trace_dir: str = ""):
    """Steps one batch chunk by chunk to its end; the chunks from ``trace_from`` on run under
    the profiler when ``trace_dir`` is given. Returns (state, per-chunk rows: episodes running
    at the chunk's start, agent-steps taken in it, seconds; traced agent-steps)."""
    rows, traced = [], 0
    for c in range(lcfg.num_chunks):
        t_before = np.minimum(np.asarray(s.t), max_steps)
        active = int((~np.asarray(s.done)).sum())
        on = bool(trace_dir) and c == trace_from
        if on:
            jax.profiler.start_trace(trace_dir)
        t0 = time.perf_counter()
        s, _ = program(model, tr, s, params)
        s = jax.block_until_ready(s)
        sec = time.perf_counter() - t0
        steps = int((np.minimum(np.asarray(s.t), max_steps) - t_before).sum())
        rows.append(dict(active=active, agent_steps=steps, seconds=sec))
        traced += steps if trace_dir and c >= trace_from else 0
        if bool(np.asarray(s.done).all()):
            break
    if trace_dir and trace_from < len(rows):
        jax.profiler.stop_trace()
    return s, rows, traced


def profile(cfg: runner.RunConfig, trace_dir: str, trace_from: int = 0) -> dict:
    """Prepares and compiles ``cfg``'s first batch and runs it three times: to warm up,
    untraced (the wall times, per chunk), and with the chunks from ``trace_from`` on traced."""
    program, args, lcfg, prepare_s, compile_s = first_batch(cfg)
    scopes = hlo_scopes(program.as_text())
    run = (program, *args, lcfg, cfg.max_steps)
    _run_chunks(*run)  # warm-up
    _, chunks, _ = _run_chunks(*run)
    if trace_from >= len(chunks):
        raise ValueError(f"--trace-from-chunk {trace_from}: the batch ended after "
                         f"{len(chunks)} chunks")
    t0 = time.perf_counter()
    _, _, traced_steps = _run_chunks(*run, trace_from=trace_from, trace_dir=trace_dir)
    traced_s = time.perf_counter() - t0
    per_op = op_times(trace_dir)
    by_scope = attribute(per_op, scopes)
    return dict(device=jax.devices()[0].device_kind, batch=cfg.batch,
                resolution=f"{cfg.width}x{cfg.height}", frontiers=cfg.frontiers,
                controller=cfg.controller, chunk_steps=lcfg.chunk_steps, chunks=chunks,
                steps=len(chunks) * lcfg.chunk_steps,
                agent_steps=sum(c["agent_steps"] for c in chunks), prepare_s=prepare_s,
                compile_s=compile_s, wall_s=sum(c["seconds"] for c in chunks),
                trace_from=trace_from, traced_steps=(len(chunks) - trace_from) * lcfg.chunk_steps,
                traced_agent_steps=traced_steps, traced_s=traced_s, op_s=sum(per_op.values()),
                by_scope=dict(sorted(by_scope.items(), key=lambda kv: -kv[1])),
                top_ops={k: [sec, attribute({k: sec}, scopes).popitem()[0]] for k, sec in
                         sorted(per_op.items(), key=lambda kv: -kv[1])[:25]})


def format_report(r: dict) -> str:
    steps = max(r["traced_steps"], 1)
    lines = [f"{r['device']}, batch {r['batch']}, {r['resolution']}, {r['frontiers']} + "
             f"{r['controller']}: {r['steps']} loop steps, {r['agent_steps']:,} agent-steps",
             f"prepare {r['prepare_s']:.1f} s, compile {r['compile_s']:.1f} s, run "
             f"{r['wall_s']:.2f} s untraced ({r['agent_steps'] / r['wall_s']:,.0f} "
             f"agent-steps/s)",
             f"per chunk of {r['chunk_steps']} steps (untraced): episodes running at its start, "
             f"agent-steps, s, ms / step:"]
    for i, c in enumerate(r["chunks"]):
        lines.append(f"  {i:3d} {c['active']:7d} {c['agent_steps']:9d} {c['seconds']:8.3f} "
                     f"{1e3 * c['seconds'] / r['chunk_steps']:8.2f}")
    lines += [f"traced from chunk {r['trace_from']}: {r['traced_steps']} loop steps, "
              f"{r['traced_agent_steps']:,} agent-steps in {r['traced_s']:.2f} s; device ops "
              f"{r['op_s']:.2f} s",
              f"{'scope':44s} {'op s':>8s} {'% of ops':>8s} {'ms / step':>9s}"]
    total = max(r["op_s"], 1e-12)
    for name, sec in r["by_scope"].items():
        lines.append(f"{name:44s} {sec:8.3f} {100 * sec / total:8.1f} "
                     f"{1e3 * sec / steps:9.2f}")
    lines.append("top ops:")
    for name, (sec, chain) in list(r["top_ops"].items())[:15]:
        lines.append(f"  {name[:40]:40s} {sec:8.3f} s  {chain}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--resolution", default="160x120")
    p.add_argument("--frontiers", default="geometric", choices=("geometric", "learned"))
    p.add_argument("--controller", default="map", choices=("map", "pointnav"))
    p.add_argument("--split", default="hm3d-like")
    p.add_argument("--json", default="", help="also write the report's numbers here")
    p.add_argument("--trace-dir", default="", help="keep the raw trace here (TensorBoard / "
                   "xprof read it); default: a temporary folder")
    p.add_argument("--trace-from-chunk", type=int, default=0,
                   help="trace only the chunks from this one on (the tail of a batch)")
    a = p.parse_args(argv)
    width, height = (int(v) for v in a.resolution.split("x"))
    nets = {}
    with tempfile.TemporaryDirectory() as tmp:
        if a.frontiers == "learned" or a.controller == "pointnav":
            pn, fr = random_weights(tmp)
            nets = dict(weights=pn if a.controller == "pointnav" else "",
                        frontier_weights=fr if a.frontiers == "learned" else "")
        cfg = runner.RunConfig(episodes=a.batch, batch=a.batch, vlm="semantic", width=width,
                               height=height, split=a.split, max_steps=a.max_steps,
                               progress=False, plots=0, frontiers=a.frontiers,
                               controller=a.controller, **nets)
        r = profile(cfg, a.trace_dir or f"{tmp}/trace", a.trace_from_chunk)
    print(format_report(r), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)
    return r


if __name__ == "__main__":
    main()
