"""experiments.eval.program_cache: a program's trace is written once and read back by a later
compile (the function is not traced again), with outputs bitwise those of plain jit; another
static key or input shape is another entry; a torn entry is replaced; what cannot be exported
compiles directly; the output tree is checked; entries past MAX_ENTRIES go, oldest first;
static arrays in a treedef (as mjx keeps its model's) are keyed by content, not address."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from experiments.eval import program_cache as pc
@struct.dataclass
class State:
    x: jax.Array
    count: jax.Array
    note: str = struct.field(pytree_node=False, default="static")


def make_fn(traces: list):
    """A fresh function object each time (a later process's), counting its traces."""
    def fn(s: State, w, unused):
        traces.append(1)
        y = jnp.tanh(s.x @ w) + jnp.cumsum(s.x, axis=0)
        return s.replace(x=y, count=s.count + 1), y.sum()
    return fn


def inputs(n=4):
    rng = np.random.default_rng(0)
    s = State(x=jnp.asarray(rng.normal(size=(n, 3)), jnp.float32), count=jnp.int32(0))
    return s, jnp.asarray(rng.normal(size=(3, 3)), jnp.float32), None


def entries(d):
    return sorted(n for n in os.listdir(d) if n.endswith(".jaxexport")) if os.path.isdir(d) else []


def test_written_once_then_read_without_tracing(tmp_path):
    args = inputs()
    want = jax.jit(make_fn([]))(*args)
    first, again = [], []
    p1 = pc.compile(make_fn(first), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert len(entries(tmp_path)) == 1 and first
    p2 = pc.compile(make_fn(again), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert not again  # read back: no trace
    for p in (p1, p2):
        got = p(*args)
        assert isinstance(got[0], State) and got[0].note == "static"
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert p2.memory_analysis() is not None and "tanh" in p2.as_text()
    # another static key or input shape: another entry, traced again
    pc.compile(make_fn(again), args, (args[0], 0), "other", enabled=True, directory=tmp_path)
    pc.compile(make_fn(again), inputs(5), (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert len(entries(tmp_path)) == 3 and len(again) == 2


def test_a_torn_entry_is_replaced(tmp_path):
    args = inputs()
    pc.compile(make_fn([]), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    (name,) = entries(tmp_path)
    (tmp_path / name).write_bytes(b"torn")
    traces = []
    with pytest.warns(UserWarning, match="unreadable program cache entry"):
        p = pc.compile(make_fn(traces), args, (args[0], 0), "k", enabled=True,
                       directory=tmp_path)
    assert traces and (tmp_path / name).stat().st_size > 4
    np.testing.assert_array_equal(np.asarray(p(*args)[1]),
                                  np.asarray(jax.jit(make_fn([]))(*args)[1]))


def test_disabled_and_unexportable_compile_directly(tmp_path):
    args = inputs()
    p = pc.compile(make_fn([]), args, (args[0], 0), "k", enabled=False, directory=tmp_path)
    assert not entries(tmp_path) and int(p(*args)[0].count) == 1

    def host(x):  # a host callback cannot be serialised
        return jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape,
                                                                                 x.dtype), x)
    with pytest.warns(UserWarning, match="without the program cache"):
        p = pc.compile(host, (jnp.ones(3),), 0, "k", enabled=True, directory=tmp_path)
    assert not entries(tmp_path) and np.asarray(p(jnp.ones(3))).tolist() == [2.0, 2.0, 2.0]


def test_trees_are_checked(tmp_path):
    args = inputs()
    with pytest.raises(pc.OutputTreeError, match="out_like"):
        pc.compile(make_fn([]), args, (0, 0), "k", enabled=True, directory=tmp_path)
    p = pc.compile(make_fn([]), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    with pytest.raises(ValueError, match="compiled for"):
        p(args[0], args[1], jnp.zeros(2))


def test_oldest_entries_go(tmp_path, monkeypatch):
    monkeypatch.setattr(pc, "MAX_ENTRIES", 2)
    for n in (3, 4, 5):
        args = inputs(n)
        pc.compile(make_fn([]), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert len(entries(tmp_path)) == 2
    traces = []
    args = inputs(5)  # the newest stayed
    pc.compile(make_fn(traces), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert not traces


def test_the_key_covers_the_code_and_the_environment(monkeypatch):
    flat, tree = jax.tree.flatten(inputs())
    base = pc.key(flat, tree, "k")
    assert pc.key(flat, tree, "k") == base and pc.key(flat, tree, "k2") != base
    pc.source_digest.cache_clear()
    # the digest reads the packages' files: dropping one package's gives another key
    monkeypatch.setattr(pc, "SOURCES", pc.SOURCES[:-1])
    assert pc.key(flat, tree, "k") != base
    pc.source_digest.cache_clear()
    monkeypatch.setenv("OFJAX_PROGRAM_CACHE", "0")
    assert not pc.enabled_by_env()


class Wrapped:  # as mjx wraps a model's static NumPy arrays: equal by content, repr by address
    def __init__(self, array):
        self.array = array

    def __eq__(self, other):
        return np.array_equal(self.array, other.array)

    def __hash__(self):
        return hash(self.array.tobytes())


jax.tree_util.register_pytree_node(
    Wrapped, lambda w: ((), w), lambda w, _: w)


def test_static_arrays_are_keyed_by_content(tmp_path):
    a, b, c = (Wrapped(np.arange(4) + d) for d in (0, 0, 1))
    ta, tb, tc = (jax.tree.structure({"model": w, "x": 1.0}) for w in (a, b, c))
    assert str(ta) != str(tb)  # addresses
    assert pc.stable_text(ta) == pc.stable_text(tb) != pc.stable_text(tc)

    class Opaque:
        pass
    with pytest.raises(pc.UnstableKey):
        pc.stable_text(Opaque())
    args = inputs()
    with pytest.warns(UserWarning, match="no stable key"):
        p = pc.compile(make_fn([]), args, (args[0], 0), Opaque(), enabled=True,
                       directory=tmp_path)
    assert not entries(tmp_path) and int(p(*args)[0].count) == 1


def test_a_program_compiled_ahead_is_handed_over_once(tmp_path):
    """The next compile of an entry compiled ahead gets that very program (no trace, no read);
    the one after reads the entry as usual. An ahead compile that failed leaves the next
    compile to do its own."""
    args = inputs()
    ahead = pc.compile(make_fn([]), args, (args[0], 0), "k", enabled=True, directory=tmp_path,
                       ahead=True)
    again = []
    taken = pc.compile(make_fn(again), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert taken is ahead and not again
    read = pc.compile(make_fn(again), args, (args[0], 0), "k", enabled=True, directory=tmp_path)
    assert read is not ahead and not again and pc._AHEAD == {}
    with pytest.raises(pc.OutputTreeError):  # a failing ahead compile (a wrong out_like)
        pc.compile(make_fn([]), args, (0, 0), "other", enabled=True, directory=tmp_path,
                   ahead=True)
    traces = []
    p = pc.compile(make_fn(traces), args, (args[0], 0), "other", enabled=True,
                   directory=tmp_path)
    assert traces and pc._AHEAD == {}
    np.testing.assert_array_equal(np.asarray(p(*args)[1]), np.asarray(ahead(*args)[1]))
