"""Procedural surface textures: brightness patterns evaluated at ray hit points.

A real VLM tells a bathroom from a bedroom by its surfaces (tiles, wooden floor, wallpaper) as
much as by its furniture, so a box carries a texture id (``House.box_tex``) besides its colour.
A texture is a brightness factor around 1 as a function of the two coordinates that span the hit
face (metres, world frame): it costs a few arithmetic ops per pixel, no texture memory, and is
the same at every resolution (finer patterns alias at low resolution, as a real camera's would).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Texture ids: the index into this tuple is ``House.box_tex``.
TEXTURES = ("plain", "tiles", "planks", "carpet", "stripes")

TILE = 0.3  # m: tile pitch
GROUT = 0.012  # m: grout line width
GROUT_SHADE = 0.7  # brightness of grout
PLANK_WIDTH = 0.15  # m
PLANK_LENGTH = 1.2  # m
PLANK_SPREAD = 0.22  # brightness range between planks
SEAM_SHADE = 0.72  # brightness of the seams between planks
CARPET_CELL = 0.03  # m: grain of the carpet noise
CARPET_SPREAD = 0.14
STRIPE = 0.12  # m: wallpaper stripe width
STRIPE_SHADE = 0.88


def _hash01(i, j):
    """Deterministic pseudo-random value in [0, 1) per integer lattice cell (i, j)."""
    i, j = (jax.lax.bitcast_convert_type(a.astype(jnp.int32), jnp.uint32) for a in (i, j))
    h = i * jnp.uint32(0x8DA6B343) ^ j * jnp.uint32(0xD8163841)
    h = (h ^ (h >> 13)) * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 16)
    return (h & jnp.uint32(0xFFFF)).astype(jnp.float32) / 65536.0


def _near_line(r, pitch, width):
    """True within width/2 of a line, for r in [0, pitch) the position past the last line."""
    return jnp.minimum(r, pitch - r) < width / 2


def face_coords(x, y, z, face):
    """The in-face coordinates (u, v) of hit points (x, y, z) (...) on faces of axis ``face``
    (...): x-faces span (y, z), y-faces (x, z), z-faces (x, y). On walls v is height, so stripes
    and planks run the way they do in houses."""
    return jnp.where(face == 0, y, x), jnp.where(face == 2, y, z)


# One formula draws every texture (one pass per pixel instead of every pattern under a select):
# rows of pitch pv along v; along u each row is shifted by stagger * hash(row) and cut into cells
# of pitch pu; a cell's brightness is (1 - spread / 2) + spread * hash(row, cell), minus
# ``alternate`` on odd cells; lines of width wu / wv (0: none) at the cell edges read ``line``.
_PARAMS = np.array([  # pu, pv, wu, wv, line, stagger, spread, alternate
    (1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0),  # plain
    (TILE, TILE, GROUT, GROUT, GROUT_SHADE, 0.0, 0.0, 0.0),  # tiles
    (PLANK_LENGTH, PLANK_WIDTH, 0.01, 0.01, SEAM_SHADE, PLANK_LENGTH, PLANK_SPREAD, 0.0),  # planks
    (CARPET_CELL, CARPET_CELL, 0.0, 0.0, 1.0, 0.0, CARPET_SPREAD, 0.0),  # carpet
    (STRIPE, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0 - STRIPE_SHADE),  # stripes
], np.float32)


def brightness(tex, u, v):
    """Brightness factor (...) of texture ids ``tex`` (...) at in-face coordinates u, v (m)."""
    params = jnp.moveaxis(jnp.asarray(_PARAMS)[tex], -1, 0)
    pu, pv, wu, wv, line, stagger, spread, alternate = params
    row = jnp.floor(v / pv)
    shifted = u + stagger * _hash01(row, jnp.zeros_like(row))
    cell = jnp.floor(shifted / pu)
    odd = cell - 2.0 * jnp.floor(cell / 2.0)
    value = 1.0 - spread / 2 + spread * _hash01(row, cell) - alternate * odd
    lines = _near_line(shifted - pu * cell, pu, wu) | _near_line(v - pv * row, pv, wv)
    return jnp.where(lines, line, value)
