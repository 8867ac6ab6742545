"""``ofjax bench mesh``: frames/s and rays/s of the mesh renderers side by side in one process.

Paths: ``bvh`` (``sims.bvh``), ``brute`` (``sims.trirender``: every pixel against every
triangle; only up to its 65,536-triangle capacity) and ``box`` (``sims.render``, the box world's
renderer of the same house, where the mesh is a procedural house's). The scene is a mesh file
(``--scene``, with ``--semantics``), or a procedural house of ``--split`` whose boxes become
triangles, split until no edge is longer than ``--max-edge`` m (a scan's small, even triangles:
0.05 m makes an hm3d-like house a few million). The frames of a batch look from random
poses in the house's rooms; each figure is the median of ``--repeats`` timed calls after one
compile, ``jax.block_until_ready``.
"""
from __future__ import annotations

import numpy as np

import jax
import jax.numpy as jnp

from experiments.bench.bench_sim import median_seconds
from sims import bvh, mesh_scene
from sims.scan import split_triangles
from sims.generator import generate_house
from sims.render import Camera, render
from sims.splits import load_split
from sims.trirender import MAX_TRIANGLES, TriMesh, render_mesh

PATHS = ("bvh", "brute", "box")


def house_scene(split: str, seed: int, max_edge: float):
    """(House, TriMesh of its boxes, split until no edge is longer than ``max_edge`` m; 0: as
    they are, 12 triangles a box)."""
    house = generate_house(seed, split=split)
    parts = mesh_scene._house_parts(house)
    tri = np.concatenate([t for _, t, _, _ in parts]).astype(np.float32)
    rgb = np.concatenate([c[:, :3] / 255.0 for _, _, c, _ in parts]).astype(np.float32)
    inst = np.concatenate([np.full(len(t), i) for _, t, _, i in parts]).astype(np.int32)
    if max_edge > 0:
        tri, src = split_triangles(tri, max_edge)
        rgb, inst = rgb[src], inst[src]
    return house, TriMesh(tri=tri, inst=inst, rgb=rgb, valid=np.ones(len(tri), bool))


def _poses(bounds, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(bounds[:2]) + 0.5, np.asarray(bounds[2:4]) - 0.5
    return np.concatenate([rng.uniform(lo, hi, (n, 2)), rng.uniform(-np.pi, np.pi, (n, 1))],
                          1).astype(np.float32)


def bench_mesh(mesh: TriMesh, house, sizes, cam: Camera, repeats: int, paths=PATHS,
               seed: int = 0) -> list[dict]:
    """One row per (path, batch size): frames/s, rays/s, s per call, and the scene's memory."""
    scenes = bvh.build([mesh])
    memory = bvh.memory_bytes(scenes)[0]
    tris = int(np.asarray(mesh.valid).sum())
    bounds = np.asarray(house.bounds) if house is not None else np.concatenate(
        [np.asarray(mesh.tri).reshape(-1, 3).min(0)[:2], np.asarray(mesh.tri).reshape(-1, 3)
         .max(0)[:2]])
    fns = dict(
        bvh=jax.jit(jax.vmap(lambda p: bvh.render_bvh(scenes, jnp.int32(0), p, cam))),
        brute=jax.jit(jax.vmap(lambda p: render_mesh(mesh, p, cam))),
        box=(jax.jit(jax.vmap(lambda p: render(jax.tree.map(jnp.asarray, house), p, cam)))
             if house is not None else None))
    rows = []
    for path in paths:
        if fns.get(path) is None or (path == "brute" and tris > MAX_TRIANGLES):
            continue
        for b in sizes:
            poses = jnp.asarray(_poses(bounds, b, seed))
            s = median_seconds(fns[path], (poses,), repeats)
            rows.append(dict(path=path, batch=b, triangles=tris, seconds=s, frames_per_s=b / s,
                             rays_per_s=b * cam.width * cam.height / s,
                             scene_mb=memory / 2 ** 20 if path == "bvh" else None))
    return rows


def format_table(rows: list[dict]) -> str:
    out = ["| path | batch | triangles | s / call | frames/s | rays/s | scene MB |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        mb = f"{r['scene_mb']:.1f}" if r["scene_mb"] is not None else "-"
        out.append(f"| {r['path']} | {r['batch']} | {r['triangles']:,} | {r['seconds']:.4f} | "
                   f"{r['frames_per_s']:,.0f} | {r['rays_per_s']:.3g} | {mb} |")
    return "\n".join(out)


def load_scene(scene: str, semantics: str, split: str, seed: int, max_edge: float):
    """(House or None, TriMesh): the mesh file's, or a procedural house's."""
    if scene:
        loaded = mesh_scene.trimmed(mesh_scene.load_mesh_scene(scene, semantics))
        return None, loaded.mesh
    load_split(split)
    return house_scene(split, seed, max_edge)
