"""A bounding volume hierarchy over triangle meshes: built on the host, traversed in JAX.

The brute-force caster (``sims.trirender``) tests every pixel against every triangle; a scan of
a million triangles needs a hierarchy. Here each scene's triangles are sorted along a Morton
curve of their centroids and split at the middle of the sorted order, level after level, into a
*perfect* binary tree with ``leaf_size`` triangles a leaf (the triangle count padded with
empty slots to leaf_size * 2^depth). Node n's children are 2n + 1 and 2n + 2 (heap order), so
the tree is its boxes alone: no child pointers, and the build is one sort and one
``np.minimum.reduceat`` per level (about a second for a million triangles).

A ray walks the tree depth first, nearer child first, the farther one on a fixed-size stack
(the tree's depth bounds it), skipping any box it enters beyond its nearest hit so far:
``lax.while_loop`` per ray, vmapped over the rays of a frame and the frames of a batch. A leaf's
triangles are tested with Moller-Trumbore, both faces, with the same widened edge test as
``sims.trirender`` so that rays through a shared edge do not fall through.

Several scenes live in one ``BVHScenes`` (their trees and triangles concatenated); each frame
names its scene, so one batch spans many scans. Ray parameters are z-depth (camera-frame
directions (x, y, 1), as every renderer here); conventions are docs/DESIGN.md's.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims.render import LIGHT, Camera, Frame, camera_pose, ray_directions, shade

_EDGE_TOL = 1e-6  # relative widening of the barycentric inside test (as sims.trirender)
LEAF_SIZE = 4


@struct.dataclass
class BVHScenes:
    """The hierarchies and triangles of S scenes, concatenated.

    Attributes:
      lo, hi: (N, 3) float32 node boxes, m (an empty box has lo > hi).
      tri: (T, 3, 3) float32 vertices in tree order [triangle, corner, xyz], m.
      inst: (T,) int32 instance id per triangle (0 for structure and padding).
      rgb: (T, 3) float32 colour in [0, 1] (a textured triangle's where it has no texture).
      valid: (T,) bool, False for padding.
      uv: (T, 3, 2) float32 texture coordinates of each corner (trimesh's convention: v up, the
        image's bottom-left at (0, 0); repeating beyond [0, 1]).
      tex: (T,) int32 the triangle's texture in ``textures``, -1 for none (``rgb`` then).
      textures: (K, Ht, Wt, 3) uint8 every scene's textures, padded to the largest.
      tex_size: (K, 2) int32 each texture's own (height, width), texels.
      node_offset, tri_offset: (S,) int32 where each scene's nodes and triangles start.
      depth: (S,) int32 levels below each scene's root (its leaves are at this depth).
      leaf_size: triangles a leaf (static).  max_depth: the deepest scene's depth (static).
    """

    lo: jax.Array
    hi: jax.Array
    tri: jax.Array
    inst: jax.Array
    rgb: jax.Array
    valid: jax.Array
    uv: jax.Array
    tex: jax.Array
    textures: jax.Array
    tex_size: jax.Array
    node_offset: jax.Array
    tri_offset: jax.Array
    depth: jax.Array
    leaf_size: int = struct.field(pytree_node=False, default=LEAF_SIZE)
    max_depth: int = struct.field(pytree_node=False, default=0)


def _morton(points: np.ndarray) -> np.ndarray:
    """(n,) uint64 Morton codes of points (n, 3) on a 2^21 grid over their bounding box."""
    lo, hi = points.min(0), points.max(0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-12) * ((1 << 21) - 1)).astype(np.uint64)
    code = np.zeros(len(points), np.uint64)
    for bit in range(21):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return code


def _build_one(tri: np.ndarray, leaf_size: int):
    """(order (T,) of the triangles in tree order, padded to leaf_size * 2^depth with -1,
    node lo (N, 3), hi (N, 3), depth)."""
    n = len(tri)
    leaves = max(1, -(-n // leaf_size))
    depth = max(0, (leaves - 1).bit_length())
    slots = leaf_size << depth
    order = np.full(slots, -1, np.int64)
    if n:
        order[:n] = np.argsort(_morton(tri.mean(axis=1)), kind="stable")
    t_lo = np.full((slots, 3), np.inf, np.float32)
    t_hi = np.full((slots, 3), -np.inf, np.float32)
    t_lo[:n], t_hi[:n] = tri[order[:n]].min(axis=1), tri[order[:n]].max(axis=1)
    # the last level: leaves of leaf_size slots, then each level above from pairs below it
    lo = t_lo.reshape(1 << depth, leaf_size, 3).min(axis=1)
    hi = t_hi.reshape(1 << depth, leaf_size, 3).max(axis=1)
    levels_lo, levels_hi = [lo], [hi]
    for _ in range(depth):
        lo = np.minimum(lo[0::2], lo[1::2])
        hi = np.maximum(hi[0::2], hi[1::2])
        levels_lo.append(lo)
        levels_hi.append(hi)
    # heap order: the root, then each level left to right
    return (order, np.concatenate(levels_lo[::-1]), np.concatenate(levels_hi[::-1]), depth)


def build(meshes, leaf_size: int = LEAF_SIZE) -> BVHScenes:
    """The hierarchies of several scenes, each ``(tri (T, 3, 3), inst (T,), rgb (T, 3))`` or
    with textures ``(tri, inst, rgb, uv (T, 3, 2), tex (T,) int, [images (h, w, 3) uint8])``
    (tex indexes the scene's own images, -1 for none) (NumPy; a ``sims.trirender.TriMesh``
    works too: its invalid triangles are dropped)."""
    parts, images = [], []
    for mesh in meshes:
        if hasattr(mesh, "valid"):
            keep = np.asarray(mesh.valid, bool)
            mesh = (np.asarray(mesh.tri)[keep], np.asarray(mesh.inst)[keep],
                    np.asarray(mesh.rgb)[keep])
        tri, inst, rgb = (np.asarray(a) for a in mesh[:3])
        if tri.ndim != 3 or tri.shape[1:] != (3, 3) or len(inst) != len(tri) \
                or rgb.shape != (len(tri), 3):
            raise ValueError(f"a scene needs tri (T, 3, 3), inst (T,) and rgb (T, 3); got "
                             f"{tri.shape}, {inst.shape}, {rgb.shape}")
        if not np.isfinite(tri).all():
            raise ValueError("a scene's triangles hold non-finite vertices")
        uv, tex, own = _texture_part(mesh, len(tri))
        order, lo, hi, depth = _build_one(tri.astype(np.float32), leaf_size)
        pad = order < 0
        take = np.maximum(order, 0)
        parts.append(dict(
            lo=lo, hi=hi, depth=depth,
            tri=np.where(pad[:, None, None], 0.0, tri[take]).astype(np.float32),
            inst=np.where(pad, 0, inst[take]).astype(np.int32),
            rgb=np.where(pad[:, None], 0.0, rgb[take]).astype(np.float32), valid=~pad,
            uv=np.where(pad[:, None, None], 0.0, uv[take]).astype(np.float32),
            tex=np.where(pad | (tex[take] < 0), -1, tex[take] + len(images)).astype(np.int32)))
        images += own
    if not parts:
        raise ValueError("no scenes to build")
    node_offset = np.cumsum([0] + [len(p["lo"]) for p in parts[:-1]]).astype(np.int32)
    tri_offset = np.cumsum([0] + [len(p["tri"]) for p in parts[:-1]]).astype(np.int32)
    cat = {k: np.concatenate([p[k] for p in parts]) for k in ("lo", "hi", "tri", "inst", "rgb",
                                                                "valid", "uv", "tex")}
    depth = np.array([p["depth"] for p in parts], np.int32)
    return BVHScenes(**cat, **_atlas(images), node_offset=node_offset, tri_offset=tri_offset,
                     depth=depth, leaf_size=leaf_size, max_depth=int(depth.max()))


def _texture_part(mesh, n: int):
    """(uv (n, 3, 2), tex (n,), images) of one scene given to ``build``: none (tex -1) for a
    3-tuple or a TriMesh."""
    if len(mesh) == 3 or hasattr(mesh, "valid"):
        return np.zeros((n, 3, 2), np.float32), np.full(n, -1, np.int64), []
    uv, tex = np.asarray(mesh[3], np.float32), np.asarray(mesh[4], np.int64)
    images = [np.asarray(im, np.uint8) for im in (mesh[5] if len(mesh) > 5 else [])]
    if uv.shape != (n, 3, 2) or tex.shape != (n,) or (tex >= len(images)).any():
        raise ValueError(f"a textured scene needs uv ({n}, 3, 2) and tex ({n},) indexing its "
                         f"{len(images)} images; got {uv.shape}, {tex.shape}")
    if any(im.ndim != 3 or im.shape[2] != 3 or 0 in im.shape for im in images):
        raise ValueError("a scene's textures must be (h, w, 3) uint8 images")
    return uv, tex, images


def _atlas(images) -> dict:
    """``textures`` (K, Ht, Wt, 3) padded to the largest and ``tex_size`` (K, 2); one black
    texel for none."""
    images = images or [np.zeros((1, 1, 3), np.uint8)]
    h, w = max(im.shape[0] for im in images), max(im.shape[1] for im in images)
    atlas = np.zeros((len(images), h, w, 3), np.uint8)
    for k, im in enumerate(images):
        atlas[k, :im.shape[0], :im.shape[1]] = im
    return dict(textures=atlas, tex_size=np.array([im.shape[:2] for im in images], np.int32))


def memory_bytes(scenes: BVHScenes) -> list[int]:
    """Device bytes each scene takes (its nodes' boxes and its triangle slots with their ids,
    colours and masks)."""
    node_b, tri_b = 2 * 3 * 4, 3 * 3 * 4 + 4 + 3 * 4 + 1 + 3 * 2 * 4 + 4
    tex = np.asarray(scenes.tex)
    texel_b = int(np.prod(np.asarray(scenes.textures).shape[1:]))
    out = []
    for s, d in enumerate(np.asarray(scenes.depth)):
        nodes = (2 << int(d)) - 1
        lo = int(scenes.tri_offset[s])
        used = np.unique(tex[lo:lo + (scenes.leaf_size << int(d))])
        out.append(nodes * node_b + (scenes.leaf_size << int(d)) * tri_b
                   + int((used >= 0).sum()) * texel_b)
    return out


def _box_entry(origin, inv, lo, hi):
    """Entry parameter of the ray into box [lo, hi] (inf on a miss or an empty box)."""
    t0, t1 = (lo - origin) * inv, (hi - origin) * inv
    near = jnp.max(jnp.minimum(t0, t1))
    far = jnp.min(jnp.maximum(t0, t1))
    return jnp.where((near <= far) & (far >= 0.0), jnp.maximum(near, 0.0), jnp.inf)


def _triangles(origin, direction, tri, valid):
    """t (L,) of the ray against L triangles (inf where missed), Moller-Trumbore both faces."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = jnp.cross(direction, e2)
    det = jnp.sum(e1 * p, -1)
    s = origin - v0
    q = jnp.cross(s, e1)
    u, v = jnp.sum(s * p, -1), jnp.sum(direction * q, -1)
    t_num = jnp.sum(e2 * q, -1)
    sg, mag = jnp.sign(det), jnp.abs(det)
    tol = _EDGE_TOL * mag
    hit = (u * sg >= -tol) & (v * sg >= -tol) & ((u + v) * sg <= mag + tol) & (t_num * sg > 0)
    return jnp.where(hit & valid, t_num / jnp.where(det == 0.0, 1.0, det), jnp.inf)


def trace(scenes: BVHScenes, scene, origin, direction, max_t):
    """The nearest hit of one ray in scene ``scene`` (() int32): (t (), triangle () int32 into
    ``scenes.tri``, -1 on a miss). ``direction`` need not be unit: t is in its units (z-depth
    for camera-frame (x, y, 1) directions); hits beyond ``max_t`` are misses."""
    off, depth = scenes.node_offset[scene], scenes.depth[scene]
    first_leaf = (1 << depth) - 1
    inv = 1.0 / jnp.where(direction == 0.0, 1e-30, direction)
    leaf = scenes.leaf_size
    stack_size = scenes.max_depth + 1

    def body(c):
        node, entry, stack, stack_t, sp, best_t, best = c
        live = entry <= best_t  # a box entered beyond the nearest hit holds nothing nearer
        is_leaf = node >= first_leaf
        # a leaf: its triangles
        # (indices are clamped: a branch's gathers run for every node, used or not)
        start = scenes.tri_offset[scene] + jnp.maximum(node - first_leaf, 0) * leaf
        ids = start + jnp.arange(leaf)
        t = _triangles(origin, direction, scenes.tri[ids], scenes.valid[ids])
        k = jnp.argmin(t)
        closer = live & is_leaf & (t[k] < best_t)
        best_t, best = jnp.where(closer, t[k], best_t), jnp.where(closer, ids[k], best)
        # an interior node: its children, the nearer next, the farther on the stack
        kids = 2 * node + 1 + jnp.arange(2)
        at = jnp.minimum(off + kids, scenes.lo.shape[0] - 1)
        t_kids = jax.vmap(lambda n: _box_entry(origin, inv, scenes.lo[n], scenes.hi[n]))(at)
        t_kids = jnp.where(t_kids <= best_t, t_kids, jnp.inf)
        near_first = t_kids[0] <= t_kids[1]
        near, far = jnp.where(near_first, kids[0], kids[1]), jnp.where(near_first, kids[1],
                                                                         kids[0])
        t_near, t_far = jnp.minimum(t_kids[0], t_kids[1]), jnp.maximum(t_kids[0], t_kids[1])
        descend = live & ~is_leaf & jnp.isfinite(t_near)
        push = descend & jnp.isfinite(t_far)
        stack = stack.at[sp].set(jnp.where(push, far, stack[sp]))
        stack_t = stack_t.at[sp].set(jnp.where(push, t_far, stack_t[sp]))
        sp = sp + push.astype(jnp.int32)
        # otherwise: the top of the stack, or the end
        pop = ~descend
        top = jnp.maximum(sp - 1, 0)
        node = jnp.where(descend, near, jnp.where(sp > 0, stack[top], -1))
        entry = jnp.where(descend, t_near, jnp.where(sp > 0, stack_t[top], jnp.inf))
        sp = sp - (pop & (sp > 0)).astype(jnp.int32)
        return node, entry, stack, stack_t, sp, best_t, best

    # the search starts bounded by max_t: boxes entered beyond it are never opened (a ray
    # with nothing within max_t would otherwise visit every box along its whole length)
    bound = jnp.nextafter(jnp.asarray(max_t, jnp.float32), jnp.float32(jnp.inf))
    root_t = _box_entry(origin, inv, scenes.lo[off], scenes.hi[off])
    start = (jnp.where(root_t <= bound, 0, -1), root_t,
             jnp.zeros(stack_size, jnp.int32), jnp.full(stack_size, jnp.inf), jnp.int32(0),
             bound, jnp.int32(-1))
    out = jax.lax.while_loop(lambda c: c[0] >= 0, body, start)
    return jnp.where(out[6] >= 0, out[5], jnp.inf), out[6]


def render_bvh(scenes: BVHScenes, scene, pose_xyyaw, cam: Camera) -> Frame:
    """One env's RGB, z-depth and instance ids of scene ``scene`` (() int32) from the level
    camera at ``pose_xyyaw`` (3,) (vmap outside over envs; the scenes are shared).

    Returns the Frame of ``sims.render``: rgb (H, W, 3) uint8, depth (H, W) float32 m (0 where
    nothing is hit within ``cam.max_depth``), inst (H, W) int32 (0 on a miss).
    """
    scenes = jax.tree.map(jnp.asarray, scenes)
    t_wc = camera_pose(pose_xyyaw, cam)
    origin = t_wc[:3, 3]
    dirs = jnp.asarray(ray_directions(cam)) @ t_wc[:3, :3].T  # (H, W, 3) world, z-depth units
    flat = dirs.reshape(-1, 3)
    t, tri = jax.vmap(lambda d: trace(scenes, scene, origin, d, cam.max_depth))(flat)
    t, tri = t.reshape(cam.height, cam.width), tri.reshape(cam.height, cam.width)
    hit = tri >= 0
    idx = jnp.maximum(tri, 0)
    v = scenes.tri[idx]
    nrm = jnp.cross(v[..., 1, :] - v[..., 0, :], v[..., 2, :] - v[..., 0, :])
    nrm = nrm / jnp.maximum(jnp.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    facing = jnp.where(jnp.sum(nrm * dirs, axis=-1, keepdims=True) > 0.0, -nrm, nrm)
    lambert = jnp.maximum(facing @ jnp.asarray(LIGHT), 0.0)
    point = origin + jnp.where(hit, t, 0.0)[..., None] * dirs
    base = jnp.where((scenes.tex[idx] >= 0)[..., None],
                     _texel(scenes, idx, v, point), scenes.rgb[idx])
    return Frame(rgb=shade(base, lambert, t, hit),
                 depth=jnp.where(hit, t, 0.0).astype(jnp.float32),
                 inst=jnp.where(hit, scenes.inst[idx], 0).astype(jnp.int32))


def _texel(scenes: BVHScenes, idx, v, point):
    """(..., 3) colour in [0, 1] of the texel under ``point`` (..., 3) on triangles ``idx``
    (...,) with vertices ``v`` (..., 3, 3): the corners' uv interpolated at the point's
    barycentric coordinates, the nearest texel, repeating beyond [0, 1]."""
    e1, e2, p = v[..., 1, :] - v[..., 0, :], v[..., 2, :] - v[..., 0, :], point - v[..., 0, :]
    d00, d01, d11 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    d20, d21 = (p * e1).sum(-1), (p * e2).sum(-1)
    den = d00 * d11 - d01 * d01
    den = jnp.where(den == 0.0, 1.0, den)
    b1, b2 = (d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den
    w = jnp.stack([1.0 - b1 - b2, b1, b2], -1)
    uv = jnp.sum(w[..., None] * scenes.uv[idx], axis=-2)
    k = jnp.maximum(scenes.tex[idx], 0)
    size = scenes.tex_size[k]
    frac = uv - jnp.floor(uv)
    col = jnp.clip(jnp.floor(frac[..., 0] * size[..., 1]), 0, size[..., 1] - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor((1.0 - frac[..., 1]) * size[..., 0]), 0,
                   size[..., 0] - 1).astype(jnp.int32)
    return scenes.textures[k, row, col].astype(jnp.float32) / 255.0
