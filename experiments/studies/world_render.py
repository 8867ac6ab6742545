"""`ofjax world render`: one frame of one procedural house, written as files."""
from __future__ import annotations

import os

import cv2
import jax.numpy as jnp
import numpy as np

from sims.episodes import house_seed
from sims.generator import generate_house
from sims.render import Camera, render


def render_to_files(seed: int, pose, out_dir: str, width: int = 640, height: int = 480,
                    hfov_deg: float = 79.0, split: str = "hm3d-like") -> list[str]:
    """Renders house 0 of (split, seed) (the house `ofjax world export` writes) from a camera at
    (X, Y, 0.88) with yaw YAW (MuJoCo frame).

    Writes depth.npy (float32 (H, W) z-depth in m, 0 = no hit within range), rgb.png and
    semantic.npy (int32 (H, W) instance ids of world.json, 0 for structure). Returns the paths.
    """
    cam = Camera(width=width, height=height, hfov_deg=hfov_deg)
    house = generate_house(house_seed(split, seed, 0), split=split)
    frame = render(house, jnp.asarray(pose, jnp.float32), cam)
    os.makedirs(out_dir, exist_ok=True)
    paths = [os.path.join(out_dir, n) for n in ("depth.npy", "rgb.png", "semantic.npy")]
    np.save(paths[0], np.asarray(frame.depth, np.float32))
    cv2.imwrite(paths[1], cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2BGR))
    np.save(paths[2], np.asarray(frame.inst, np.int32))
    return paths
