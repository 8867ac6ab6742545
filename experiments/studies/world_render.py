"""`ofjax world render`: one frame of a procedural house or of a scan file, written as files."""
from __future__ import annotations

import os

import cv2
import jax.numpy as jnp
import numpy as np

from sims import bvh, scan
from sims.episodes import house_seed
from sims.export import habitat_to_mujoco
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


def render_scan_to_files(scene: str, pose, out_dir: str, width: int = 640, height: int = 480,
                         hfov_deg: float = 79.0, up: str = "auto",
                         max_depth: float = 100.0) -> list[str]:
    """Renders a scan file (``sims.scan``: HM3D's layout, its ``NAME.semantic.glb`` and
    ``NAME.semantic.txt`` read from beside it where they are) with the BVH caster.

    ``pose`` is (X, Y, Z, YAW): the camera's position in habitat's frame of the scene (+Y up,
    m) and its yaw about +Y (0 looks along -Z, increasing yaw turns left), rays through pixel
    centres. Writes depth.npy (float32 (H, W) z-depth, m, 0 where nothing is hit within
    ``max_depth``), rgb.png and semantic.npy (int32 (H, W) object ids of the semantic table, 0
    where none or no table). Returns the paths."""
    x, y, z, yaw = (float(v) for v in pose)
    up = scan.file_up(scene, up)  # the semantic mesh shares the scan's frame
    meshes = [scan.load_textured_scan(scene, up)]
    sem_glb, sem_txt = scan.beside(scene)
    if sem_glb is not None and sem_txt is not None:
        meshes.append(scan.load_semantic_scan(sem_glb, sem_txt, up))
    scenes = bvh.build(meshes)
    cam = Camera(width=width, height=height, hfov_deg=hfov_deg, height_m=y, max_depth=max_depth)
    at = habitat_to_mujoco([x, y, z])
    # habitat's yaw 0 looks along -Z, which is the simulator's +y (its yaw pi / 2)
    pose_sim = jnp.asarray([at[0], at[1], yaw + np.pi / 2], jnp.float32)
    frame = bvh.render_bvh(scenes, jnp.int32(0), pose_sim, cam)
    ids = (bvh.render_bvh(scenes, jnp.int32(1), pose_sim, cam).inst if len(meshes) > 1
           else jnp.zeros((height, width), jnp.int32))
    os.makedirs(out_dir, exist_ok=True)
    paths = [os.path.join(out_dir, n) for n in ("depth.npy", "rgb.png", "semantic.npy")]
    np.save(paths[0], np.asarray(frame.depth, np.float32))
    cv2.imwrite(paths[1], cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2BGR))
    np.save(paths[2], np.asarray(ids, np.int32))
    return paths
