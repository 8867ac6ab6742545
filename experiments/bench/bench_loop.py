"""Per-component cost of one step of the compiled episode loop (experiments/eval/loop.py).

For each batch size B, B real episodes (``runner.select_episodes`` / ``episode_inputs``, as
``runner.run`` builds them) are reset and advanced by ``warm_chunks`` real chunks of the loop, so
the agent's maps, frontier slots and controller caches are populated. From that state one step's
intermediate values (frame, frontiers, VLM answers, agent / controller states, action) are
computed once, and then every component of ``loop.step`` is timed in isolation as its own
``jit(vmap(...))`` program on those realistic inputs:

  render            sims.render.render                                   every step
  perceive          ofjax.agent.perceive (frontier detection)            keyframes only
  vlm_probs         SimVLM.frontier_probs                                every step
  presence_seg      SimVLM.presence + SimSegmenter                       every step
  update            ofjax.agent.update (centroids + manager)             every step
  update_map        policies.mapping_planner.update_map                  every step
  act               policies.mapping_planner.act (warm cache)            every step
  step_pose         sims.world.step_pose (closed-form collisions)        every step
  step              experiments.eval.loop.step (keyframes decided in the trace)
  chunk             experiments.eval.loop.run_chunk                           -> agent-steps/s

Detection runs on keyframes only because the loop's ``sparse_batch.cond`` skips it on the other
episodes (a batch of at least ``LoopConfig.sparse_min_batch``); here it is timed on every
episode of the batch, and weighted by 1/K.

and two diagnostics that are not part of the step budget: ``act_cold`` (act with its cache
invalidated, i.e. a new goal: the worst case) and ``relax_sweep`` (one Jacobi sweep of the
planner's distance field, so sweeps x this = the relaxation share of ``act``).

Every program is compiled first (compile seconds are reported), warmed up once, then the median
of ``repeats`` timed calls (``jax.block_until_ready``) is reported as ms per batched call ("ms
per batch-step"). ``amort_ms`` weights each component by how often it runs per step (1 or 1/K
for keyframe-only parts, K = keyframe interval), and ``pct`` is amort_ms as a share of the
measured full step (chunk time / chunk steps). The components are separate programs, so their
sum is not exactly the fused step: the difference is XLA fusion across components and per-call
launch overhead.

Usage: ``python -m experiments.bench.bench_loop --batch 16 64 --width 160 --height 120 --repeats 5``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.eval import loop
from experiments.eval.batches import take_rows
from experiments.eval.runner import RunConfig, select_episodes
from sims.objectnav_episodes import episode_inputs
from ofjax import agent as ofa
from ofjax.manager import default_params
from policies import mapping_planner as planner
from sims import episodes as ep_lib
from sims import world as sim_world
from sims.render import camera_pose, intrinsics, render
from sims.world import World

# name -> (description, runs on keyframes, runs on the other steps)
COMPONENTS = {
    "render": ("sims.render.render", True, True),
    "perceive": ("ofjax.agent.perceive (frontiers)", True, False),
    "vlm_probs": ("SimVLM.frontier_probs", True, True),
    "presence_seg": ("SimVLM.presence + SimSegmenter", True, True),
    "update": ("ofjax.agent.update (traced keyframe)", True, True),
    "update_map": ("mapping_planner.update_map", True, True),
    "act": ("mapping_planner.act (warm cache)", True, True),
    "step_pose": ("sims.world.step_pose", True, True),
    "act_cold": ("  diag: act, cache invalidated", False, False),
    "relax_sweep": ("  diag: one planner relax sweep", False, False),
    "step": ("loop.step (traced keyframe)", True, True),
    "chunk": ("loop.run_chunk (per step)", False, False),
}
STEP_PARTS = ("render", "perceive", "vlm_probs", "presence_seg", "update", "update_map", "act",
              "step_pose")


def _time(fn, args, repeats: int) -> tuple[float, float, object]:
    """(compile s, median wall s of ``repeats`` calls after one warm-up, last output)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times)), out


def _prepare(truth, s: loop.EpisodeState, params, cfg: loop.LoopConfig) -> dict:
    """One keyframe step's intermediate values for one episode, as ``loop.step`` computes them."""
    cam = cfg.camera
    K = jnp.asarray(intrinsics(cam))
    T_wc = camera_pose(s.pose, cam)
    frame = render(truth.house, s.pose, cam)
    _, k_vlm, k_seg, k_pres = jax.random.split(s.key, 4)
    fr = ofa.perceive(frame.rgb, frame.depth, T_wc, K, s.agent, cfg.agent, params)
    probs = cfg.vlm.frontier_probs(k_vlm, truth, s.pose[:2], fr.pos, fr.valid, frame.inst)
    labels = cfg.segmenter(k_seg, truth, frame.inst)
    presence = cfg.vlm.presence(k_pres, truth, frame.inst, frame.depth)
    keyframe = ofa.wants_keyframe(s.agent, T_wc, s.t, params)
    agent_state, _ = ofa.update(s.agent, T_wc, K, frame.depth, fr, probs, keyframe, labels,
                                presence, s.arrived, s.unreachable, cfg.agent, params)
    ctrl = planner.update_map(s.ctrl, frame.depth, T_wc, K, s.pose, cfg.planner)
    goal_xy, goal_yaw, use_yaw = ofa.goal(agent_state, T_wc)
    _, action, info = planner.act(ctrl, s.pose, goal_xy, goal_yaw, use_yaw, cfg.planner)
    return dict(T_wc=T_wc, frame=frame, k_vlm=k_vlm, k_seg=k_seg, k_pres=k_pres, fr=fr,
                probs=probs, labels=labels, presence=presence, keyframe=keyframe, ctrl=ctrl,
                goal_xy=goal_xy, goal_yaw=goal_yaw, use_yaw=use_yaw, action=action,
                iters=info["iters"], n_frontiers=agent_state.manager.valid.sum())


def _programs(cfg: loop.LoopConfig, model_axes):
    """name -> (single-episode fn over (model, truth, state, params, prep), in_axes)."""
    K = jnp.asarray(intrinsics(cfg.camera))
    acfg, pcfg = cfg.agent, cfg.planner

    def perceive(m, tr, s, pa, p):
        return ofa.perceive(p["frame"].rgb, p["frame"].depth, p["T_wc"], K, s.agent, acfg, pa)

    def vlm_probs(m, tr, s, pa, p):
        fr = p["fr"]
        return cfg.vlm.frontier_probs(p["k_vlm"], tr, s.pose[:2], fr.pos, fr.valid,
                                      p["frame"].inst)

    def presence_seg(m, tr, s, pa, p):
        inst, depth = p["frame"].inst, p["frame"].depth
        return (cfg.segmenter(p["k_seg"], tr, inst), cfg.vlm.presence(p["k_pres"], tr, inst, depth))

    def update(m, tr, s, pa, p):
        return ofa.update(s.agent, p["T_wc"], K, p["frame"].depth, p["fr"], p["probs"],
                          p["keyframe"], p["labels"], p["presence"], s.arrived, s.unreachable,
                          acfg, pa)

    def update_map(m, tr, s, pa, p):
        return planner.update_map(s.ctrl, p["frame"].depth, p["T_wc"], K, s.pose, pcfg)

    def act(cold):
        def fn(m, tr, s, pa, p):
            ctrl = p["ctrl"]
            if cold:
                ctrl = ctrl.replace(dist_goal=jnp.full((2,), -1, jnp.int32))
            return planner.act(ctrl, s.pose, p["goal_xy"], p["goal_yaw"], p["use_yaw"], pcfg)
        return fn

    def relax_sweep(m, tr, s, pa, p):
        ctrl = p["ctrl"]
        n = pcfg.map_size
        agent_ij = jnp.clip(planner.world_to_cell(s.pose[:2], ctrl.origin, pcfg), 0, n - 1)
        blocked = planner.inflate(ctrl.obstacle, pcfg).at[agent_ij[0], agent_ij[1]].set(False)
        free = ~blocked
        return planner.relax(ctrl.dist, free, planner.diagonal_ok(free), pcfg)


    fns = {
        "render": lambda m, tr, s, pa, p: render(tr.house, s.pose, cfg.camera),
        "perceive": perceive, "vlm_probs": vlm_probs, "presence_seg": presence_seg,
        "update": update, "update_map": update_map,
        "act": act(False), "act_cold": act(True), "relax_sweep": relax_sweep,
        "step_pose": lambda m, tr, s, pa, p: sim_world.step_pose(m, s.pose, p["action"]),
        "step": lambda m, tr, s, pa, p: loop.step(m, tr, s, loop.LoopParams(pa), cfg),
        "chunk": lambda m, tr, s, pa, p: loop.run_chunk(m, tr, s, loop.LoopParams(pa), cfg),
    }
    axes = (model_axes, 0, 0, None, 0)
    return {k: jax.jit(jax.vmap(f, in_axes=axes)) for k, f in fns.items() if k in COMPONENTS}


def _episodes(run_cfg: RunConfig):
    chunks, rows, _ = select_episodes(run_cfg, ep_lib.EpisodeConfig(context=run_cfg.goal_context))
    truth, start, _ = episode_inputs(chunks, rows)
    keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(
        jax.random.PRNGKey(run_cfg.seed), i))(jnp.arange(len(rows))))
    return truth, start, keys


def bench_loop(batch_sizes=(4,), width: int = 160, height: int = 120, repeats: int = 5,
               warm_chunks: int = 2, chunk_keyframes: int | None = None, vlm: str = "oracle",
               seed: int = 0, components=None, verbose: bool = False) -> list[dict]:
    """Times each component of one loop step; one row per (batch size, component).

    Args:
      batch_sizes: episodes per batched call (B).
      width, height: camera resolution.
      repeats: timed calls per program (the median is reported).
      warm_chunks: real loop chunks run before measuring (populated maps and frontier sets).
      chunk_keyframes: keyframe intervals per chunk (default: LoopConfig's chunk_steps, 50).
      vlm: simulated VLM kind (``oracle``, ``semantic``, ``constant``).
      components: names of ``COMPONENTS`` to time (default all); "chunk" is always timed when
        a percentage is wanted and is cheap to keep.
    Returns:
      list of dicts with keys device, batch, width, height, component, what, ms (median ms per
      batched call), compile_s, weight (calls per step), amort_ms (ms * weight), pct (amort_ms
      as % of the chunk's ms per step, None without a chunk row), and per-batch extras on every
      row: warm_steps (mean steps taken before measuring), act_iters_mean / act_iters_max
      (relaxation sweeps of the measured act), frontiers_mean (manager frontier slots in use);
      the chunk row also has agent_steps_per_s.
    """
    names = list(COMPONENTS) if components is None else list(components)
    unknown = [n for n in names if n not in COMPONENTS]
    if unknown:
        raise ValueError(f"unknown components {unknown}; choose from {list(COMPONENTS)}")
    run_cfg = RunConfig(episodes=max(batch_sizes), width=width, height=height, vlm=vlm,
                        seed=seed, progress=False)
    t0 = time.perf_counter()
    truth_all, start_all, keys_all = _episodes(run_cfg)
    if verbose:
        print(f"episodes: {time.perf_counter() - t0:.1f} s", flush=True)
    lcfg = run_cfg.loop_config(truth_all.goal_field.shape[-2:])
    interval = int(default_params().keyframe_interval)
    if chunk_keyframes is not None:
        lcfg = dataclasses.replace(lcfg, chunk_steps=chunk_keyframes * interval)
    device = jax.devices()[0].device_kind
    params = default_params()
    world = World.for_houses(truth_all.house)
    rows = []
    for b in batch_sizes:
        truth = take_rows(truth_all, slice(0, b), b)
        t0 = time.perf_counter()
        model, axes = world.batched_model(truth.house)
        reset_fn, chunk_fn = loop.batched(axes, lcfg)
        s = reset_fn(truth, jnp.asarray(start_all[:b]), jnp.asarray(keys_all[:b]))
        for _ in range(warm_chunks):
            s, _ = chunk_fn(model, truth, s, loop.LoopParams(params))
        s = jax.block_until_ready(s)
        if verbose:
            print(f"B={b}: reset + {warm_chunks} warm chunks (incl. compile): "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
        prep = jax.jit(jax.vmap(lambda tr, st, pa: _prepare(tr, st, pa, lcfg),
                                in_axes=(0, 0, None)))(truth, s, params)
        extras = dict(warm_steps=float(np.mean(np.asarray(s.t))),
                      act_iters_mean=float(np.mean(np.asarray(prep["iters"]))),
                      act_iters_max=int(np.max(np.asarray(prep["iters"]))),
                      frontiers_mean=float(np.mean(np.asarray(prep["n_frontiers"]))))
        progs = _programs(lcfg, axes)
        args = (model, truth, s, params, prep)
        batch_rows = []
        for name in names:
            compile_s, sec, out = _time(progs[name], args, repeats)
            what, on_key, on_other = COMPONENTS[name]
            weight = (on_key + on_other * (interval - 1)) / interval
            ms = 1e3 * sec
            row = dict(device=device, batch=b, width=width, height=height, component=name,
                       what=what, ms=ms, compile_s=compile_s, weight=weight,
                       amort_ms=ms * weight, pct=None, **extras)
            if name == "chunk":
                row["ms"] = ms / lcfg.chunk_steps
                row["amort_ms"] = row["ms"]
                row["weight"] = 1.0
                row["agent_steps_per_s"] = b * lcfg.chunk_steps / sec
            if name == "act_cold":
                row["act_cold_iters_max"] = int(np.max(np.asarray(out[2]["iters"])))
            if verbose:
                print(f"  B={b} {name}: {row['ms']:.2f} ms (compile {compile_s:.1f} s)",
                      flush=True)
            batch_rows.append(row)
        by = {r["component"]: r for r in batch_rows}
        ref = by["chunk"]["ms"] if "chunk" in by else None
        if ref is None and "step" in by:
            ref = by["step"]["amort_ms"]
        for r in batch_rows:
            if ref and r["weight"] > 0:
                r["pct"] = 100.0 * r["amort_ms"] / ref
        if all(n in by for n in STEP_PARTS):
            parts = sum(by[n]["amort_ms"] for n in STEP_PARTS)
            batch_rows.append(dict(
                device=device, batch=b, width=width, height=height, component="sum_parts",
                what="sum of the isolated parts", ms=parts, compile_s=0.0, weight=1.0,
                amort_ms=parts, pct=100.0 * parts / ref if ref else None, **extras))
        rows += batch_rows
    return rows


def format_table(rows: list[dict]) -> str:
    """Fixed-width text tables of ``bench_loop`` rows, one per (batch, resolution)."""
    out = []
    groups = {}
    for r in rows:
        groups.setdefault((r["batch"], r["width"], r["height"]), []).append(r)
    for (b, w, h), rs in groups.items():
        r0 = rs[0]
        out.append(f"device: {r0['device']}  batch {b}  image {w}x{h}  "
                   f"(warm: {r0['warm_steps']:.0f} "
                   f"steps/episode, {r0['frontiers_mean']:.1f} frontier slots, act sweeps "
                   f"mean {r0['act_iters_mean']:.1f} max {r0['act_iters_max']})")
        out.append(f"{'component':<14}{'what':<36}{'ms/call':>9}{'x/step':>8}{'ms/step':>9}"
                   f"{'% step':>8}{'compile s':>10}")
        for r in rs:
            pct = "" if r["pct"] is None else f"{r['pct']:.1f}"
            extra = ""
            if "agent_steps_per_s" in r:
                extra = f"  -> {r['agent_steps_per_s']:.1f} agent-steps/s"
            if "act_cold_iters_max" in r:
                extra = f"  ({r['act_cold_iters_max']} sweeps)"
            out.append(f"{r['component']:<14}{r['what']:<36}{r['ms']:>9.2f}{r['weight']:>8.3f}"
                       f"{r['amort_ms']:>9.2f}{pct:>8}{r['compile_s']:>10.1f}{extra}")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.bench_loop",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[4])
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warm-chunks", type=int, default=2)
    parser.add_argument("--chunk-keyframes", type=int, default=None)
    parser.add_argument("--vlm", default="oracle")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--components", nargs="+", default=None, choices=list(COMPONENTS))
    parser.add_argument("--json", default=None, help="write the rows to this JSON file")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    rows = bench_loop(tuple(args.batch), args.width, args.height, args.repeats,
                      args.warm_chunks, args.chunk_keyframes, args.vlm, args.seed,
                      args.components, args.verbose)
    print(format_table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
