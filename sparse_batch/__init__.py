"""Per-example control flow whose vmap does the work only for the examples that need it.

Under ``jax.vmap`` a ``lax.cond`` becomes a select (every example pays for the branch) and a
``lax.while_loop`` runs every example until the last one stops. The episode loop is written for
one episode and vmapped over thousands, and two of its steps are sparse across the batch: frontier
detection runs on keyframes only, and the planner's distance field needs many relaxation sweeps
only in the few episodes that just got a new goal. ``cond`` and ``while_loop`` here mean exactly
``lax.cond`` / ``lax.while_loop`` for one example; their batching rules gather the examples that
still need work into a smaller block (the smallest of ``tiers(n)`` rows that holds them all, or
the whole batch in place; ``cond`` can instead take them a fixed ``group`` of rows at a time,
for a per-example function as costly as a network), run the per-example function vmapped over
that block, and scatter the results back. Every example is computed by the per-example
function on its own operands, so what else is in the batch changes nothing but float
rounding: XLA may sum a block's rows in another order than the whole batch's (1 ulp seen in
tests/test_sparse_batch.py; the episode loop's results were identical to the dense loop's,
tests/test_refill.py).

Operands must be passed explicitly (the functions may close over constants, not over traced
values): the batching rule needs to know which inputs are per example.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def tiers(n: int, levels: int = 3, ratio: int = 8) -> tuple[int, ...]:
    """Block sizes for a batch of ``n``: the whole batch, then 1/ratio, 1/ratio^2, ... of it
    (``levels`` sizes at most, distinct, at least one row), largest first. Each is one more copy
    of the per-example function in the compiled program; a block holds at most ``ratio`` times
    the rows that need work (down to the smallest block)."""
    if ratio < 2:
        raise ValueError(f"ratio must be >= 2, got {ratio}")
    return tuple(sorted({-(-n // ratio ** k) for k in range(levels)}, reverse=True))


def _tier_index(count, sizes):
    """Index into ``sizes`` (descending) of the smallest block holding ``count`` rows."""
    return jnp.sum(jnp.asarray(sizes[1:]) >= count).astype(jnp.int32)


# Named scopes: experiments/bench/profile_loop.py reports the block moves apart from the work.
@jax.named_scope("sparse_gather")
def _gather(tree, batched, rows):
    return jax.tree.map(lambda x, b: x[rows] if b else x, tree, batched)


@jax.named_scope("sparse_scatter")
def _scatter(tree, idx, new):
    return jax.tree.map(lambda a, b: a.at[idx].set(b, mode="drop"), tree, new)


def _block_rows(todo, size):
    """(idx (size,), rows (size,)): the first ``size`` rows with ``todo`` set (idx = n past
    them, so a scatter drops them) and the same indices clipped into range for gathering."""
    n = todo.shape[0]
    idx = jnp.nonzero(todo, size=size, fill_value=n)[0]
    return idx, jnp.minimum(idx, n - 1)


def _broadcast(tree, batched, n):
    return jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (n,) + jnp.shape(x)),
                        tree, batched)


def cond(pred, fn: Callable, *operands, otherwise=None, min_batch: int = 1, levels: int = 2,
         ratio: int = 8, group: int = 0):
    """``fn(*operands)`` where ``pred``, else ``otherwise``.

    ``otherwise``: a pytree of ``fn``'s output structure, shapes and dtypes (an example's old
    state, say); None means zeros. For one example this is ``lax.cond(pred, fn, lambda *_:
    otherwise, *operands)``. Under vmap, ``fn`` runs on the examples whose ``pred`` is set only
    (none: it does not run at all), in the smallest block of ``tiers(n, levels, ratio)`` rows that
    holds them, whose results are scattered into ``otherwise`` (no second pass to keep the
    other examples' values). ``group`` > 0 instead runs them ``group`` at a time, in a loop of
    ceil(count / group) blocks: one copy of ``fn`` in the program, and work that follows the
    count to within one block, for an ``fn`` whose cost per row is large against the cost of
    a loop iteration (a network). A batch of fewer than ``min_batch`` is the plain
    ``lax.cond`` under vmap (``fn`` on every example): a smaller program to compile where
    little is saved, and the reference path of benchmarks (``min_batch`` beyond any batch).
    """
    fn = jax.jit(fn)  # traced once per example shape; each block size batches that jaxpr
    if otherwise is None:
        otherwise = _zeros_of(fn, *operands)

    def dense(pred, other, *ops):
        return jax.lax.cond(pred, lambda o, *a: fn(*a), lambda o, *a: o, other, *ops)

    f = jax.custom_batching.custom_vmap(dense)

    @f.def_vmap
    def rule(n, in_batched, pred, other, *ops):
        batched = tuple(in_batched[2:])
        axes = jax.tree.map(lambda b: 0 if b else None, batched)
        o_axes = jax.tree.map(lambda b: 0 if b else None, in_batched[1])
        if n < min_batch:
            out = jax.vmap(dense, in_axes=(0 if in_batched[0] else None, o_axes, *axes),
                           axis_size=n)(pred, other, *ops)
            return out, jax.tree.map(lambda _: True, out)
        pred = pred if in_batched[0] else jnp.broadcast_to(pred, (n,))
        other = _broadcast(other, in_batched[1], n)
        if group > 0:
            out = _in_groups(pred, fn, other, ops, batched, axes, min(group, n))
            return out, jax.tree.map(lambda _: True, out)
        sizes = tiers(n, levels, ratio)

        def block(size):
            if size == n:
                def whole(_):
                    out = jax.vmap(fn, in_axes=tuple(axes), axis_size=n)(*ops)
                    return jax.tree.map(lambda o, z: jnp.where(
                        pred.reshape((n,) + (1,) * (o.ndim - 1)), o, z), out, other)
                return whole

            def part(_):
                idx, rows = _block_rows(pred, size)
                sub = _gather(ops, batched, rows)
                out = jax.vmap(fn, in_axes=tuple(axes), axis_size=size)(*sub)
                return _scatter(other, idx, out)
            return part

        count = pred.sum()
        branches = [lambda _: other] + [block(s) for s in sizes]
        index = jnp.where(count == 0, 0, 1 + _tier_index(count, sizes))
        out = jax.lax.switch(index, branches, None)
        return out, jax.tree.map(lambda _: True, out)

    return f(pred, otherwise, *operands)


def _in_groups(pred, fn, other, ops, batched, axes, size):
    """``cond``'s batching by consecutive blocks of ``size`` rows that need work."""
    n = pred.shape[0]
    idx, _ = _block_rows(pred, -(-n // size) * size)

    def block(i, out):
        ix = jax.lax.dynamic_slice(idx, (i * size,), (size,))
        sub = _gather(ops, batched, jnp.minimum(ix, n - 1))
        return _scatter(out, ix, jax.vmap(fn, in_axes=tuple(axes), axis_size=size)(*sub))
    return jax.lax.fori_loop(0, -(-pred.sum() // size), block, other)


def _zeros_of(fn, *ops):
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *ops))


def while_loop(cond_fun: Callable, body_fun: Callable, init_val, consts=(),
               min_batch: int = 1, levels: int = 3, ratio: int = 8):
    """``lax.while_loop(lambda v: cond_fun(consts, v), lambda v: body_fun(consts, v), init_val)``.

    ``consts``: per-example (or shared) inputs the loop reads but does not change. Under vmap
    each iteration steps only the examples still running, gathered into the smallest block of
    ``tiers(n, levels, ratio)`` that holds them (once per block size: a loop per size); the
    loop ends when the last example stops. A batch
    of fewer than ``min_batch`` runs the plain ``lax.while_loop`` under vmap (every example
    until the last stops), as in ``cond``.
    """
    cond_fun, body_fun = jax.jit(cond_fun), jax.jit(body_fun)  # as in ``cond``

    def dense(consts, val):
        return jax.lax.while_loop(lambda v: cond_fun(consts, v),
                                  lambda v: body_fun(consts, v), val)

    f = jax.custom_batching.custom_vmap(dense)

    @f.def_vmap
    def rule(n, in_batched, consts, val):
        c_batched, v_batched = in_batched
        val = _broadcast(val, v_batched, n)
        c_axes = jax.tree.map(lambda b: 0 if b else None, c_batched)
        if n < min_batch:
            out = jax.vmap(dense, in_axes=(c_axes, 0), axis_size=n)(consts, val)
            return out, jax.tree.map(lambda _: True, out)
        vcond = jax.vmap(cond_fun, in_axes=(c_axes, 0))
        vbody = jax.vmap(body_fun, in_axes=(c_axes, 0))
        sizes = tiers(n, levels, ratio)
        v_batched = jax.tree.map(lambda _: True, val)

        def level(k, c, v, active):
            # Block sizes[k] steps while more examples run than sizes[k + 1] holds; then the
            # running ones move to a block of that size, once: the block stays the loop's
            # carry (no gather, scatter or copy of the whole batch per iteration), and
            # examples that stop inside it keep their values.
            rest = sizes[k + 1] if k + 1 < len(sizes) else 0

            def body(carry):
                v, active = carry
                new = jax.tree.map(lambda a, b: jnp.where(
                    active.reshape(active.shape + (1,) * (a.ndim - 1)), a, b), vbody(c, v), v)
                return new, active & vcond(c, new)
            v, active = jax.lax.while_loop(lambda cr: cr[1].sum() > rest, body, (v, active))
            if not rest:
                return v, active

            def smaller(v, active):
                idx, rows = _block_rows(active, rest)
                inner, inner_active = level(k + 1, _gather(c, c_batched, rows),
                                            _gather(v, v_batched, rows), idx < active.shape[0])
                return _scatter(v, idx, inner), active.at[idx].set(inner_active, mode="drop")
            # most calls end in the whole batch, with no rows to move
            return jax.lax.cond(active.any(), smaller, lambda v, a: (v, a), v, active)

        out, _ = level(0, consts, val, vcond(consts, val))
        return out, jax.tree.map(lambda _: True, out)

    return f(consts, init_val)
