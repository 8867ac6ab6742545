"""Compiled programs whose tracing is kept on disk (``jax.export``), so that a process running
a program an earlier process ran skips tracing and lowering it.

Tracing and lowering the episode loop's chunk program takes seconds in every process (the
compile call of the default 16-episode job: 4.5-4.7 s with XLA's cache warm, 0.8 s reading the
export instead, on the 2-core CPU; BENCHMARKS.md), and XLA's persistent cache
(``cli.compile_cache_dir``) only skips the compile after it. Here the StableHLO of a first
trace is written to $XDG_CACHE_HOME/ofjax/programs (~/.cache/ofjax/programs;
``OFJAX_PROGRAM_CACHE=0`` turns this off) and later processes lower that instead.

An entry's key is a SHA-256 over everything a trace can depend on: the source and data files of
the packages the programs are built from (``SOURCES``), the versions of the libraries they
trace through, the backend, jax's flags that change tracing, the caller's static key (the
configs closed over), and the flattened inputs' tree, shapes and dtypes. Any change makes a new
key, so an entry is never read for a program it was not made from. A patched function (a test's
monkeypatch) is not seen by the key: code that must trace again passes ``enabled=False``.

The inputs are flattened (only arrays cross the export), and the caller names the output's
tree (``out_like``): pytrees of library types need not be registered for serialisation. What
cannot be exported (a backend whose custom calls have no stability guarantee, say) is compiled
directly instead, with a warning.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import importlib.metadata
import importlib.util
import os
import tempfile
import threading
import warnings
from typing import Any

import jax
import numpy as np
from jax import export

SOURCES = ("experiments", "ofjax", "policies", "sims", "sparse_batch", "weightio")
LIBRARIES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "numpy", "optax")
MAX_ENTRIES = 256  # oldest entries go first beyond this


def cache_dir() -> str:
    """$XDG_CACHE_HOME/ofjax/programs, or ~/.cache/ofjax/programs."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "ofjax", "programs")


def enabled_by_env() -> bool:
    return os.environ.get("OFJAX_PROGRAM_CACHE", "1") != "0"


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 over the names and contents of SOURCES' .py, .json and .toml files."""
    h = hashlib.sha256()
    for package in SOURCES:
        # where the package is, as the import system finds it (a checkout or an installation)
        top = importlib.util.find_spec(package).submodule_search_locations[0]
        root = os.path.dirname(top)
        for base, dirs, files in os.walk(top):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            for name in sorted(files):
                if name.endswith((".py", ".json", ".toml")):
                    path = os.path.join(base, name)
                    h.update(os.path.relpath(path, root).encode() + b"\0")
                    with open(path, "rb") as f:
                        h.update(f.read() + b"\0")
    return h.hexdigest()


def _versions() -> str:
    out = []
    for name in LIBRARIES:
        try:
            out.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{name}=none")
    return ",".join(out)


class UnstableKey(ValueError):
    """Something a key holds would not print the same in every process (an object's address)
    or would hide what it holds (a truncated array)."""


def stable_text(obj) -> str:
    """repr of ``obj`` with its NumPy arrays (also those mjx wraps as static pytree data) by
    content, and a treedef by its node types and static data. A treedef's own str prints such
    arrays as object addresses, which change from process to process, while their contents
    are constants of the trace. UnstableKey where an address remains."""
    if isinstance(obj, jax.tree_util.PyTreeDef):
        data = obj.node_data()
        if data is None:
            return "*"
        kind, aux = data
        children = ",".join(stable_text(c) for c in obj.children())
        return f"{kind.__module__}.{kind.__qualname__}[{stable_text(aux)}]({children})"
    if isinstance(obj, np.ndarray) or isinstance(getattr(obj, "array", None), np.ndarray):
        a = np.ascontiguousarray(getattr(obj, "array", obj))
        return f"array{a.shape}{a.dtype}:{hashlib.sha256(a.tobytes()).hexdigest()[:16]}"
    if isinstance(obj, (tuple, list)):
        return type(obj).__name__ + "(" + ",".join(stable_text(v) for v in obj) + ")"
    if isinstance(obj, dict):
        return "{" + ",".join(f"{stable_text(k)}:{stable_text(v)}" for k, v in obj.items()) + "}"
    text = repr(obj)
    if " at 0x" in text or "..." in text:  # an address, or a truncated array
        raise UnstableKey(f"no stable key for {text[:200]}")
    return text


def key(flat_args, in_tree, static_key) -> str:
    """The entry name of a program of these inputs under the current code and libraries."""
    device = jax.devices()[0]
    flags = (jax.config.jax_enable_x64, jax.config.jax_default_matmul_precision,
             jax.config.jax_numpy_dtype_promotion)
    parts = [source_digest(), _versions(), device.platform, device.device_kind, repr(flags),
             stable_text(static_key), stable_text(in_tree),
             ";".join(str(jax.typeof(x)) for x in flat_args)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:40]


def _read(path: str):
    try:
        with open(path, "rb") as f:
            return export.deserialize(bytearray(f.read()))
    except FileNotFoundError:
        return None
    except Exception as e:  # a torn or foreign file: trace again and replace it
        warnings.warn(f"ignoring unreadable program cache entry {path}: {e}")
        return None


def _write(path: str, blob: bytes) -> None:
    """Atomic (a reader sees the old file or the whole new one), then the oldest entries past
    MAX_ENTRIES are removed."""
    directory = os.path.dirname(path)
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(blob)
    os.replace(tmp, path)
    entries = []
    for name in os.listdir(directory):
        if name.endswith(".jaxexport"):
            try:
                entries.append((os.path.getmtime(os.path.join(directory, name)), name))
            except FileNotFoundError:  # another process removed it meanwhile
                pass
    for _, name in sorted(entries)[:-MAX_ENTRIES]:
        try:
            os.remove(os.path.join(directory, name))
        except FileNotFoundError:
            pass


class OutputTreeError(ValueError):
    """The traced output's tree is not ``out_like``'s (the caller's mistake, not the export's)."""


@dataclasses.dataclass(frozen=True)
class Program:
    """A compiled program over flattened inputs, called with and returning pytrees."""

    compiled: jax.stages.Compiled
    in_tree: Any
    out_tree: Any

    def __call__(self, *args):
        leaves, tree = jax.tree.flatten(args)
        if tree != self.in_tree:
            raise ValueError(f"inputs of tree {tree}, but the program was compiled for "
                             f"{self.in_tree}")
        return jax.tree.unflatten(self.out_tree, self.compiled(*leaves))

    def as_text(self) -> str:
        return self.compiled.as_text()

    def memory_analysis(self):
        return self.compiled.memory_analysis()


def compile(fn, args: tuple, out_like, static_key, enabled: bool | None = None,
            directory: str | None = None, ahead: bool = False) -> Program:
    """``fn`` (jitted or not) compiled for ``args``, its trace read from or written to the cache.

    Args:
      fn: a function of ``*args`` whose output has the tree of ``out_like``.
      args: the inputs, pytrees of arrays (only their shapes and dtypes matter here).
      out_like: any pytree with the output's structure (its leaves are not read).
      static_key: what ``fn`` closes over that changes its trace (its configs, say): any
        value ``stable_text`` prints the same in every process.
      enabled: None reads ``OFJAX_PROGRAM_CACHE``; False compiles directly.
      ahead: compiled ahead of its use (in another thread, while the inputs are being made):
        the next compile of the same entry in this process returns this program, waiting for
        it if need be, instead of compiling or reading it again.
    Returns:
      A Program: called on inputs of the same tree, shapes and dtypes, it returns the output
      pytree.
    """
    flat, in_tree = jax.tree.flatten(args)
    out_tree = jax.tree.structure(out_like)
    def flat_fn(*leaves):
        out = fn(*jax.tree.unflatten(in_tree, leaves))
        if jax.tree.structure(out) != out_tree:
            raise OutputTreeError(f"the program's output tree {jax.tree.structure(out)} is not "
                                  f"out_like's {out_tree}")
        return jax.tree.leaves(out)

    def program(lowered) -> Program:
        return Program(lowered.compile(), in_tree, out_tree)

    if not (enabled_by_env() if enabled is None else enabled):
        return program(jax.jit(flat_fn).lower(*flat))
    try:
        name = key(flat, in_tree, static_key)
    except UnstableKey as e:
        warnings.warn(f"compiling without the program cache: {e}")
        return program(jax.jit(flat_fn).lower(*flat))
    path = os.path.join(directory or cache_dir(), name + ".jaxexport")
    if ahead:
        made = concurrent.futures.Future()
        with _AHEAD_LOCK:
            _AHEAD[path] = made
        try:
            prog = _compile_cached(flat, flat_fn, path, program)
        except BaseException as e:
            made.set_exception(e)
            raise
        made.set_result(prog)
        return prog
    with _AHEAD_LOCK:
        made = _AHEAD.pop(path, None)
    if made is not None:
        try:
            return made.result()  # waits while the thread still compiles it
        except Exception:  # noqa: BLE001 - its compile failed: compiled here instead
            pass
    return _compile_cached(flat, flat_fn, path, program)


# Programs compiled ahead (``ahead=True``, in a thread: ``runner.compile_ahead``), by entry path,
# each until the first compile of the same entry takes it.
_AHEAD: dict[str, concurrent.futures.Future] = {}
_AHEAD_LOCK = threading.Lock()


def _compile_cached(flat, flat_fn, path: str, program) -> Program:
    """``program`` of the trace in ``path``, or of a new trace written there."""
    exported = _read(path)
    if exported is None:
        try:
            exported = export.export(jax.jit(flat_fn))(*flat)
            blob = exported.serialize()  # needs flatbuffers
        except OutputTreeError:
            raise
        except Exception as e:  # noqa: BLE001 - what cannot be exported compiles directly
            warnings.warn(f"compiling without the program cache: {type(e).__name__}: {e}")
            return program(jax.jit(flat_fn).lower(*flat))
        _write(path, blob)
    return program(jax.jit(exported.call).lower(*flat))
