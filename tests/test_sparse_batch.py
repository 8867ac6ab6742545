"""sparse_batch.cond / while_loop against lax.cond / lax.while_loop, vmapped, on random inputs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sparse_batch as sb


def branch(x, w):
    """A branch with a reduction, a shared operand ``w`` and a pytree output."""
    return {"y": jnp.tanh(x @ w), "s": (x ** 2).sum(), "i": jnp.argmax(x).astype(jnp.int32)}


def assert_same(ours, ref):
    """Equal pytrees; floats to rounding (XLA may sum a block of rows in another order than the
    whole batch), integers exactly."""
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        if jnp.issubdtype(b.dtype, jnp.floating):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(a, b)


def block_spy():
    """(spy, seen): ``spy(x)`` is x, and appends to ``seen`` the shape of each block the
    vmapped branch that calls it runs on."""
    seen = []

    def spy(x):
        return jax.pure_callback(lambda a: (seen.append(a.shape), a)[1], x, x,
                                 vmap_method="broadcast_all")
    return spy, seen


def lax_cond(pred, x, w):
    zeros = jax.tree.map(jnp.zeros_like, branch(x, w))
    return jax.lax.cond(pred, branch, lambda x, w: zeros, x, w)


@pytest.mark.parametrize("n, count", [(50, 0), (50, 1), (50, 5), (50, 7), (50, 20), (50, 30),
                                      (50, 50), (1, 1), (3, 2)])
@pytest.mark.parametrize("levels, ratio", [(2, 8), (3, 2)])
def test_cond_matches_lax(n, count, levels, ratio):
    """Counts that land in every block size (7 and 50 with ratio 8; 13, 25 and 50 with
    ratio 2) and in none (0)."""
    rng = np.random.default_rng(n + count)
    x = jnp.asarray(rng.normal(size=(n, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)
    pred = jnp.asarray(rng.permutation(np.arange(n) < count))
    assert sb.tiers(50, levels, ratio) == ((50, 7) if ratio == 8 else (50, 25, 13))
    ours = jax.jit(jax.vmap(lambda p, x: sb.cond(p, branch, x, w, levels=levels, ratio=ratio)))(
        pred, x)
    ref = jax.jit(jax.vmap(lambda p, x: lax_cond(p, x, w)))(pred, x)
    assert_same(ours, ref)
    # one example, and an unbatched predicate
    one = sb.cond(pred[0], branch, x[0], w)
    assert_same(one, jax.tree.map(lambda v: v[0], ref))
    same = jax.vmap(lambda x: sb.cond(True, branch, x, w))(x)
    np.testing.assert_array_equal(same["y"], jax.vmap(lambda x: branch(x, w))(x)["y"])


@pytest.mark.parametrize("n, count", [(50, 0), (50, 3), (50, 30), (50, 50), (3, 2)])
def test_cond_otherwise_matches_lax(n, count):
    """``otherwise`` (each row's old value, batched, or one shared value) where pred is False:
    through the zero, block and whole-batch branches alike."""
    rng = np.random.default_rng(100 + n + count)
    x = jnp.asarray(rng.normal(size=(n, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)
    old = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape), a.dtype),
                       jax.vmap(lambda x: branch(x, w))(x))
    pred = jnp.asarray(rng.permutation(np.arange(n) < count))
    ours = jax.jit(jax.vmap(lambda p, x, o: sb.cond(p, branch, x, w, otherwise=o)))(pred, x, old)
    ref = jax.vmap(lambda p, x, o: jax.lax.cond(p, branch, lambda x, w: o, x, w))(pred, x, old)
    assert_same(ours, ref)
    shared = jax.tree.map(lambda a: a[0], old)
    ours = jax.vmap(lambda p, x: sb.cond(p, branch, x, w, otherwise=shared))(pred, x)
    ref = jax.vmap(lambda p, x: jax.lax.cond(p, branch, lambda x, w: shared, x, w))(pred, x)
    assert_same(ours, ref)


def test_cond_runs_branch_only_on_selected_rows():
    """The branch sees a block of the selected rows (1/8 of the batch here), not the batch."""
    spy, seen = block_spy()

    x = jnp.arange(64.0)
    pred = jnp.arange(64) % 16 == 0  # 4 of 64 rows: the 8-row block
    out = jax.vmap(lambda p, x: sb.cond(p, lambda x: spy(x) * 2.0, x))(pred, x)
    np.testing.assert_array_equal(out, jnp.where(pred, 2 * x, 0.0))
    assert (8,) in seen and (64,) not in seen
    seen.clear()
    jax.vmap(lambda p, x: sb.cond(p, lambda x: spy(x) * 2.0, x))(jnp.zeros(64, bool), x)
    assert not seen  # no row selected: the branch does not run


@pytest.mark.parametrize("n, count", [(50, 0), (50, 1), (50, 16), (50, 17), (50, 50), (3, 2)])
@pytest.mark.parametrize("group", [16, 7, 64])
def test_cond_in_groups_matches_lax(n, count, group):
    """Groups that divide the count, leave a part-filled last block, or exceed the batch; with
    each row's old value where pred is False."""
    rng = np.random.default_rng(200 + n + count + group)
    x = jnp.asarray(rng.normal(size=(n, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)
    old = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape), a.dtype),
                       jax.vmap(lambda x: branch(x, w))(x))
    pred = jnp.asarray(rng.permutation(np.arange(n) < count))
    ours = jax.jit(jax.vmap(lambda p, x, o: sb.cond(p, branch, x, w, otherwise=o,
                                                    group=group)))(pred, x, old)
    ref = jax.vmap(lambda p, x, o: jax.lax.cond(p, branch, lambda x, w: o, x, w))(pred, x, old)
    assert_same(ours, ref)


def test_cond_in_groups_work_follows_the_count():
    """ceil(count / group) blocks of ``group`` rows, whatever the batch."""
    spy, seen = block_spy()

    x = jnp.arange(64.0)
    for count, blocks in [(0, 0), (1, 1), (8, 1), (9, 2), (64, 8)]:
        seen.clear()
        pred = jnp.asarray(np.random.default_rng(count).permutation(np.arange(64) < count))
        out = jax.vmap(lambda p, x: sb.cond(p, lambda x: spy(x) * 2.0, x, group=8))(pred, x)
        np.testing.assert_array_equal(out, jnp.where(pred, 2 * x, 0.0))
        assert seen == [(8,)] * blocks, (count, seen)


def test_cond_nested_vmap():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(4, 9, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)
    pred = jnp.asarray(rng.random((4, 9)) < 0.3)
    ours = jax.vmap(jax.vmap(lambda p, x: sb.cond(p, branch, x, w)))(pred, x)
    ref = jax.vmap(jax.vmap(lambda p, x: lax_cond(p, x, w)))(pred, x)
    assert_same(ours, ref)


def collatz_cond(limit, v):
    x, steps = v
    return (x != 1) & (steps < limit)


def collatz_body(limit, v):
    x, steps = v
    return jnp.where(x % 2 == 0, x // 2, 3 * x + 1), steps + 1


@pytest.mark.parametrize("n, levels, ratio", [(1, 3, 8), (7, 3, 8), (200, 3, 8), (200, 6, 2)])
def test_while_loop_matches_lax(n, levels, ratio):
    """Per-example trip counts from 0 to ~120, a per-example and a shared constant; blocks of
    1/8 and 1/64 or of six halvings (the planner's)."""
    rng = np.random.default_rng(n)
    x0 = jnp.asarray(rng.integers(1, 500, n), jnp.int32)
    x0 = x0.at[0].set(1)  # an example that never runs
    limits = jnp.asarray(rng.integers(5, 200, n), jnp.int32)

    def ref_one(limit, x):
        return jax.lax.while_loop(lambda v: collatz_cond(limit, v),
                                  lambda v: collatz_body(limit, v), (x, jnp.int32(0)))

    ref = jax.vmap(ref_one)(limits, x0)
    ours = jax.jit(jax.vmap(lambda lim, x: sb.while_loop(
        collatz_cond, collatz_body, (x, jnp.int32(0)), lim, levels=levels, ratio=ratio)))(
        limits, x0)
    for a, b in zip(ours, ref):
        np.testing.assert_array_equal(a, b)
    shared = jax.vmap(lambda x: sb.while_loop(collatz_cond, collatz_body, (x, jnp.int32(0)),
                                              jnp.int32(50)))(x0)
    ref50 = jax.vmap(lambda x: ref_one(jnp.int32(50), x))(x0)
    for a, b in zip(shared, ref50):
        np.testing.assert_array_equal(a, b)
    one = sb.while_loop(collatz_cond, collatz_body, (x0[-1], jnp.int32(0)), limits[-1])
    assert int(one[1]) == int(ref[1][-1])


def test_while_loop_float_state_and_nested_vmap():
    """A float relaxation (like the planner's sweeps), unbatched initial value, nested vmap."""
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.uniform(0.5, 0.99, (3, 40)), jnp.float32)

    def cond_fun(c, v):
        return v[0] > c

    def body_fun(c, v):
        return v[0] * c + 0.01, v[1] + 1

    ours = jax.vmap(jax.vmap(lambda c: sb.while_loop(cond_fun, body_fun,
                                                     (jnp.float32(5.0), 0), c)))(a)
    ref = jax.vmap(jax.vmap(lambda c: jax.lax.while_loop(
        lambda v: cond_fun(c, v), lambda v: body_fun(c, v), (jnp.float32(5.0), 0))))(a)
    for x, y in zip(ours, ref):
        np.testing.assert_array_equal(x, y)


def test_tiers():
    assert sb.tiers(4096) == (4096, 512, 64)
    assert sb.tiers(4096, 2) == (4096, 512)
    assert sb.tiers(16) == (16, 2, 1)
    assert sb.tiers(1) == (1,)
    assert sb.tiers(4096, 3, 2) == (4096, 2048, 1024)
    assert sb.tiers(50, 3, 2) == (50, 25, 13)
    with pytest.raises(ValueError, match="ratio"):
        sb.tiers(8, 2, 1)


def test_min_batch_reference_path():
    """Below min_batch the plain lax path: the same results, the branch on the whole batch."""
    spy, seen = block_spy()

    x = jnp.arange(64.0)
    pred = jnp.arange(64) % 16 == 0
    a = jax.vmap(lambda p, x: sb.cond(p, lambda x: jnp.sin(spy(x)), x))(pred, x)
    assert (8,) in seen and (64,) not in seen
    seen.clear()
    b = jax.vmap(lambda p, x: sb.cond(p, lambda x: jnp.sin(spy(x)), x, min_batch=65))(pred, x)
    assert seen == [(64,)]
    np.testing.assert_array_equal(a, b)
    x0 = jnp.arange(1, 30, dtype=jnp.int32)
    a = jax.vmap(lambda x: sb.while_loop(collatz_cond, collatz_body, (x, 0), 99))(x0)
    b = jax.vmap(lambda x: sb.while_loop(collatz_cond, collatz_body, (x, 0), 99,
                                         min_batch=30))(x0)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
