"""The segmenter-precision calibration: its formula inverts, its counts are the frames'."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.studies import perception_stats as ps
from sims.perception import lookalike_matrix
from sims import episode_cache
from sims import episodes as ep_lib
from sims.house import CATEGORIES
from sims.render import Camera, render


@pytest.mark.parametrize("g, l, miss, target", [(0.2, 0.1, 0.1, 0.8), (0.05, 0.4, 0.0, 0.3),
                                                (1.0, 2.0, 0.5, 0.436)])
def test_seg_false_for_gives_the_target_precision(g, l, miss, target):
    f = ps.seg_false_for(g, l, miss, target)
    assert float(ps.precision(g, l, miss, f)) == pytest.approx(target)
    assert float(ps.precision(g, l, miss, 0.0)) == 1.0
    assert np.isinf(ps.seg_false_for(g, 0.0, miss, target))  # no look-alike: no rate does it
    assert np.isinf(ps.seg_false_for(g, l, miss, 0.0))


def test_counts_are_those_of_the_rendered_frames():
    """Recount the frames the tool renders (same seed, same poses) one by one."""
    cam = Camera(width=32, height=24)
    counts = ps.frame_counts("hm3d-like", 2, 3, seed=1, cam=cam)
    eps = episode_cache.make_episodes("hm3d-like", 1, range(2),
                                      ep_lib.EpisodeConfig(episodes_per_house=1))
    rng = np.random.default_rng(1)
    res = ep_lib.EpisodeConfig().for_split("hm3d-like").nav.resolution
    want = {c: ([], []) for c in counts}
    draw = jax.jit(lambda house, pose: render(house, pose, cam).inst)
    for k in range(2):
        ii, jj = np.nonzero(eps.nav[k])
        pick = rng.integers(0, len(ii), 3)
        x = eps.houses.bounds[k, 0] + (jj[pick] + 0.5) * res
        y = eps.houses.bounds[k, 1] + (ii[pick] + 0.5) * res
        yaw = rng.uniform(-np.pi, np.pi, 3)
        house = jax.tree.map(lambda v: jnp.asarray(v[k]), eps.houses)
        for f in range(3):
            inst = np.asarray(draw(house, jnp.asarray([x[f], y[f], yaw[f]], jnp.float32)))
            ids = set(np.unique(inst)) - {0}
            seen = [o for o in range(eps.houses.obj_valid.shape[1])
                    if o + 1 in ids and eps.houses.obj_valid[k, o]]
            for c in counts:
                g = CATEGORIES.index(c)
                cats = eps.houses.obj_category[k, seen]
                want[c][0].append(int((cats == g).sum()))
                want[c][1].append(int(lookalike_matrix()[g][cats].sum()))
    for c in counts:
        np.testing.assert_array_equal(counts[c]["goal"], want[c][0])
        np.testing.assert_array_equal(counts[c]["lookalike"], want[c][1])
