"""Pinhole camera helpers: pixels <-> camera frame <-> world frame.

Conventions (docs/DESIGN.md): the camera frame is OpenCV's (x right, y down, z forward along the
optical axis); ``T_wc`` (4, 4) maps camera-frame points to the world (z up, metres, floor at
z = 0); ``K`` (3, 3) holds fx, fy, cx, cy. Pixel (u, v) = (column, row) has its centre at
(u + 0.5, v + 0.5), so its ray passes through ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1).
Depth is z-depth (along the optical axis) in metres, 0 where the sensor had no return.

Every function is pure ``jax.numpy`` and works for one camera; vmap outside for batches.
"""
from __future__ import annotations

import jax.numpy as jnp

# Points closer than this to the image plane (m) do not project meaningfully.
_MIN_Z = 1e-6


def pixel_rays(u, v, K):
    """Camera-frame rays with unit z-component through pixel centres.

    Args:
      u, v: (...) pixel column / row indices (int or float; centres at integer + 0.5).
      K: (3, 3) intrinsics.
    Returns:
      (..., 3) float32 rays (x, y, 1): scaling a ray by a z-depth gives the camera-frame point.
    """
    u = jnp.asarray(u, jnp.float32)
    v = jnp.asarray(v, jnp.float32)
    x = (u + 0.5 - K[0, 2]) / K[0, 0]
    y = (v + 0.5 - K[1, 2]) / K[1, 1]
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def backproject(depth, K):
    """Camera-frame points of every pixel of a z-depth image.

    Args:
      depth: (H, W) z-depth, m (0 = no return; such pixels come out at the camera origin).
      K: (3, 3) intrinsics.
    Returns:
      (H, W, 3) float32 points in the camera frame, m.
    """
    h, w = depth.shape
    v, u = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    return pixel_rays(u, v, K) * jnp.asarray(depth, jnp.float32)[..., None]


def to_world(points, T_wc):
    """Maps camera-frame points to the world frame.

    Args:
      points: (..., 3) camera-frame points, m.
      T_wc: (4, 4) camera-to-world transform.
    Returns:
      (..., 3) world points, m.
    """
    T = jnp.asarray(T_wc, jnp.float32)
    return jnp.einsum("ij,...j->...i", T[:3, :3], points) + T[:3, 3]


def to_camera(points_world, T_wc):
    """Maps world points into the camera frame (inverse of ``to_world``).

    Args:
      points_world: (..., 3) world points, m.
      T_wc: (4, 4) camera-to-world transform (rigid).
    Returns:
      (..., 3) camera-frame points, m.
    """
    T = jnp.asarray(T_wc, jnp.float32)
    # R is orthonormal, so its transpose inverts it.
    return jnp.einsum("ji,...j->...i", T[:3, :3], points_world - T[:3, 3])


def project(points_world, T_wc, K):
    """Projects world points into the image.

    Args:
      points_world: (..., 3) world points, m.
      T_wc: (4, 4) camera-to-world transform.
      K: (3, 3) intrinsics.
    Returns:
      u, v: (...) float32 pixel coordinates in the index convention of ``pixel_rays`` (a point
        on the ray of pixel (i, j) projects to u = j, v = i exactly).
      in_front: (...) bool, True where the point lies in front of the camera (z > 0); u, v are
        meaningless elsewhere.
    """
    p = to_camera(points_world, T_wc)
    z = p[..., 2]
    in_front = z > _MIN_Z
    zs = jnp.where(in_front, z, 1.0)
    u = K[0, 0] * p[..., 0] / zs + K[0, 2] - 0.5
    v = K[1, 1] * p[..., 1] / zs + K[1, 2] - 0.5
    return u, v, in_front


def yaw_of(T_wc):
    """Heading of the optical axis in the world xy plane.

    Args:
      T_wc: (4, 4) camera-to-world transform.
    Returns:
      () float32 yaw in radians about +z (0 along +x, counter-clockwise positive).
    """
    forward = jnp.asarray(T_wc, jnp.float32)[:3, 2]
    return jnp.arctan2(forward[1], forward[0])
