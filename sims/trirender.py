"""The agent's RGB-D + instance camera on a triangle mesh: a separable Moller-Trumbore ray caster.

The camera is level (pose x, y, yaw), so, as in ``sims/render.py``, a pixel's world ray is
``d = h_c + z_r e_z``: a horizontal part h_c that depends only on the image column and a vertical
part z_r that depends only on the row (camera-frame direction (x, y, 1), so the ray parameter *is*
the z-depth). All rays share the origin o. Moller-Trumbore's quantities for a triangle (v0, e1, e2)
with s = o - v0, n = e1 x e2, a = e2 x s, q = s x e1 are then
  det = -d . n,   u det = d . a,   v det = d . q,   t det = e2 . q,
each linear in d: per (column, triangle) one horizontal dot product, per (row, triangle) one
product with the z components, per triangle the constant e2 . q. Per (pixel, triangle) only three
multiply-adds, the inside test and one division remain.

Semantics: nearest triangle with t in (0, max_depth]; both faces are hit (no back-face culling);
barycentric tests are widened by a relative ``_EDGE_TOL`` so that rays through an edge shared by
two triangles never fall through the crack. Among triangles whose depths fall in the same
``depth_quantum`` bin (micrometres) the lowest index wins, like the lowest box slot in the box
renderer. Camera frame and intrinsics follow docs/DESIGN.md; the Frame is ``sims.render.Frame``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# The box renderer's shading constants, shared so that a box rendered as 12 triangles gets the
# box's own colour.
from sims.render import LIGHT, Camera, Frame, camera_pose, ray_directions, shade
_EDGE_TOL = 1e-6  # relative widening of the barycentric inside test (watertight shared edges)
_KEY_BITS = 31  # bits of a non-negative int32 key: depth bin in the high bits, index in the low
DEFAULT_CHUNK = 4  # image columns per lax.map step: chunk * H * T elements per working array
MAX_TRIANGLES = 1 << 16  # depth bins of max_depth / 2^15 (0.15 mm at 5 m) at this capacity


@struct.dataclass
class TriMesh:
    """A fixed-capacity triangle soup (or a batch, with a leading axis on every field).

    Attributes:
      tri: (T, 3, 3) float32 vertices [triangle, corner, xyz], MuJoCo world frame, m.
      inst: (T,) int32 instance id of the triangle's object (``House`` convention: object slot
        + 1), 0 for structure.
      rgb: (T, 3) float32 colour in [0, 1].
      valid: (T,) bool, False for padding (padding triangles are also degenerate).
    """

    tri: jax.Array
    inst: jax.Array
    rgb: jax.Array
    valid: jax.Array


def _index_bits(num_triangles: int) -> int:
    """Low key bits that hold a triangle index."""
    return max((num_triangles - 1).bit_length(), 1)


def depth_quantum(num_triangles: int, max_depth: float) -> float:
    """Width of one depth bin of the packed nearest-hit key, m: the chosen triangle's depth is
    within this of the true nearest one (10 um for 4096 triangles at 5 m)."""
    return max_depth / float(1 << (_KEY_BITS - _index_bits(num_triangles)))


def _triangle_terms(mesh: TriMesh, origin):
    """Per-triangle vectors of the separable test: n, a, q (T, 3) and t det = e2 . q (T,)."""
    v0, v1, v2 = mesh.tri[:, 0], mesh.tri[:, 1], mesh.tri[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    s = origin - v0
    n = jnp.cross(e1, e2)
    a = jnp.cross(e2, s)
    q = jnp.cross(s, e1)
    t_num = jnp.where(mesh.valid, jnp.sum(e2 * q, axis=-1), 0.0)  # 0 never passes t > 0
    return n, a, q, t_num


def _nearest_in_columns(col, row, per_tri, max_depth, bits):
    """Packed nearest-triangle key of every pixel of a group of columns (one lax.map step).

    An integer min over (depth bin << bits | index) finds the nearest triangle in one reduction
    (as the box renderer's packed key does); bins are absolute, max_depth / 2^(31 - bits) wide,
    so near-ties are decided at micrometres at any distance.

    Args:
      col: (3, C, T) horizontal parts of (det, u det, v det) per column and triangle.
      row: (H, 1) z_r per row.
      per_tri: (n_z, a_z, q_z, t det), each (T,): the z components and the constant numerator.
      max_depth: m; hits beyond it are misses.  bits: low key bits holding the index.
    Returns:
      (C, H) int32: depth bin << bits | triangle index; int32 max on a miss.
    """
    nz, az, qz, tn = per_tri
    det = col[0][:, None, :] - row[None] * nz  # (C, H, T)
    u = col[1][:, None, :] + row[None] * az
    v = col[2][:, None, :] + row[None] * qz
    sg = jnp.sign(det)
    mag = jnp.abs(det)
    tol = _EDGE_TOL * mag
    hit = (u * sg >= -tol) & (v * sg >= -tol) & ((u + v) * sg <= mag + tol) & (tn * sg > 0.0)
    t = tn / jnp.where(det == 0.0, 1.0, det)
    hit = hit & (t <= max_depth)
    levels = 1 << (_KEY_BITS - bits)
    q = jnp.minimum(t * (levels / max_depth), levels - 1).astype(jnp.int32)
    key = (q << bits) | jax.lax.broadcasted_iota(jnp.int32, t.shape, 2)
    return jnp.min(jnp.where(hit, key, jnp.iinfo(jnp.int32).max), axis=-1)


def _cast(mesh: TriMesh, pose_xyyaw, cam: Camera, chunk: int):
    """Per-pixel nearest hit: t (H, W) z-depth (inf on a miss), tri (H, W) int32 triangle index,
    and the pixel ray directions (H, W, 3)."""
    num = mesh.tri.shape[0]
    if num > MAX_TRIANGLES:
        raise ValueError(f"{num} triangle slots exceed the renderer's {MAX_TRIANGLES}")
    t_wc = camera_pose(pose_xyyaw, cam)
    origin = t_wc[:3, 3]
    rays = ray_directions(cam)  # (H, W, 3) camera-frame (x, y, 1)
    xs, ys = rays[0, :, 0], rays[:, 0, 1]
    horiz = xs[:, None] * t_wc[:3, 0] + t_wc[:3, 2]  # (W, 3): x * right + forward, z = 0
    z_row = -jnp.asarray(ys)[:, None]  # (H, 1): y * down with down = (0, 0, -1)
    n, a, q, t_num = _triangle_terms(mesh, origin)
    hxy = horiz[:, :2]
    col = jnp.stack([-(hxy @ n[:, :2].T), hxy @ a[:, :2].T, hxy @ q[:, :2].T])  # (3, W, T)

    w = cam.width
    steps = -(-w // chunk)
    col_p = jnp.pad(col, ((0, 0), (0, steps * chunk - w), (0, 0)))
    col_p = col_p.reshape(3, steps, chunk, num).transpose(1, 0, 2, 3)
    bits = _index_bits(num)
    per_tri = (n[:, 2], a[:, 2], q[:, 2], t_num)
    key = jax.lax.map(lambda c: _nearest_in_columns(c, z_row, per_tri, cam.max_depth, bits),
                      col_p)
    key = key.reshape(steps * chunk, -1)[:w].T  # (H, W)
    tri = key & ((1 << bits) - 1)
    miss = key == jnp.iinfo(jnp.int32).max

    cols = jnp.arange(w)[None, :]
    det = col[0][cols, tri] - z_row * n[tri, 2]  # exact depth of the chosen triangle
    t = jnp.where(miss, jnp.inf, t_num[tri] / jnp.where(det == 0.0, 1.0, det))
    dirs = jnp.concatenate([jnp.broadcast_to(horiz[None, :, :2], (cam.height, w, 2)),
                            jnp.broadcast_to(z_row[:, :, None], (cam.height, w, 1))], axis=-1)
    return t, jnp.where(miss, 0, tri), dirs, n


def _shade(mesh: TriMesh, t, tri, dirs, normals, hit):
    """(H, W, 3) uint8: colour x (ambient + Lambert on the side facing the camera) x falloff."""
    nrm = normals[tri]
    nrm = nrm / jnp.maximum(jnp.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    facing = jnp.where(jnp.sum(nrm * dirs, axis=-1, keepdims=True) > 0.0, -nrm, nrm)
    lambert = jnp.maximum(facing @ jnp.asarray(LIGHT), 0.0)
    return shade(mesh.rgb[tri], lambert, t, hit)


def render_mesh(mesh: TriMesh, pose_xyyaw, cam: Camera, chunk: int = DEFAULT_CHUNK) -> Frame:
    """Renders one env's RGB, z-depth and instance ids from a triangle mesh (vmap outside).

    Args:
      mesh: one TriMesh (no leading axis), T <= MAX_TRIANGLES slots.
      pose_xyyaw: (3,) agent pose [x m, y m, yaw rad]; camera at height ``cam.height_m``.
      cam: static camera config.
      chunk: image columns per lax.map step (static): bounds the working set to
        chunk * H * T elements per array per env.
    Returns:
      Frame with rgb (H, W, 3) uint8, depth (H, W) float32 m (0 = no hit within max_depth),
      inst (H, W) int32 (``TriMesh.inst`` of the hit triangle, 0 on a miss).
    """
    mesh = jax.tree.map(jnp.asarray, mesh)  # NumPy meshes index with traced ids below
    t, tri, dirs, normals = _cast(mesh, pose_xyyaw, cam, chunk)
    hit = t <= cam.max_depth
    return Frame(rgb=_shade(mesh, t, tri, dirs, normals, hit),
                 depth=jnp.where(hit, t, 0.0).astype(jnp.float32),
                 inst=jnp.where(hit, mesh.inst[tri], 0).astype(jnp.int32))
