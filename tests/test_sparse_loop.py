"""The episode loop's sparse steps (sparse_batch: detection on keyframe episodes only, finished
episodes and converged planner fields skipped) give the dense loop's results, row for row."""
import dataclasses
import sys

import jax
import numpy as np

from experiments import loop, runner
from experiments.batches import Batches, sim_batch


def run_rows(cfg: runner.RunConfig, min_batch: int):
    inp = runner.prepare(cfg)
    lcfg = cfg.loop_config(inp.truth.goal_field.shape[-2:])
    lcfg = dataclasses.replace(lcfg, sparse_min_batch=min_batch, chunk_steps=16,
                               planner=dataclasses.replace(lcfg.planner,
                                                           sparse_min_batch=min_batch))
    b = Batches(inp.truth, inp.start, inp.keys, inp.manager, lcfg, cfg.episodes)
    _, model, tr, s0, params = b.inputs(0)
    program, _ = b.compile(model, tr, s0, params)
    s, poses = sim_batch(program, model, tr, s0, params, lcfg)
    rows = jax.tree.map(np.asarray, jax.vmap(lambda st: loop.finalize(st, lcfg))(s))
    return rows, poses


def test_sparse_loop_equals_dense_loop():
    # Episodes end at different steps within the 48, so late chunks step a batch that is
    # mostly finished (the 1-row blocks of a 4-episode batch), and keyframes are per episode.
    cfg = runner.RunConfig(episodes=4, batch=4, vlm="semantic", width=64, height=48,
                           max_steps=48, progress=False, plots=0)
    sparse, sparse_poses = run_rows(cfg, 1)
    dense, dense_poses = run_rows(cfg, sys.maxsize)
    assert len(set(sparse["num_steps"].tolist())) > 1, "want episodes of different lengths"
    np.testing.assert_array_equal(sparse_poses, dense_poses)
    for k in dense:
        np.testing.assert_array_equal(sparse[k], dense[k], err_msg=k)
