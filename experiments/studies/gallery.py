"""A gallery of rendered views: one tile per room type and one per object category.

The views are what the agent's camera sees (same renderer, height and field of view), chosen
automatically: among navigable poses, the one that shows the most of the subject (pixels of the
object's instance id, or of the room's furniture from inside the room).

    ofjax world gallery --out docs/gallery [--split mp3d-like]
"""
from __future__ import annotations

import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sims import navgrid
from sims.episodes import house_seed
from sims.furniture import group_categories
from sims.generator import generate_house
from sims.house import CATEGORIES, ROOM_TYPES, House
from sims.render import Camera, render
from sims.splits import load_split

CANDIDATES = 48  # poses scored per subject (fixed, so one compiled renderer serves all)
YAWS = 8  # room views: headings tried at each position


def _grid_xy(house: House, nav: np.ndarray, cfg: navgrid.NavGridConfig) -> np.ndarray:
    """(M, 2) world (x, y) of the navigable cells."""
    i, j = np.nonzero(nav)
    return house.bounds[:2] + (np.stack([j, i], -1) + 0.5) * cfg.resolution


def _pick(poses: np.ndarray, rng) -> np.ndarray:
    """Exactly CANDIDATES rows of ``poses`` (drawn without replacement when there are more)."""
    idx = rng.choice(len(poses), CANDIDATES, replace=len(poses) < CANDIDATES)
    return poses[idx].astype(np.float32)


def object_poses(house: House, k: int, xy: np.ndarray, rng) -> np.ndarray | None:
    """Candidate poses 1.0-2.5 m from object k's footprint centre, looking at it; None if none."""
    centre = (house.obj_aabb[k, :2] + house.obj_aabb[k, 3:5]) / 2
    d = np.linalg.norm(xy - centre, axis=-1)
    near = xy[(d > 1.0) & (d < 2.5)]
    if not len(near):
        return None
    yaw = np.arctan2(centre[1] - near[:, 1], centre[0] - near[:, 0])
    return _pick(np.concatenate([near, yaw[:, None]], -1), rng)


def room_poses(house: House, r: int, xy: np.ndarray, rng) -> np.ndarray | None:
    """Candidate poses inside room r (0.5 m from its walls) at YAWS headings; None if none."""
    x0, y0, x1, y1 = house.room_rect[r]
    inside = xy[(xy[:, 0] > x0 + 0.5) & (xy[:, 0] < x1 - 0.5)
                & (xy[:, 1] > y0 + 0.5) & (xy[:, 1] < y1 - 0.5)]
    if not len(inside):
        return None
    yaws = np.arange(YAWS) * 2 * np.pi / YAWS
    poses = np.concatenate([np.repeat(inside, YAWS, 0), np.tile(yaws, len(inside))[:, None]], -1)
    return _pick(poses, rng)


def _object_score(mine):
    """Score of a view whose pixels ``mine`` (H, W) show the object: big, but whole: a view
    filled by one panel of it (it crosses the image border) says little about what it is."""
    border = jnp.sum(mine[0]) + jnp.sum(mine[-1]) + jnp.sum(mine[:, 0]) + jnp.sum(mine[:, -1])
    n = jnp.sum(mine)
    return jnp.where(n > 0, jnp.maximum(jnp.minimum(n, mine.size // 3) - 4 * border, 0) + 1, 0)


def _tile(rgb: np.ndarray, label: str) -> np.ndarray:
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    scale = img.shape[1] / 320
    font, size, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, max(1, round(1.5 * scale))
    (w, h), base = cv2.getTextSize(label, font, size, thick)
    cv2.rectangle(img, (0, 0), (w + 12, h + base + 10), (30, 30, 30), -1)
    cv2.putText(img, label, (6, h + 5), font, size, (255, 255, 255), thick, cv2.LINE_AA)
    return img


def _sheet(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    blank = np.full_like(tiles[0], 255)
    tiles = tiles + [blank] * (-len(tiles) % cols)
    return np.concatenate([np.concatenate(tiles[i:i + cols], 1)
                           for i in range(0, len(tiles), cols)], 0)


def gallery(out_dir: str, width: int = 320, height: int = 240, split: str = "hm3d-like",
            seed: int = 0, max_houses: int = 40) -> dict[str, int]:
    """Writes rooms.png (a tile per room type) and objects.png (a tile per category the split's
    houses can hold) to out_dir.

    Houses of (split, seed) are visited in order until every room type and category has a view
    (or ``max_houses`` were tried). Returns {subject: its view's score}, 0 = never seen.
    """
    cam = Camera(width=width, height=height)
    cfg = load_split(split).layout.nav
    # the categories this split's houses can hold
    yields = {c for groups in load_split(split).room_priors.values() for g, _, _ in groups
              for c in group_categories(g)}
    categories = tuple(c for c in CATEGORIES if c in yields)
    shoot = jax.jit(jax.vmap(lambda h, p: render(h, p, cam), in_axes=(None, 0)))
    nav_fn = jax.jit(lambda h: navgrid.navigable(h, cfg))
    rng = np.random.default_rng(seed)
    best: dict[str, tuple[int, np.ndarray]] = {}

    def consider(name, house, poses, score_fn):
        frames = shoot(house, jnp.asarray(poses))
        scores = np.asarray(jax.vmap(score_fn)(frames.inst, frames.depth))
        i = int(np.argmax(scores))
        if scores[i] > best.get(name, (0, None))[0]:
            best[name] = (int(scores[i]), np.asarray(frames.rgb[i]))

    for index in range(max_houses):
        house = jax.tree.map(jnp.asarray,
                             generate_house(house_seed(split, seed, index), split=split))
        xy = _grid_xy(house, np.asarray(nav_fn(house)), cfg)
        host = jax.tree.map(np.asarray, house)
        for k in np.nonzero(host.obj_valid)[0]:
            poses = object_poses(host, k, xy, rng)
            if poses is not None:
                consider(CATEGORIES[host.obj_category[k]], house, poses,
                         lambda inst, depth, k=k: _object_score(inst == k + 1))
        for r in np.nonzero(host.room_valid)[0]:
            poses = room_poses(host, r, xy, rng)
            if poses is None:
                continue
            in_room = host.obj_valid & (host.obj_room == r)
            furniture = jnp.asarray(np.concatenate([[False], in_room]))
            # the room's furniture and an open view (not a wall at arm's length), neither
            # allowed to win alone
            n = width * height
            consider(ROOM_TYPES[host.room_type[r]], house, poses,
                     lambda inst, depth, f=furniture: jnp.minimum(jnp.sum(f[inst]), n // 4)
                     + jnp.minimum(jnp.sum(depth > 2.0), n // 2))
        if all(n in best for n in ROOM_TYPES + categories):
            break

    os.makedirs(out_dir, exist_ok=True)
    blank = np.full((height, width, 3), 255, np.uint8)
    for fname, names in (("rooms.png", ROOM_TYPES), ("objects.png", categories)):
        tiles = [_tile(best[n][1] if n in best else blank, n.replace("_", " ")) for n in names]
        # at least 4 columns; a large vocabulary gets a square-ish sheet
        cols = max(4, int(np.ceil(np.sqrt(len(tiles)))))
        cv2.imwrite(os.path.join(out_dir, fname), _sheet(tiles, cols))
    return {n: best.get(n, (0, None))[0] for n in ROOM_TYPES + categories}
