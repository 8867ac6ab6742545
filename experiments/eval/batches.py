"""A run's episodes as device batches: sliced, placed on the local devices, one compiled chunk
program for all of them, and either a batch stepped to its end or the episodes streamed through
a batch's slots (``sim_stream``).

``ofjax run`` (``runner.run_batches``), the end-to-end benchmark (``bench_run``) and the
episode videos (``episode_video``) build their batches here, so that what is timed and what is
replayed is what a run executes.
"""
from __future__ import annotations

import concurrent.futures
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.eval import loop, program_cache
from sims.perception import EpisodeTruth
from sims.world import HOUSE_FIELDS, World


def take_rows(tree, rows, pad_to):
    """Rows ``rows`` (an index array, or a slice) of every leaf, padded with copies of the last
    row up to ``pad_to`` rows (so a short batch reuses the compiled program). An EpisodeTruth's
    shared mesh is kept whole."""
    def one(v):
        part = v[rows]
        pad = pad_to - part.shape[0]
        return np.concatenate([part, np.repeat(part[-1:], pad, 0)]) if pad else part
    if isinstance(tree, EpisodeTruth):
        return jax.tree.map(one, tree.replace(mesh=None)).replace(mesh=tree.mesh)
    return jax.tree.map(one, tree)


def episode_devices(external: bool = False) -> list:
    """The local devices a run's episodes are sharded over: all of them, except for an
    external-VLM run (stepped from the host on one device)."""
    return jax.local_devices()[:1] if external else jax.local_devices()


def program_memory(compiled, slots: int) -> dict | None:
    """XLA's memory plan of a compiled chunk program on its device: argument, output and
    temporary bytes, and their sum per episode slot. None where the backend gives no plan."""
    m = compiled.memory_analysis()
    if m is None:
        return None
    plan = dict(argument_bytes=int(m.argument_size_in_bytes),
                output_bytes=int(m.output_size_in_bytes), temp_bytes=int(m.temp_size_in_bytes))
    plan["per_episode_bytes"] = sum(plan.values()) / slots
    return plan


def _admit(world: World, lcfg: loop.LoopConfig, fields, tr, s, manager, at, new_tr, start,
           keys, new_manager):
    """The batch's per-episode arrays with rows ``at`` (R,) (indices past the batch are
    dropped) replaced by episodes (R leading) reset from ``new_tr``, ``start``, ``keys`` and
    ``new_manager``: (house fields, truth, state, manager)."""
    def put(old, new):
        return old.at[at].set(new, mode="drop")
    new_s = jax.vmap(lambda t, p, k: loop.reset(t, p, k, lcfg))(new_tr, jnp.asarray(start),
                                                                 keys)
    new_fields = world.house_fields(new_tr.house)
    return (jax.tree.map(put, fields, {f: new_fields[f] for f in fields}),
            jax.tree.map(put, tr, new_tr), jax.tree.map(put, s, new_s),
            jax.tree.map(put, manager, new_manager))


def sim_batch(programs, model, tr, s, params, lcfg, on_chunk=None):
    """Runs one batch in compiled chunks of steps; returns (state, poses (B, T + 1, 3)).
    ``on_chunk(state, poses)`` after each chunk: ``poses`` the list of host (B, k, 3) pieces so
    far (the start pose, then each chunk's)."""
    poses = [np.asarray(s.pose)[:, None]]
    for _ in range(lcfg.num_chunks):
        s, p = programs(model, tr, s, params)
        poses.append(np.asarray(p))
        if on_chunk is not None:
            on_chunk(s, poses)
        if bool(np.asarray(s.done).all()):
            break
    return s, np.concatenate(poses, 1)


def sim_stream(batches: "Batches", program, inputs, eps, on_ended, on_chunk=None) -> dict:
    """Runs episodes ``eps`` (run order) through the batch's slots, a slot taking the next
    episode when the chunk its last one ended in comes back: the batch stays full until the
    episodes run out, instead of every batch running until its longest episode ends (a few
    percent of episodes run to the step limit).

    An episode's row does not depend on the slot it runs in nor on its neighbours (each is
    vmapped on its own; the sparse steps compute the same rows in any block), so the rows are
    a batch-by-batch run's (tests/test_refill.py).

    On the GPU a chunk's call returns only when the chunk has run (its while loops read their
    predicates on the host), so the chunks are called from a worker thread: at a chunk end
    only reading ``done`` and admitting come before the next chunk's launch; the ended
    episodes' paths and callbacks and the next block's prefetch run while it runs.

    Args:
      program: the compiled chunk program (``Batches.compile``).
      inputs: (model, truth, state, params) of ``batches.inputs_of(eps[:batches.slots])``.
      on_ended: ``on_ended(eps, slots, state, poses)`` for the episodes (k,) that ended in a
        chunk, with their slots (k,), the batch state before those slots are refilled and their
        poses (k, T' + 1, 3) from the start to the chunk's end (a shorter one padded with its
        last pose).
      on_chunk: ``on_chunk(state, active)`` after each chunk, ``active`` (slots,) bool the
        slots whose episodes run on (the state and slots before the refill).
    Returns:
      {"chunks": chunks run, "admitted": episodes reset into freed slots, "prefetched": those
      of them whose inputs were on the device before their chunk ended (``Batches.prefetch``),
      "host_s": seconds from each chunk's results reaching the host to the next chunk's
      launch, summed (reading ``done``, admission: the device waits for the host then)}.
    """
    model, tr, s, params = inputs
    eps = np.asarray(eps)
    held = np.full(batches.slots, -1)  # the slot's episode, -1 when it holds none
    held[: min(eps.size, batches.slots)] = eps[: batches.slots]
    queued = list(eps[batches.slots:])
    origin = np.array(s.pose)  # (slots, 3) each slot's episode's start pose
    start = np.asarray(batches.start)
    first = np.zeros(batches.slots, int)  # each slot's episode's first chunk
    pieces, base = [], 0  # the chunks' poses (slots, chunk_steps, 3) from chunk `base` on
    chunks = admitted = 0
    prefetched, host_s = batches.prefetched, 0.0
    with concurrent.futures.ThreadPoolExecutor(1) as worker:
        running = worker.submit(program, model, tr, s, params)
        while running is not None:
            s, p = running.result()
            ready = time.perf_counter()
            pieces.append(np.asarray(p))
            chunks += 1
            ended = np.flatnonzero((held >= 0) & np.asarray(s.done))
            # what the ended episodes' hand-over needs, taken before their slots are refilled
            done_eps, done_first, done_origin = held[ended], first[ended], origin[ended]
            done_pieces, done_base = pieces, base
            held[ended] = -1
            active, ended_state = held >= 0, s
            free = np.flatnonzero(held < 0)[: len(queued)]
            if free.size:
                new, queued = np.asarray(queued[: free.size]), queued[free.size:]
                model, tr, s, params = batches.admit(model, tr, s, params, free, new)
                held[free] = new
                origin[free] = start[new]
                first[free] = chunks
                admitted += free.size
            running = None
            if (held >= 0).any():
                running = worker.submit(program, model, tr, s, params)
                host_s += time.perf_counter() - ready
                keep = first[held >= 0].min()  # poses no running episode needs any more go
                pieces, base = pieces[keep - base:], keep
            # while the next chunk runs:
            batches.prefetch(queued)
            if ended.size:
                on_ended(done_eps, ended, ended_state,
                         _paths(done_origin, done_first, ended, done_pieces, done_base, chunks))
            if on_chunk is not None:
                on_chunk(ended_state, active)
    return dict(chunks=chunks, admitted=admitted, prefetched=batches.prefetched - prefetched,
                host_s=host_s)


def _paths(origin, first, slots, pieces, base: int, chunks: int) -> np.ndarray:
    """(k, T' + 1, 3) poses of k episodes that ended at chunk ``chunks``' end, from their start
    poses ``origin`` (k, 3), first chunks ``first`` (k,) and slots ``slots`` (k,), out of
    ``pieces`` (the chunks' (slots, chunk_steps, 3) poses from chunk ``base`` on), each shorter
    path padded with its last pose. Episodes that started at the same chunk have paths of one
    length: one gather each."""
    longest = 1 + (chunks - first.min()) * pieces[-1].shape[1]
    paths = np.empty((first.size, longest, 3), np.float32)
    for f in np.unique(first):
        at = np.flatnonzero(first == f)
        rows = slots[at]
        path = np.concatenate([origin[at][:, None]] + [q[rows] for q in pieces[f - base:]], 1)
        paths[at] = np.concatenate(
            [path, np.repeat(path[:, -1:], longest - path.shape[1], 1)], 1)
    return paths


def _sharder(devices):
    """put(tree, axes): ``tree`` on a 1-D mesh of ``devices`` ("episodes"), each leaf (or
    subtree) whose vmap in_axes (``axes``, a prefix tree of 0 / None) is 0 split along its
    leading episode axis, the others (None) replicated."""
    mesh = jax.sharding.Mesh(np.array(devices), ("episodes",))
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("episodes"))
    whole = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def put(tree, axes):
        return jax.tree.map(lambda ax, v: jax.device_put(v, split if ax == 0 else whole),
                            axes, tree, is_leaf=lambda x: x is None)
    return put


def _sharded_chunk(model_axes, lcfg, devices):
    """jit(shard_map(vmap(run_chunk))) over a 1-D mesh of ``devices``: each device runs the
    vmapped chunk on its own episodes (the loop's batched while loops too, with their own trip
    counts), so that the program holds no collective; outputs are split like the state."""
    mesh = jax.sharding.Mesh(np.array(devices), ("episodes",))
    split, whole = jax.sharding.PartitionSpec("episodes"), jax.sharding.PartitionSpec()

    def specs(axes):
        return jax.tree.map(lambda ax: split if ax == 0 else whole, axes,
                            is_leaf=lambda x: x is None)
    params_axes = loop.params_axes(0)
    one = jax.vmap(lambda m, tr, s, pa: loop.run_chunk(m, tr, s, pa, lcfg),
                   in_axes=(model_axes, loop.TRUTH_AXES, 0, params_axes))
    return jax.jit(jax.shard_map(one, mesh=mesh, out_specs=split, check_vma=False, in_specs=(
        specs(model_axes), specs(loop.TRUTH_AXES), split, specs(params_axes))))


class Batches:
    """Episodes ``0:n`` of (truth, start (n, 3), keys (n,), manager (n, ...)) in batches of
    ``size``, each padded to ``slots`` episodes (a multiple of the device count).

    With several local devices (``episode_devices``) every per-episode input is split along
    its episode axis and the shared ones (model constants, network weights, a mesh scene)
    replicated, and the chunk program is a shard_map of the vmapped chunk (``_sharded_chunk``):
    no collectives, not even for the batched while loops' trip counts, so rows equal the
    one-device run's. ``nets``: LoopParams' (PointNav params, FrontierNet variables), None
    where unused. ``external``: stepped from the host (an external VLM), on one device.
    """

    def __init__(self, truth, start, keys, manager, lcfg: loop.LoopConfig, size: int,
                 nets=(None, None), external: bool = False):
        self.truth, self.start, self.keys, self.manager = truth, start, keys, manager
        self.lcfg, self.size, self.nets, self.external = lcfg, size, nets, external
        self.n = start.shape[0]
        self.devices = episode_devices(external)
        self.slots = -(-size // len(self.devices)) * len(self.devices)  # == size on one device
        self._put = _sharder(self.devices) if len(self.devices) > 1 else None
        self._world = World.for_houses(truth.house)
        # refills come in blocks of a quarter of the batch: one block holds what a chunk of 10
        # steps ends (~6% of a full batch's episodes, with lengths of ~165 steps); one of 50
        # steps ends about a third early on, in two blocks
        self.refill_rows = -(-self.slots // 4)
        self.axes = self._reset = self._chunk = self._admit = None
        self._ahead, self.prefetched = None, 0

    def inputs(self, lo: int):
        """(hi, model, truth, state, params) of the batch of episodes lo:hi, reset and placed
        as the chunk program takes them (sharded before the first compile: shardings are part
        of the programs' keys; an external-VLM batch committed to its device). A short last
        batch's spare slots hold copies of its last episode, marked done (they cost no steps)."""
        hi = min(lo + self.size, self.n)
        return (hi,) + self.inputs_of(np.arange(lo, hi))

    def inputs_of(self, eps):
        """(model, truth, state, params) of a batch whose first slots hold episodes ``eps``
        (k <= slots indices), its spare slots done."""
        eps = np.asarray(eps)

        def part(tree):
            return take_rows(tree, eps, self.slots)
        tr = part(self.truth)
        model, axes = self._world.batched_model(tr.house)
        if self._reset is None:  # every batch has the same shapes: one program for all
            self.axes = axes
            self._reset, self._chunk = loop.batched(axes, self.lcfg, params_axis=0)
            if self._put is not None:
                self._chunk = _sharded_chunk(axes, self.lcfg, self.devices)
        params = loop.LoopParams(part(self.manager), *self.nets)
        start, keys = part(self.start), part(self.keys)
        spare = jnp.arange(self.slots) >= eps.size
        if self._put is None:
            s = self._reset(tr, jnp.asarray(start), keys)
            s = s.replace(done=s.done | spare)
        else:
            put = self._put
            model, tr = put(model, axes), put(tr, loop.TRUTH_AXES)
            params = put(params, loop.params_axes(0))
            s = self._reset(tr, put(start, 0), put(keys, 0))
            s = put(s.replace(done=s.done | put(spare, 0)), 0)
        if self.external:
            model, tr, s, params = jax.device_put((model, tr, s, params), self.devices[0])
        return model, tr, s, params

    def admit(self, model, tr, s, params, slots, eps):
        """The batch with episodes ``eps`` (k,) reset into its slots ``slots`` (k,), the other
        slots as they were: (model, truth, state, params). On the device, in blocks of
        ``refill_rows`` slots (one compiled program)."""
        program = self.compile_admit(model, tr, s, params)
        for i in range(0, len(eps), self.refill_rows):
            fields, trs, state, manager = program(*self._admit_args(
                model, tr, s, params, slots[i:i + self.refill_rows], eps[i:i + self.refill_rows]))
            if self._put is not None:
                put = self._put
                fields, trs = put(fields, 0), put(trs, loop.TRUTH_AXES.replace(mesh=None))
                state, manager = put(state, 0), put(manager, 0)
            model = model.tree_replace(fields)
            tr, s = trs.replace(mesh=tr.mesh), state
            params = params.replace(manager=manager)
        return model, tr, s, params

    def prefetch(self, queue):
        """Gathers the next admission block's inputs (the first ``refill_rows`` episodes of
        ``queue``, the run order's next) and starts their transfer, so that both overlap the
        chunk the device is running instead of following it: a block's truth is ~150 KB an
        episode (a quarter of 4,096 slots: 150 MB). The block that admits a prefix of them
        uses them (``_admit_args``); a chunk that admitted none keeps them for the next. On one
        device only: a sharded admit places its own."""
        eps = np.asarray(queue[: self.refill_rows], int)
        if self._ahead is not None and np.array_equal(self._ahead[0], eps):
            return
        self._ahead = None
        if self._put is None and not self.external and eps.size:
            self._ahead = eps, jax.device_put(self._new_rows(eps))

    def _new_rows(self, eps) -> tuple:
        """(truth, start, keys, manager) of episodes ``eps``, padded to ``refill_rows``."""
        def part(tree):
            return take_rows(tree, eps, self.refill_rows)
        return (part(self.truth).replace(mesh=None), part(self.start), part(self.keys),
                part(self.manager))

    def _admit_args(self, model, tr, s, params, slots, eps) -> tuple:
        """``_admit``'s inputs for up to ``refill_rows`` (slot, episode) pairs."""
        eps = np.asarray(eps, int)
        at = np.full(self.refill_rows, self.slots, np.int32)  # beyond the batch: dropped
        at[:eps.size] = slots
        ahead = self._ahead
        if ahead is not None and eps.size <= ahead[0].size and (ahead[0][:eps.size] == eps).all():
            new, self._ahead = ahead[1], None  # its rows past eps are dropped with theirs
            self.prefetched += eps.size
        else:
            new = self._new_rows(eps)
        return ({f: getattr(model, f) for f in HOUSE_FIELDS},
                tr.replace(mesh=None), s, params.manager, jnp.asarray(at)) + new

    def compile_admit(self, model, tr, s, params, ahead: bool = False):
        """``admit``'s program for inputs shaped like ``inputs_of``'s, compiled once (a run
        compiles it beside the chunk program; otherwise ``admit``'s first call does).
        ``ahead``: see ``program_cache.compile``."""
        if self._admit is None:
            args = self._admit_args(model, tr, s, params, slots=[self.slots], eps=[0])
            static = ("admit", self.lcfg, jax.tree.flatten(self.axes, is_leaf=lambda x: x is None))
            self._admit = program_cache.compile(
                functools.partial(_admit, self._world, self.lcfg), args, args[:4], static,
                enabled=None if self._put is None else False, ahead=ahead)
        return self._admit

    def compile(self, model, tr, s, params, ahead: bool = False):
        """(chunk program, its memory plan per device) for inputs shaped like ``inputs``'.
        On one device its trace comes from ``program_cache`` (the chunk returns (state, poses);
        the key holds the loop config and the model's axes, what the program closes over).
        ``ahead``: see ``program_cache.compile``."""
        if self._put is None:
            static = (self.lcfg, jax.tree.flatten(self.axes, is_leaf=lambda x: x is None))
            program = program_cache.compile(self._chunk, (model, tr, s, params), (s, 0), static,
                                            ahead=ahead)
            return program, program_memory(program, self.slots)
        program = self._chunk.lower(model, tr, s, params).compile()
        memory = program_memory(program, self.slots // len(self.devices))
        put = self._put

        def call(model, tr, s, params):  # a call's output state may come back laid out otherwise
            return program(model, tr, put(s, 0), params)
        return call, memory
