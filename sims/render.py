"""The agent's RGB-D + instance camera: a fast plain-XLA box ray caster, an ``mjx.ray`` reference.

Every house is axis-aligned boxes and the camera is level (pose x, y, yaw), so a pixel's world ray
separates: its horizontal direction depends only on the image column and its vertical component
only on the row. The x/y slab intervals are therefore computed once per (column, box) and the z
slab once per (row, box); per (pixel, box) only a max, a min and the hit test remain. The ray is
parameterised with a camera-frame direction (x, y, 1), so the ray parameter *is* the z-depth.

Semantics follow ``sims/raycast.py``: nearest box whose slab entry t lies in (0, max_depth], a ray
starting inside a box ignores it. Camera frame and intrinsics follow docs/DESIGN.md (OpenCV axes).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from sims import textures
from sims.house import House

_EPS = 1e-9  # same guard against axis-parallel rays as sims/raycast.py
LIGHT = np.array([0.35, 0.55, 0.76], np.float32)  # unit vector towards the light, world frame
_AMBIENT = 0.45  # share of the colour that does not depend on the face orientation
_FALLOFF = 0.06  # 1 / (1 + _FALLOFF * depth): far surfaces a little darker, m^-1
_BACKGROUND = np.array([0.62, 0.62, 0.62], np.float32)  # no hit within max_depth
DEFAULT_CHUNK = 32  # image columns per lax.map step: fastest of 4..640 on CPU, 160x120 and 640x480
DEFAULT_BLOCK = 16  # candidate boxes per loop step of the sector path
DEFAULT_SECTOR = 8  # image columns that share one candidate list in the sector path
_INF_BITS = 0x7F800000  # bit pattern of float32 +inf: packed keys at or above it are misses


@dataclasses.dataclass(frozen=True)
class Camera:
    """Static camera configuration (habitat ObjectNav sensor defaults)."""

    width: int = 640  # W, pixels
    height: int = 480  # H, pixels
    hfov_deg: float = 79.0  # horizontal field of view, degrees
    height_m: float = 0.88  # camera height above the floor, m
    max_depth: float = 5.0  # z-depth beyond which a pixel reads 0, m


@struct.dataclass
class Frame:
    """One rendered frame (or a batch, with leading axes).

    Attributes:
      rgb: (H, W, 3) uint8 colour.
      depth: (H, W) float32 z-depth, m; 0 where nothing is hit within ``max_depth``.
      inst: (H, W) int32 instance id of the hit box (``House.box_inst``); 0 for structure or miss.
    """

    rgb: jax.Array
    depth: jax.Array
    inst: jax.Array


def visible_instances(inst, num: int):
    """(num,) bool: instance k (id k + 1) covers at least one pixel of ``inst`` (H, W) int32.

    Each pixel sets bit (id - 1) mod 32 of word (id - 1) // 32, and a bitwise-or reduction
    over the pixels collects them: one pass over the image per 32 instances. A scatter of
    the pixels (``zeros.at[inst].set``) serialises its thousands of writes to the same few
    slots on a GPU (two of them took a fifth of a loop step at 1,024 episodes on an H200),
    and a compare per instance reads the image ``num`` times."""
    b = inst.reshape(-1).astype(jnp.int32) - 1  # bit index; -1: background
    words = []
    for w in range(-(-num // 32)):
        mine = (b >= 32 * w) & (b < 32 * w + 32)
        bits = jnp.where(mine, jnp.left_shift(jnp.uint32(1), (b - 32 * w).astype(jnp.uint32)),
                         jnp.uint32(0))
        words.append(jax.lax.reduce(bits, jnp.uint32(0), jax.lax.bitwise_or, (0,)))
    k = jnp.arange(num)
    word = jnp.stack(words)[k // 32]
    return (jnp.right_shift(word, (k % 32).astype(jnp.uint32)) & 1).astype(bool)


def intrinsics(cam: Camera) -> np.ndarray:
    """(3, 3) float32 pinhole matrix K: fx = fy = W / (2 tan(hfov / 2)), principal point centred."""
    f = cam.width / (2.0 * np.tan(np.deg2rad(cam.hfov_deg) / 2.0))
    return np.array([[f, 0.0, cam.width / 2.0], [0.0, f, cam.height / 2.0], [0.0, 0.0, 1.0]],
                    np.float32)


def _pixel_offsets(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the pixel centres: xs (W,) = (u + 0.5 - cx) / fx, ys (H,)."""
    k = intrinsics(cam)
    xs = (np.arange(cam.width, dtype=np.float32) + 0.5 - k[0, 2]) / k[0, 0]
    ys = (np.arange(cam.height, dtype=np.float32) + 0.5 - k[1, 2]) / k[1, 1]
    return xs, ys


@functools.lru_cache(maxsize=16)
def ray_directions(cam: Camera) -> np.ndarray:
    """(H, W, 3) float32 camera-frame ray of every pixel centre, (x, y, 1): z-component 1, not unit.

    Cached per camera: a constant folded into every compiled renderer.
    """
    xs, ys = _pixel_offsets(cam)
    xx, yy = np.meshgrid(xs, ys)
    out = np.stack([xx, yy, np.ones_like(xx)], axis=-1)
    out.setflags(write=False)
    return out


def camera_pose(pose_xyyaw, cam: Camera) -> jax.Array:
    """(4, 4) T_wc mapping camera-frame points to the world for an agent pose (x, y, yaw) (3,).

    Rotation columns are [right, down, forward] with forward (cos yaw, sin yaw, 0).
    """
    x, y, yaw = pose_xyyaw[0], pose_xyyaw[1], pose_xyyaw[2]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([
        jnp.stack([s, zero, c, x]),
        jnp.stack([-c, zero, s, y]),
        jnp.stack([zero, -one, zero, jnp.full_like(c, cam.height_m)]),
        jnp.stack([zero, zero, zero, one]),
    ])


def _interval(origin, direction, lo, hi):
    """Entry / exit parameters of rays along one axis through slabs [lo, hi], broadcasting
    ``direction`` against ``lo``/``hi``. The one formula every path uses, so the chosen box's
    depth recomputed per pixel equals the value its search compared, bit for bit."""
    inv = 1.0 / jnp.where(jnp.abs(direction) < _EPS, _EPS, direction)
    t0, t1 = (lo - origin) * inv, (hi - origin) * inv
    return jnp.minimum(t0, t1), jnp.maximum(t0, t1)


def _slab(origin, direction, lo, hi):
    """``_interval`` of (N,) directions x (G,) slabs -> (N, G)."""
    return _interval(origin, direction[:, None], lo[None, :], hi[None, :])


def _world_directions(pose_xyyaw, cam: Camera):
    """Separable world ray components: dx, dy (W,) per column, dz (H,) per row (z-depth units)."""
    xs, ys = _pixel_offsets(cam)
    c, s = jnp.cos(pose_xyyaw[2]), jnp.sin(pose_xyyaw[2])
    # world = x right + y down + forward; right (s, -c, 0), down (0, 0, -1), forward (c, s, 0)
    return xs * s + c, s - xs * c, -jnp.asarray(ys)


def _nearest_in_columns(xy_near, xy_far, z_near, z_far):
    """Packed nearest-box key of every pixel of a group of columns (one lax.map step).

    A positive float32's bits order like the float, so the nearest hit is one integer min over
    boxes with the box index in the low mantissa bits (the two-operand argmin reduce was 3-5x
    slower on CPU). Truncating those bits only decides near-ties (relative 2^-15 for G <= 256);
    the depth itself is recomputed exactly for the chosen box.

    Args:
      xy_near, xy_far: (C, G) horizontal slab interval per column; xy_near is inf for boxes the
        column cannot hit (missed in x/y, behind the camera, or an empty slot).
      z_near, z_far: (H, G) vertical slab interval per row.
    Returns:
      (C, H) int32 key: box index in the low ``_index_bits(G)`` bits; >= _INF_BITS on a miss.
    """
    near = jnp.maximum(xy_near[:, None, :], z_near[None, :, :])
    far = jnp.minimum(xy_far[:, None, :], z_far[None, :, :])
    t = jnp.where((far >= near) & (near > 0.0), near, jnp.inf)
    low = (1 << _index_bits(t.shape[-1])) - 1
    key = jax.lax.bitcast_convert_type(t, jnp.int32) & ~low
    return jnp.min(key | jax.lax.broadcasted_iota(jnp.int32, t.shape, 2), axis=-1)


def _index_bits(num_boxes: int) -> int:
    """Low mantissa bits that hold a box index in the packed key."""
    return max((num_boxes - 1).bit_length(), 1)


def _box_bounds(house: House):
    """(lo, hi) (G, 3) box corners as device arrays (a NumPy house is indexed by traced ids)."""
    pos, half = jnp.asarray(house.box_pos), jnp.asarray(house.box_half)
    return pos - half, pos + half


def _column_slabs(house: House, pose_xyyaw, cam: Camera):
    """The separable slab intervals of every box: xy_near, xy_far (W, G) per column with xy_near
    inf for boxes the column cannot hit within max_depth (missed in x/y, behind the camera,
    beyond max_depth, or an empty slot); z_near, z_far (H, G) per row."""
    lo, hi = _box_bounds(house)
    dx, dy, dz = _world_directions(pose_xyyaw, cam)
    nx, fx = _slab(pose_xyyaw[0], dx, lo[:, 0], hi[:, 0])
    ny, fy = _slab(pose_xyyaw[1], dy, lo[:, 1], hi[:, 1])
    z_near, z_far = _slab(cam.height_m, dz, lo[:, 2], hi[:, 2])
    xy_near, xy_far = _horizontal(nx, fx, ny, fy, house.box_valid[None, :], cam)
    return xy_near, xy_far, z_near, z_far


def _horizontal(nx, fx, ny, fy, live, cam: Camera):
    """(xy_near, xy_far): the x/y slab interval of column rays, xy_near inf where the ray cannot
    hit the box within max_depth (missed in x/y, behind the camera, beyond max_depth) or
    ``live`` is False. Folding these per-column tests in keeps the (pixel, box) loop to a max, a
    min and a test; a box entered beyond max_depth would only ever give a miss."""
    xy_near, xy_far = jnp.maximum(nx, ny), jnp.minimum(fx, fy)
    keep = (xy_far >= xy_near) & (xy_far > 0.0) & (xy_near <= cam.max_depth) & live
    return jnp.where(keep, xy_near, jnp.inf), xy_far


def _keys_all_boxes(house: House, pose_xyyaw, cam: Camera, chunk: int):
    """(H, W) hit and nearest box, every box tested at every pixel (lax.map over columns)."""
    xy_near, xy_far, z_near, z_far = _column_slabs(house, pose_xyyaw, cam)
    w, g = xy_near.shape
    n = -(-w // chunk)
    pad = lambda a: jnp.pad(a, ((0, n * chunk - w), (0, 0)), constant_values=jnp.inf)
    key = jax.lax.map(lambda cols: _nearest_in_columns(cols[0], cols[1], z_near, z_far),
                      (pad(xy_near).reshape(n, chunk, g), pad(xy_far).reshape(n, chunk, g)))
    key = key.reshape(n * chunk, -1)[:w].T
    return key < _INF_BITS, key & ((1 << _index_bits(g)) - 1)


def _sector_lists(house: House, pose_xyyaw, cam: Camera, sector: int):
    """Each sector's candidate boxes, packed to the front: order (S, G) int32, count (S,).

    A sector is ``sector`` adjacent image columns (S = ceil(W / sector)); its candidates are the
    boxes that one of its columns' horizontal rays enters within max_depth. Only the (S, G) mask
    leaves the fused slab computation, so nothing of size (W, G) is stored.
    """
    xy_near = _column_slabs(house, pose_xyyaw, cam)[0]
    w, g = xy_near.shape
    s = -(-w // sector)
    xy_near = jnp.pad(xy_near, ((0, s * sector - w), (0, 0)), constant_values=jnp.inf)
    cand = jnp.any(jnp.isfinite(xy_near.reshape(s, sector, g)), axis=1)
    # A cumulative sum and a scatter pack the list (a sort costs more than the tests it saves).
    slot = jnp.where(cand, jnp.cumsum(cand, axis=1) - 1, g)  # g: a dropped, out-of-range slot
    order = jnp.zeros((s, g), jnp.int32).at[jnp.arange(s)[:, None], slot].set(
        jnp.broadcast_to(jnp.arange(g, dtype=jnp.int32), (s, g)), mode="drop")
    return order, jnp.sum(cand, axis=1)


def _keys_sectors(house: House, pose_xyyaw, cam: Camera, sector: int, block: int):
    """(H, W) hit and nearest box, testing only each sector's candidates, ``block`` per step.

    In these houses a sector of 8 columns sees ~10 of ~220 boxes. The loop runs until the
    longest list is done (under vmap: the longest in the batch). Each step computes the slabs of
    its ``block`` boxes for the sector's columns and rows, so no (W, G) array is stored. Exact
    like ``_keys_all_boxes``: the lists keep box order, so near-ties resolve the same way.
    """
    order, count = _sector_lists(house, pose_xyyaw, cam, sector)
    s, g = order.shape
    steps = -(-g // block)
    order = jnp.pad(order, ((0, 0), (0, steps * block - g)))
    live = jnp.arange(steps * block)[None, :] < count[:, None]
    lo, hi = _box_bounds(house)
    dx, dy, dz = _world_directions(pose_xyyaw, cam)
    w = dx.shape[0]
    cols = lambda d: jnp.pad(d, (0, s * sector - w), constant_values=1.0).reshape(s, sector, 1)
    dx_s, dy_s, dz_s = cols(dx), cols(dy), dz[None, :, None]
    low = (1 << _index_bits(steps * block)) - 1

    def body(carry):
        k, best = carry
        idx = jax.lax.dynamic_slice_in_dim(order, k * block, block, axis=1)  # (S, block)
        ok = jax.lax.dynamic_slice_in_dim(live, k * block, block, axis=1)
        b_lo, b_hi = lo[idx][:, None], hi[idx][:, None]  # (S, 1, block, 3)
        nx, fx = _interval(pose_xyyaw[0], dx_s, b_lo[..., 0], b_hi[..., 0])  # (S, sector, block)
        ny, fy = _interval(pose_xyyaw[1], dy_s, b_lo[..., 1], b_hi[..., 1])
        zn, zf = _interval(cam.height_m, dz_s, b_lo[..., 2], b_hi[..., 2])  # (S, H, block)
        xy_near, xy_far = _horizontal(nx, fx, ny, fy, ok[:, None, :], cam)
        near = jnp.maximum(xy_near[:, :, None, :], zn[:, None, :, :])  # (S, sector, H, block)
        far = jnp.minimum(xy_far[:, :, None, :], zf[:, None, :, :])
        t = jnp.where((far >= near) & (near > 0.0), near, jnp.inf)
        key = jax.lax.bitcast_convert_type(t, jnp.int32) & ~low
        pos = k * block + jax.lax.broadcasted_iota(jnp.int32, t.shape, 3)
        return k + 1, jnp.minimum(best, jnp.min(key | pos, axis=-1))

    n_steps = -(-jnp.max(count) // block)
    best0 = jnp.full((s, sector, dz.shape[0]), _INF_BITS, jnp.int32)
    _, best = jax.lax.while_loop(lambda c: c[0] < n_steps, body, (jnp.int32(0), best0))
    box = jnp.take_along_axis(order, (best & low).reshape(s, -1), axis=1)
    box = box.reshape(s * sector, -1)[:w].T
    return (best < _INF_BITS).reshape(s * sector, -1)[:w].T, box


def _cast(house: House, pose_xyyaw, cam: Camera, chunk: int, block: int | None, sector: int):
    """Per-pixel nearest hit: t (H, W) z-depth (inf on miss), box (H, W) int32, face (H, W) int32
    axis of the entered face (0 x, 1 y, 2 z), and the world ray components (dx, dy, dz)."""
    if block is None:
        hit, box = _keys_all_boxes(house, pose_xyyaw, cam, chunk)
    else:
        hit, box = _keys_sectors(house, pose_xyyaw, cam, sector, block)
    # The chosen box's slabs, recomputed per pixel (a gather of G-sized rows, no (W, G) array).
    dirs = dx, dy, dz = _world_directions(pose_xyyaw, cam)
    lo, hi = (a[box] for a in _box_bounds(house))
    nx = _interval(pose_xyyaw[0], dx[None, :], lo[..., 0], hi[..., 0])[0]
    ny = _interval(pose_xyyaw[1], dy[None, :], lo[..., 1], hi[..., 1])[0]
    tz = _interval(cam.height_m, dz[:, None], lo[..., 2], hi[..., 2])[0]
    t = jnp.where(hit, jnp.maximum(jnp.maximum(nx, ny), tz), jnp.inf)
    # The entered face: z if the vertical slab was entered last, else the later of x and y.
    face = jnp.where(tz >= t, 2, jnp.where(ny >= nx, 1, 0))
    return t, box, face, dirs


def _shade(house: House, pose_xyyaw, cam: Camera, t, box, face, dirs, hit):
    """(H, W, 3) uint8: box colour x texture x (ambient + Lambert on the entered face) x distance
    falloff."""
    dx, dy, dz = dirs[0][None, :], dirs[1][None, :], dirs[2][:, None]
    th = jnp.where(hit, t, 0.0)
    x, y, z = pose_xyyaw[0] + th * dx, pose_xyyaw[1] + th * dy, cam.height_m + th * dz
    texture = textures.brightness(house.box_tex[box], *textures.face_coords(x, y, z, face))
    # The outward normal of the entered face is -sign(ray component) along that face's axis.
    on_x, on_y = face == 0, face == 1
    d_face = jnp.where(on_x, dx, jnp.where(on_y, dy, dz))
    light = jnp.where(on_x, LIGHT[0], jnp.where(on_y, LIGHT[1], LIGHT[2]))
    lambert = jnp.maximum(-jnp.sign(d_face) * light, 0.0)
    return shade(house.box_rgba[box, :3] * texture[..., None], lambert, t, hit)


def shade(base_rgb, lambert, depth, hit):
    """The shading every renderer shares: (H, W, 3) uint8 from base colours (H, W, 3) in [0, 1],
    the Lambert term max(n . LIGHT, 0) (H, W), depth (H, W) m and the hit mask (H, W): ambient
    plus diffuse, a slight distance falloff, the background colour where nothing is hit."""
    k = (_AMBIENT + (1.0 - _AMBIENT) * lambert) / (1.0 + _FALLOFF * jnp.where(hit, depth, 0.0))
    colour = jnp.where(hit[..., None], base_rgb * k[..., None], jnp.asarray(_BACKGROUND))
    return jnp.clip(jnp.round(colour * 255.0), 0, 255).astype(jnp.uint8)


def render(house: House, pose_xyyaw, cam: Camera, chunk: int = DEFAULT_CHUNK,
           block: int | None = DEFAULT_BLOCK, sector: int = DEFAULT_SECTOR) -> Frame:
    """Renders one env's RGB, z-depth and instance ids (vmap outside over envs and houses).

    Args:
      house: one House (no leading axis).
      pose_xyyaw: (3,) agent pose [x m, y m, yaw rad].
      cam: static camera config.
      chunk: image columns per lax.map step (static): bounds the (pixels x boxes) working set to
        chunk * H * G elements per env (all-boxes path only).
      block: None tests every box at every pixel; an int tests only the candidate boxes of each
        sector of ``sector`` columns, ``block`` at a time (``_keys_sectors``).
      sector: image columns per candidate list (static; sector path only).
    Returns:
      Frame with rgb (H, W, 3) uint8, depth (H, W) float32 m, inst (H, W) int32.
    """
    t, box, face, dirs = _cast(house, pose_xyyaw, cam, chunk, block, sector)
    hit = t <= cam.max_depth
    return Frame(rgb=_shade(house, pose_xyyaw, cam, t, box, face, dirs, hit),
                 depth=jnp.where(hit, t, 0.0).astype(jnp.float32),
                 inst=jnp.where(hit, house.box_inst[box], 0).astype(jnp.int32))


def geom_slots(mjx_model) -> np.ndarray:
    """(ngeom,) int32 house box slot of every geom, from the names ``g{i}``; -1 for other geoms."""
    names = [mjx.id2name(mjx_model, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
             for i in range(mjx_model.ngeom)]
    return np.array([int(n[1:]) if n[:1] == "g" and n[1:].isdigit() else -1 for n in names],
                    np.int32)


def render_mjx_reference(mjx_model, mjx_data, pose_xyyaw, cam: Camera, box_inst) -> Frame:
    """The reference path: depth and instance ids from vmapped ``mjx.ray`` (one ray per pixel).

    Args:
      mjx_model, mjx_data: one env's MJX model (geoms ``g{i}`` are the house's box slots, body
        ``agent`` is excluded so the camera does not see the agent) and data after kinematics.
      pose_xyyaw: (3,) agent pose; the camera is placed by ``camera_pose`` like ``render``.
      cam: static camera config.
      box_inst: (G,) int32 ``House.box_inst`` (the model does not carry instance ids).
    Returns:
      Frame; rgb is the box colour without shading (the reference is for depth and ids).
    """
    t_wc = camera_pose(pose_xyyaw, cam)
    cam_dirs = jnp.asarray(ray_directions(cam)).reshape(-1, 3)
    unit = cam_dirs / jnp.linalg.norm(cam_dirs, axis=-1, keepdims=True)
    agent = mjx.name2id(mjx_model, mujoco.mjtObj.mjOBJ_BODY, "agent")
    cast = lambda v: mjx.ray(mjx_model, mjx_data, t_wc[:3, 3], t_wc[:3, :3] @ v, bodyexclude=agent)
    dist, geom = jax.vmap(cast)(unit)
    z = dist * unit[:, 2]  # ray length -> distance along the optical axis
    hit = (geom >= 0) & (z <= cam.max_depth)
    slot = jnp.asarray(geom_slots(mjx_model))[jnp.maximum(geom, 0)]
    ok = hit & (slot >= 0)
    shape = (cam.height, cam.width)
    rgb = jnp.where(ok[:, None], mjx_model.geom_rgba[jnp.maximum(geom, 0), :3], _BACKGROUND)
    return Frame(rgb=jnp.round(rgb * 255.0).astype(jnp.uint8).reshape(shape + (3,)),
                 depth=jnp.where(hit, z, 0.0).astype(jnp.float32).reshape(shape),
                 inst=jnp.where(ok, jnp.asarray(box_inst)[jnp.maximum(slot, 0)], 0)
                 .astype(jnp.int32).reshape(shape))
