"""A run's episodes as device batches: sliced, placed on the local devices, one compiled chunk
program for all of them, and a batch stepped to its end.

``ofjax run`` (``runner.run_batches``), the end-to-end benchmark (``bench_run``) and the
episode videos (``episode_video``) build their batches here, so that what is timed and what is
replayed is what a run executes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from experiments import loop, program_cache
from experiments.backends import EpisodeTruth
from sims.world import World


def take_rows(tree, lo, hi, pad_to):
    """Rows lo:hi of every leaf, padded with copies of the last row up to ``pad_to`` rows (so
    the last batch reuses the compiled program). An EpisodeTruth's shared mesh is kept whole."""
    def one(v):
        part = v[lo:hi]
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
        self.axes = self._reset = self._chunk = None

    def inputs(self, lo: int):
        """(hi, model, truth, state, params) of the batch of episodes lo:hi, reset and placed
        as the chunk program takes them (sharded before the first compile: shardings are part
        of the programs' keys; an external-VLM batch committed to its device)."""
        hi = min(lo + self.size, self.n)

        def part(tree):
            return take_rows(tree, lo, hi, self.slots)
        tr = part(self.truth)
        model, axes = self._world.batched_model(tr.house)
        if self._reset is None:  # every batch has the same shapes: one program for all
            self.axes = axes
            self._reset, self._chunk = loop.batched(axes, self.lcfg, params_axis=0)
            if self._put is not None:
                self._chunk = _sharded_chunk(axes, self.lcfg, self.devices)
        params = loop.LoopParams(part(self.manager), *self.nets)
        start, keys = part(self.start), part(self.keys)
        if self._put is None:
            s = self._reset(tr, jnp.asarray(start), keys)
        else:
            put = self._put
            model, tr = put(model, axes), put(tr, loop.TRUTH_AXES)
            params = put(params, loop.params_axes(0))
            s = put(self._reset(tr, put(start, 0), put(keys, 0)), 0)
        if self.external:
            model, tr, s, params = jax.device_put((model, tr, s, params), self.devices[0])
        return hi, model, tr, s, params

    def compile(self, model, tr, s, params):
        """(chunk program, its memory plan per device) for inputs shaped like ``inputs``'.
        On one device its trace comes from ``program_cache`` (the chunk returns (state, poses);
        the key holds the loop config and the model's axes, what the program closes over)."""
        if self._put is None:
            static = (self.lcfg, jax.tree.flatten(self.axes, is_leaf=lambda x: x is None))
            program = program_cache.compile(self._chunk, (model, tr, s, params), (s, 0), static)
            return program, program_memory(program, self.slots)
        program = self._chunk.lower(model, tr, s, params).compile()
        memory = program_memory(program, self.slots // len(self.devices))
        put = self._put

        def call(model, tr, s, params):  # a call's output state may come back laid out otherwise
            return program(model, tr, put(s, 0), params)
        return call, memory
