"""Random camera poses for renderer tests (shared by the box and mesh renderer tests)."""
import numpy as np


def free_poses(house, n: int, seed: int) -> np.ndarray:
    """(n, 3) random poses inside rooms with no box within 0.3 m of the camera point."""
    rng = np.random.default_rng(seed)
    lo, hi = house.box_pos - house.box_half, house.box_pos + house.box_half
    rects = house.room_rect[house.room_valid]
    out = []
    while len(out) < n:
        r = rects[rng.integers(len(rects))]
        p = np.array([rng.uniform(r[0], r[2]), rng.uniform(r[1], r[3]), 0.88])
        near = np.all((lo - 0.3 < p) & (p < hi + 0.3), axis=1) & house.box_valid
        if not near.any():
            out.append([p[0], p[1], rng.uniform(-np.pi, np.pi)])
    return np.array(out, np.float32)
