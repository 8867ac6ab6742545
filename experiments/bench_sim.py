"""`ofjax bench sim`: env-steps/s of physics + RGB-D-instance rendering, fast path vs mjx.ray.

For each batch size B: B procedural houses (distinct seeds) in one batched MJX model, one jitted
vmapped call per measurement. "step" = ``sims.world.step_pose`` (MJX collision checks) followed by
a render of the new pose; "render" = the renderer alone. The fast path is ``sims.render.render``,
the reference ``sims.render.render_mjx_reference`` (one vmapped ``mjx.ray`` per pixel). Both are
timed in the same run, so the speed-up ratio compares like with like on one device.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from sims.generator import generate_house
from sims.house import HouseSpec, stack_houses
from sims.render import DEFAULT_CHUNK, Camera, render, render_mjx_reference
from sims.world import World, step_pose


MEMORY_BUDGET = 80e9  # bytes: an H100's memory, for the largest-batch estimate


def _median_seconds(fn, args, repeats: int) -> float:
    """Median wall time of ``fn(*args)`` after one warm-up (compile) call, s."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _start_poses(houses, seed: int) -> np.ndarray:
    """(B, 3) poses at the centre of each house's first room, random yaw."""
    rect = houses.room_rect[:, 0]
    yaw = np.random.default_rng(seed).uniform(-np.pi, np.pi, len(rect))
    return np.stack([(rect[:, 0] + rect[:, 2]) / 2, (rect[:, 1] + rect[:, 3]) / 2, yaw],
                    axis=1).astype(np.float32)


def _fast_frame(model, house, pose, cam, chunk):
    del model  # same signature as the reference: the fast path reads the House arrays only
    return render(house, pose, cam, chunk)


def _reference_frame(model, house, pose, cam, chunk):
    del chunk
    data = mjx.kinematics(model, mjx.make_data(model).replace(qpos=pose))
    return render_mjx_reference(model, data, pose, cam, house.box_inst)


def _programs(frame_fn, in_axes, cam: Camera, chunk: int):
    """(step, render) jitted batched programs for one renderer."""
    def step_and_render(model, house, pose, action):
        new_pose, _ = step_pose(model, pose, action)
        return new_pose, frame_fn(model, house, new_pose, cam, chunk)

    def render_only(model, house, pose):
        return frame_fn(model, house, pose, cam, chunk)

    return (jax.jit(jax.vmap(step_and_render, in_axes=(in_axes, 0, 0, 0))),
            jax.jit(jax.vmap(render_only, in_axes=(in_axes, 0, 0))))


def bench_sim(batch_sizes=(4,), width: int = 64, height: int = 48, repeats: int = 5,
              with_reference: bool = True, chunk: int = DEFAULT_CHUNK,
              spec: HouseSpec = HouseSpec()) -> list[dict]:
    """One row per batch size: steps/s (step + render) and rays/s (render alone) of each path.

    Keys: device, batch, width, height, boxes, fast_steps_per_s, fast_rays_per_s,
    fast_bytes_per_env (XLA's memory plan of the compiled step program: arguments + outputs +
    temporaries, over the batch), fast_max_batch (how many envs that plan fits in
    ``MEMORY_BUDGET`` bytes, extrapolated linearly: an estimate, not a tried batch) and, with
    the reference, the same for ``ref_`` plus speedup_steps, speedup_rays.
    """
    cam = Camera(width=width, height=height)
    world = World(spec)
    paths = {"fast": _fast_frame} | ({"ref": _reference_frame} if with_reference else {})
    rows = []
    for b in batch_sizes:
        houses = stack_houses([generate_house(seed, spec) for seed in range(b)])
        model, in_axes = world.batched_model(houses)
        house = jax.tree_util.tree_map(jnp.asarray, houses)
        pose = jnp.asarray(_start_poses(houses, seed=b))
        action = jnp.asarray(np.random.default_rng(b).integers(1, 4, b), jnp.int32)
        row = dict(device=jax.devices()[0].device_kind, batch=b, width=width, height=height,
                   boxes=spec.max_boxes)
        for name, frame_fn in paths.items():
            step, render_only = _programs(frame_fn, in_axes, cam, chunk)
            step = step.lower(model, house, pose, action).compile()
            row[f"{name}_steps_per_s"] = b / _median_seconds(step, (model, house, pose, action),
                                                             repeats)
            row[f"{name}_rays_per_s"] = b * width * height / _median_seconds(
                render_only, (model, house, pose), repeats)
            plan = step.memory_analysis()
            if plan is not None:
                per_env = (plan.argument_size_in_bytes + plan.output_size_in_bytes
                           + plan.temp_size_in_bytes) / b
                row[f"{name}_bytes_per_env"] = per_env
                row[f"{name}_max_batch"] = int(MEMORY_BUDGET // per_env)
        if with_reference:
            row["speedup_steps"] = row["fast_steps_per_s"] / row["ref_steps_per_s"]
            row["speedup_rays"] = row["fast_rays_per_s"] / row["ref_rays_per_s"]
        rows.append(row)
    return rows


def format_table(rows: list[dict]) -> str:
    """Fixed-width text table of ``bench_sim`` rows."""
    cols = [("batch", "{:d}"), ("fast_steps_per_s", "{:.4g}"), ("fast_rays_per_s", "{:.4g}"),
            ("ref_steps_per_s", "{:.4g}"), ("ref_rays_per_s", "{:.4g}"),
            ("speedup_steps", "{:.1f}x"), ("speedup_rays", "{:.1f}x"),
            ("fast_bytes_per_env", "{:.3g}"), ("fast_max_batch", "{:d}")]
    cols = [(k, f) for k, f in cols if k in rows[0]]
    head = (f"device: {rows[0]['device']}  image {rows[0]['width']}x{rows[0]['height']}  "
            f"{rows[0]['boxes']} box slots  (steps = step_pose + render RGB/depth/inst)")
    lines = [head, "  ".join(f"{k:>16}" for k, _ in cols)]
    lines += ["  ".join(f"{f.format(r[k]):>16}" for k, f in cols) for r in rows]
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="ofjax bench sim", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[4])
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--height", type=int, default=48)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="columns per map step")
    parser.add_argument("--no-reference", action="store_true", help="skip the mjx.ray path")
    args = parser.parse_args(argv)
    rows = bench_sim(tuple(args.batch), args.width, args.height, args.repeats,
                     with_reference=not args.no_reference, chunk=args.chunk)
    print(format_table(rows))
    return rows


if __name__ == "__main__":
    main()
