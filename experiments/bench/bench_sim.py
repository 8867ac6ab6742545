"""`ofjax bench sim`: env-steps/s of physics + RGB-D-instance rendering, fast path vs mjx.ray.

For each batch size B: B procedural houses in one batched MJX model, one jitted vmapped call per
measurement. "step" = ``sims.world.step_pose`` (collision checks) followed by a render of the
new pose; "render" = the renderer alone. Paths: "cand" is ``sims.render.render`` on each sector's
candidate boxes (the default), "all" the same renderer testing every box at every pixel, "ref"
``sims.render.render_mjx_reference`` (one vmapped ``mjx.ray`` per pixel) after MJX
collision detection (``sims.world.collides_mjx``; the others use the closed-form ``collides``).
All are timed in the same run, so the speed-up ratios compare like with like on one device.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from sims.generator import generate_houses
from sims.house import stack_houses
from sims.render import DEFAULT_BLOCK, DEFAULT_SECTOR, Camera, render, render_mjx_reference
from sims.splits import load_split
from sims.world import World, collides, collides_mjx, step_pose

MEMORY_BUDGET = 80e9  # bytes: an H100's memory, for the largest-batch estimate


def median_seconds(fn, args, repeats: int) -> float:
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


def _frame_fn(path: str, block: int, sector: int):
    """frame(model, house, pose, cam) of a path: "cand" (``render`` on each sector's candidate
    boxes), "all" (``render`` testing every box) or "ref" (vmapped ``mjx.ray``)."""
    if path == "ref":
        def frame(model, house, pose, cam):
            data = mjx.kinematics(model, mjx.make_data(model).replace(qpos=pose))
            return render_mjx_reference(model, data, pose, cam, house.box_inst)
        return frame
    blk = {"cand": block, "all": None}[path]
    return lambda model, house, pose, cam: render(house, pose, cam, block=blk, sector=sector)


def _programs(frame_fn, collide, in_axes, cam: Camera):
    """(step, render) jitted batched programs for one renderer and collision check."""
    def step_and_render(model, house, pose, action):
        new_pose, _ = step_pose(model, pose, action, collide)
        return new_pose, frame_fn(model, house, new_pose, cam)

    def render_only(model, house, pose):
        return frame_fn(model, house, pose, cam)

    return (jax.jit(jax.vmap(step_and_render, in_axes=(in_axes, 0, 0, 0))),
            jax.jit(jax.vmap(render_only, in_axes=(in_axes, 0, 0))))


PATHS = ("cand", "all", "ref")


def _is_oom(err: Exception) -> bool:
    return "RESOURCE_EXHAUSTED" in str(err) or "out of memory" in str(err).lower()


def bench_sim(batch_sizes=(4,), width: int = 64, height: int = 48, repeats: int = 5,
              paths=PATHS, block: int = DEFAULT_BLOCK, sector: int = DEFAULT_SECTOR,
              distinct: int = 4096,
              split: str = "hm3d-like") -> list[dict]:
    """One row per (batch size, path): steps/s (step + render) and rays/s (render alone).

    Keys: device, batch, width, height, boxes, path, steps_per_s, rays_per_s, bytes_per_env
    (XLA's memory plan of the compiled step program: arguments + outputs + temporaries, over
    the batch), max_batch (how many envs that plan fits in ``MEMORY_BUDGET`` bytes, extrapolated
    linearly: an estimate; a batch actually tried is a row of its own), and, where "ref" ran at
    that batch, speedup_steps and speedup_rays over it. A path that runs out of device memory
    gives a row with error="out of memory" and no figures, and larger batches skip it.
    Houses: the split's, min(batch, distinct) distinct seeds, repeated to fill larger batches.
    """
    spec = load_split(split).layout.spec
    cam = Camera(width=width, height=height)
    world = World(spec)
    rows, exhausted = [], set()
    pool = generate_houses(range(min(max(batch_sizes), distinct)), spec, split)
    for b in batch_sizes:
        houses = stack_houses([pool[i % distinct] for i in range(b)])
        model, in_axes = world.batched_model(houses)
        house = jax.tree_util.tree_map(jnp.asarray, houses)
        pose = jnp.asarray(_start_poses(houses, seed=b))
        action = jnp.asarray(np.random.default_rng(b).integers(1, 4, b), jnp.int32)
        base = dict(device=jax.devices()[0].device_kind, batch=b, width=width, height=height,
                    boxes=spec.max_boxes)
        batch_rows = {}
        for path in paths:
            if path in exhausted:
                continue
            row = base | dict(path=path)
            collide = collides_mjx if path == "ref" else collides
            step, render_only = _programs(_frame_fn(path, block, sector), collide, in_axes, cam)
            try:
                step = step.lower(model, house, pose, action).compile()
                row["steps_per_s"] = b / median_seconds(step, (model, house, pose, action),
                                                         repeats)
                row["rays_per_s"] = b * width * height / median_seconds(
                    render_only, (model, house, pose), repeats)
            except Exception as err:  # noqa: BLE001 - only device OOM is a result; rest re-raised
                if not _is_oom(err):
                    raise
                exhausted.add(path)
                rows.append(row | dict(error="out of memory"))
                continue
            plan = step.memory_analysis()
            if plan is not None:
                row["bytes_per_env"] = (plan.argument_size_in_bytes + plan.output_size_in_bytes
                                        + plan.temp_size_in_bytes) / b
                row["max_batch"] = int(MEMORY_BUDGET // row["bytes_per_env"])
            batch_rows[path] = row
        ref = batch_rows.get("ref")
        for row in batch_rows.values():
            if ref is not None:
                row["speedup_steps"] = row["steps_per_s"] / ref["steps_per_s"]
                row["speedup_rays"] = row["rays_per_s"] / ref["rays_per_s"]
            rows.append(row)
        del model, house
    return rows


def format_table(rows: list[dict]) -> str:
    """Fixed-width text table of ``bench_sim`` rows."""
    cols = [("batch", "{:d}"), ("path", "{}"), ("steps_per_s", "{:.4g}"),
            ("rays_per_s", "{:.4g}"), ("speedup_steps", "{:.1f}x"), ("speedup_rays", "{:.1f}x"),
            ("bytes_per_env", "{:.3g}"), ("max_batch", "{:d}"), ("error", "{}")]
    cols = [(k, f) for k, f in cols if any(k in r for r in rows)]
    head = (f"device: {rows[0]['device']}  image {rows[0]['width']}x{rows[0]['height']}  "
            f"{rows[0]['boxes']} box slots  (steps = step_pose + render RGB/depth/inst; "
            "cand/all = fast renderer on candidate / all boxes, ref = mjx.ray)")
    lines = [head, "  ".join(f"{k:>14}" for k, _ in cols)]
    lines += ["  ".join(f"{f.format(r[k]) if k in r else '-':>14}" for k, f in cols)
              for r in rows]
    return "\n".join(lines)
