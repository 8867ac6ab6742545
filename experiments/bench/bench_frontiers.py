"""`python -m experiments.bench.bench_frontiers`: frontier detection throughput, geometric vs learned.

For each batch size B: B keyframes rendered at the episodes' start poses (real houses of the
split, ``runner.select_episodes`` as ``ofjax run`` builds them, at the sensor resolution), then
timed as one jitted batched call each:

  geometric   ofjax.frontiers.detect, vmapped over the frames
  network     FrontierNet alone (crop + resize to S x S, the U-Net), at most
              ``--network-frames`` frames at once (``frontiernet.predict_bounded``)
  learned     ofjax.learned_frontiers.detect: the network (so bounded), decoding and
              post-processing

for each ``--encoders`` and ``--dtypes`` entry (random weights: the arithmetic does not depend
on them, and the post-processing works on fixed-shape arrays). Each figure is the median of
``--repeats`` timed calls (``jax.block_until_ready``) after compilation and one warm-up call, as
frames/s, beside the compiled program's temporary memory (``memory_analysis``). Rows print as
they are measured, so a size that runs out of memory keeps the ones before it.

Usage: ``python -m experiments.bench.bench_frontiers --batch-sizes 256,1024 --resolution 160x120``.
"""
from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp

from experiments.bench.bench_sim import median_seconds
from experiments.eval.runner import RunConfig, select_episodes
from sims.objectnav_episodes import episode_inputs
from ofjax import frontiernet as fnet
from ofjax import frontiers as geo
from ofjax import learned_frontiers
from sims import episodes as ep_lib
from sims.render import Camera, camera_pose, intrinsics, render


def keyframes(batch: int, cam: Camera, seed: int = 0):
    """(rgb (B, H, W, 3) uint8, depth (B, H, W) m, T_wc (B, 4, 4), K (3, 3)) at B start poses."""
    cfg = RunConfig(episodes=batch, seed=seed)
    chunks, rows, _ = select_episodes(cfg, ep_lib.EpisodeConfig())
    truth, start, _ = episode_inputs(chunks, rows)
    frame = jax.jit(jax.vmap(lambda h, p: render(h, p, cam)))(truth.house, jnp.asarray(start))
    T_wc = jax.vmap(lambda p: camera_pose(p, cam))(jnp.asarray(start))
    return frame.rgb, frame.depth, T_wc, jnp.asarray(intrinsics(cam))


def _timed(fn, args, repeats: int) -> tuple[float, float, float]:
    """(compile + first call s, median s of ``repeats`` later calls, temporary memory MiB of
    the compiled program, NaN where the backend does not tell) of the jitted ``fn``."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    memory = compiled.memory_analysis()
    temp = memory.temp_size_in_bytes / 2**20 if memory is not None else float("nan")
    return first, median_seconds(compiled, args, repeats), temp


def bench(batch_sizes, cam: Camera, encoders, input_size: int, repeats: int,
          network_frames: int, dtypes=("float32",), on_row=None) -> list[dict]:
    """One row per (batch, path): {"batch", "path", "frames_per_s", "ms", "compile_s",
    "temp_mib"};
    ``on_row(row)`` as each is measured (a later size that fails keeps the earlier ones)."""
    rows = []
    geometric = jax.jit(jax.vmap(lambda r, d, t, k: geo.detect(r, d, t, k),
                                 in_axes=(0, 0, 0, None)))
    nets = {e: fnet.FrontierNetConfig(encoder=e, input_size=input_size) for e in encoders}
    variables = {e: fnet.init_variables(jax.random.key(0), c) for e, c in nets.items()}
    for b in batch_sizes:
        rgb, depth, T_wc, K = keyframes(b, cam)
        paths = [("geometric", geometric, (rgb, depth, T_wc, K))]
        for (e, c), dt in itertools.product(nets.items(), dtypes):
            post = learned_frontiers.LearnedFrontierConfig(network_frames=network_frames,
                                                           network_dtype=dt)

            def network(v, r, d, c=c, post=post):
                return fnet.predict_bounded(v, fnet.network_input(*fnet.crop_frames(r, d, c)),
                                            c, post.network_frames, post.network_dtype)

            def learned(v, r, d, t, k, c=c, post=post):
                return learned_frontiers.detect(v, r, d, t, k, c, post)

            paths += [(f"network {e} {dt}", jax.jit(network), (variables[e], rgb, depth)),
                      (f"learned {e} {dt}", jax.jit(learned),
                       (variables[e], rgb, depth, T_wc, K))]
        for name, fn, args in paths:
            first, s, temp = _timed(fn, args, repeats)
            rows.append({"batch": b, "path": name, "frames_per_s": b / s, "ms": 1e3 * s,
                         "compile_s": first, "temp_mib": temp})
            if on_row is not None:
                on_row(rows[-1])
    return rows


HEADER = ("| batch | path | frames/s | ms per batch | compile + first call (s) | "
          "temp memory (MiB) |\n|---|---|---|---|---|---|")


def table_row(r: dict) -> str:
    return (f"| {r['batch']:,} | {r['path']} | {r['frames_per_s']:,.0f} | {r['ms']:.2f} | "
            f"{r['compile_s']:.1f} | {r['temp_mib']:,.0f} |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="256,1024")
    p.add_argument("--resolution", default="160x120", help="WxH of the sensor")
    p.add_argument("--encoders", default="resnet34,resnet18")
    p.add_argument("--input-size", type=int, default=fnet.FrontierNetConfig().input_size)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--network-frames", type=int,
                   default=learned_frontiers.LearnedFrontierConfig().network_frames,
                   help="most frames through FrontierNet at once (bounds its memory)")
    p.add_argument("--dtypes", default="float32,bfloat16",
                   help=f"FrontierNet computation dtypes, of {', '.join(fnet.DTYPES)}")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.resolution.lower().split("x"))
    print(f"device: {jax.devices()[0].device_kind}, {args.resolution}, network input "
          f"{args.input_size}, at most {args.network_frames} frames per network call")
    print(HEADER, flush=True)
    bench([int(b) for b in args.batch_sizes.split(",")], Camera(width=width, height=height),
          args.encoders.split(","), args.input_size, args.repeats, args.network_frames,
          args.dtypes.split(","), on_row=lambda r: print(table_row(r), flush=True))


if __name__ == "__main__":
    main()
