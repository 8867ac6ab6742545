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


def _near_line(x, pitch, width):
    """True within width/2 of a multiple of pitch."""
    r = jnp.mod(x, pitch)
    return jnp.minimum(r, pitch - r) < width / 2


def face_coords(p, face):
    """The in-face coordinates (u, v) of hit points p (..., 3) on faces of axis ``face`` (...):
    x-faces span (y, z), y-faces (x, z), z-faces (x, y). On walls v is height, so stripes and
    planks run the way they do in houses."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    u = jnp.where(face == 0, y, x)
    v = jnp.where(face == 2, y, z)
    return u, v


def brightness(tex, u, v):
    """Brightness factor (...) of texture ids ``tex`` (...) at in-face coordinates u, v (m)."""
    tiles = jnp.where(_near_line(u, TILE, GROUT) | _near_line(v, TILE, GROUT), GROUT_SHADE, 1.0)
    row = jnp.floor(v / PLANK_WIDTH)
    shifted = u + PLANK_LENGTH * _hash01(row, jnp.zeros_like(row))  # staggered plank ends
    col = jnp.floor(shifted / PLANK_LENGTH)
    seam = _near_line(v, PLANK_WIDTH, 0.01) | _near_line(shifted, PLANK_LENGTH, 0.01)
    planks = jnp.where(seam, SEAM_SHADE, 1.0 - PLANK_SPREAD / 2 + PLANK_SPREAD * _hash01(row, col))
    carpet = 1.0 - CARPET_SPREAD / 2 + CARPET_SPREAD * _hash01(
        jnp.floor(u / CARPET_CELL), jnp.floor(v / CARPET_CELL))
    stripes = jnp.where(jnp.mod(jnp.floor(u / STRIPE), 2) == 0, 1.0, STRIPE_SHADE)
    return jnp.select([tex == 1, tex == 2, tex == 3, tex == 4],
                      [tiles, planks, carpet, stripes], 1.0)
