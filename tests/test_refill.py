"""Continuous batching (``batches.sim_stream``): episodes streamed through a batch's slots, each
slot taking the next episode when its own ends, give the rows and trajectories of the same
episodes run all at once in one dense batch, in any order and with spare slots. So do the
loop's sparse steps (sparse_batch: detection on keyframe episodes only, finished episodes and
converged planner fields skipped) in a plain batch."""
import dataclasses
import sys
import threading
import time
import types

import jax
import numpy as np
import pytest

from experiments.eval import loop, runner
from experiments.eval.batches import Batches, sim_batch, sim_stream

EPISODES, SLOTS = 10, 4


def small(lcfg: loop.LoopConfig, min_batch: int) -> loop.LoopConfig:
    """Chunks of 16 steps; sparse steps from batches of ``min_batch`` on."""
    return dataclasses.replace(lcfg, sparse_min_batch=min_batch, chunk_steps=16,
                               planner=dataclasses.replace(lcfg.planner,
                                                           sparse_min_batch=min_batch))


@pytest.fixture(scope="module")
def setup():
    cfg = runner.RunConfig(episodes=EPISODES, vlm="semantic", width=64, height=48,
                           max_steps=48, progress=False, plots=0)
    inp = runner.prepare(cfg)
    lcfg = cfg.loop_config(inp.truth.goal_field.shape[-2:])
    final = jax.jit(jax.vmap(lambda st: loop.finalize(st, lcfg)))
    # the reference: every episode in one batch, dense (every step of every episode computed)
    dense = small(lcfg, sys.maxsize)
    ref = Batches(inp.truth, inp.start, inp.keys, inp.manager, dense, EPISODES)
    _, model, tr, s0, params = ref.inputs(0)
    program, _ = ref.compile(model, tr, s0, params)
    s, poses = sim_batch(program, model, tr, s0, params, dense)
    fin = jax.tree.map(np.asarray, final(s))
    # the stream: SLOTS slots with every sparse step on (blocks down to one episode)
    stream = Batches(inp.truth, inp.start, inp.keys, inp.manager, small(lcfg, 1), SLOTS)
    first = stream.inputs_of(np.arange(SLOTS))
    stream_program, _ = stream.compile(*first)
    return dict(fin=fin, poses=poses, stream=stream, program=stream_program, final=final)


def stream_rows(setup, eps):
    """{episode: (final metrics, trajectory to its last step)} of ``eps`` streamed, and
    sim_stream's counts, and the chunks' active-slot counts."""
    b, final = setup["stream"], setup["final"]
    rows, active = {}, []

    def on_ended(ended, slots, state, poses):
        assert not (set(ended.tolist()) & set(rows)), "an episode ended twice"
        fin = jax.tree.map(lambda v: np.asarray(v)[slots], final(state))
        for j, e in enumerate(ended):
            steps = int(fin["num_steps"][j])
            rows[int(e)] = ({k: v[j] for k, v in fin.items()}, poses[j][: steps + 1])

    inputs = b.inputs_of(np.asarray(eps)[:SLOTS])
    counts = sim_stream(b, setup["program"], inputs, eps,
                        on_ended, lambda s, a: active.append(int(a.sum())))
    return rows, counts, active


def assert_same(setup, rows, eps):
    assert sorted(rows) == sorted(eps)
    for e in eps:
        fin, path = rows[e]
        steps = int(setup["fin"]["num_steps"][e])
        np.testing.assert_array_equal(path, setup["poses"][e][: steps + 1], err_msg=str(e))
        for k, v in setup["fin"].items():
            np.testing.assert_array_equal(fin[k], v[e], err_msg=f"episode {e}: {k}")


def test_stream_gives_the_rows_of_one_dense_batch(setup):
    assert len(set(setup["fin"]["num_steps"].tolist())) > 1, "want episodes of different lengths"
    rows, counts, active = stream_rows(setup, np.arange(EPISODES))
    assert_same(setup, rows, range(EPISODES))
    assert counts["admitted"] == EPISODES - SLOTS
    # some blocks came from the inputs moved to the device while their chunk ran
    assert 0 < counts["prefetched"] <= counts["admitted"]
    # slots freed and refilled at different chunks: the batch stayed full while episodes waited
    assert len(active) == counts["chunks"] and max(active) == SLOTS and active[-1] == 0
    steps = setup["fin"]["num_steps"]
    batch_by_batch = sum(-(-int(steps[lo:lo + SLOTS].max()) // 16)
                         for lo in range(0, EPISODES, SLOTS))
    assert counts["chunks"] < batch_by_batch


def test_stream_of_a_subset_in_any_order_with_spare_slots(setup):
    eps = [7, 2, 9]  # a resumed run's missing episodes: fewer than the slots
    rows, counts, _ = stream_rows(setup, np.asarray(eps))
    assert_same(setup, rows, eps)
    assert counts["admitted"] == 0


def test_sparse_batch_gives_the_rows_of_the_dense_batch(setup):
    # the stream's program (every sparse step on) stepping one plain batch to its end: its
    # episodes end at different steps, so late chunks step a mostly finished batch (blocks of
    # one episode), and keyframes are per episode
    b = setup["stream"]
    _, model, tr, s0, params = b.inputs(0)
    s, poses = sim_batch(setup["program"], model, tr, s0, params, b.lcfg)
    fin = jax.tree.map(np.asarray, setup["final"](s))
    assert len(set(fin["num_steps"].tolist())) > 1, "want episodes of different lengths"
    rows = {e: ({k: v[e] for k, v in fin.items()}, poses[e][: int(fin["num_steps"][e]) + 1])
            for e in range(SLOTS)}
    assert_same(setup, rows, range(SLOTS))
    # ... and the poses past each episode's end too (it stays where it stopped)
    np.testing.assert_array_equal(poses, setup["poses"][:SLOTS, : poses.shape[1]])


class _Slots:
    """A stand-in for ``Batches`` and its chunk program, on the host: episode e runs
    ``lengths[e]`` chunks of 2 steps, each chunk's poses are (its number, 0, 0), and a chunk's
    call returns only when it has run (``CHUNK_S``), as on the GPU. ``began[k]`` is set as
    chunk k's call starts."""

    CHUNK_S = 0.2

    def __init__(self, slots: int, lengths):
        self.slots, self.lengths = slots, np.asarray(lengths)
        self.start = np.zeros((self.lengths.size, 3), np.float32)
        self.prefetched = self.calls = 0
        self.began = [threading.Event() for _ in range(8)]

    def state(self, left):
        return types.SimpleNamespace(pose=np.zeros((self.slots, 3), np.float32), done=left <= 0,
                                     left=left)

    def program(self, model, tr, s, params):
        self.calls += 1
        self.began[self.calls].set()
        time.sleep(self.CHUNK_S)
        poses = np.zeros((self.slots, 2, 3), np.float32)
        poses[..., 0] = self.calls
        return self.state(s.left - 1), poses

    def admit(self, model, tr, s, params, free, new):
        left = s.left.copy()
        left[free] = self.lengths[new]
        return model, tr, self.state(left), params

    def prefetch(self, queue):
        pass


def test_stream_hands_over_while_the_next_chunk_runs():
    # 2 slots: episode 0 ends after chunk 1 (episode 2 takes its slot), 1 and 2 after chunk 2
    # (episode 3 takes one), 3 after chunk 3
    b = _Slots(2, [1, 2, 1, 1])
    paths, hand_overs = {}, [0]

    def on_ended(eps, slots, state, poses):
        hand_overs[0] += 1
        if hand_overs[0] < 3:  # the next chunk runs while its predecessor's ends are handed over
            assert b.began[hand_overs[0] + 1].wait(5.0), "the hand-over came before the launch"
        paths.update({int(e): poses[j, :, 0].tolist() for j, e in enumerate(eps)})

    counts = sim_stream(b, b.program, (None, None, b.state(b.lengths[:2].copy()), None),
                        np.arange(4), on_ended)
    assert counts["chunks"] == 3 and counts["admitted"] == 2
    # the poses of chunk 1 were still there for episode 1, the last pose padding shorter paths
    assert paths == {0: [0, 1, 1], 1: [0, 1, 1, 2, 2], 2: [0, 2, 2, 2, 2], 3: [0, 3, 3]}
    # a chunk end's host time is reading `done` and admitting, not the chunk's call
    assert counts["host_s"] < b.CHUNK_S


def test_a_run_that_fits_one_batch_steps_in_groups():
    """One batch (no streaming tail to hold down): groups of a quarter of it, one copy of a
    step in the program; a run streaming more episodes than slots, and a caller that names no
    count, keep the loop's block sizes."""
    cfg = runner.RunConfig(episodes=EPISODES, batch=SLOTS, progress=False)
    default = loop.LoopConfig()
    one = cfg.loop_config((40, 40), SLOTS)
    assert one.sparse_group == -(-SLOTS // runner.SINGLE_BATCH_GROUPS) > 0
    assert default.sparse_group == 0
    for streamed in (cfg.loop_config((40, 40), EPISODES), cfg.loop_config((40, 40))):
        assert streamed.sparse_group == 0
    assert dataclasses.replace(one, sparse_group=0) == cfg.loop_config((40, 40))
