"""Generated episodes kept on disk between runs (the part habitat's episode dataset files play).

A split's episodes are a pure function of (split, seed, house indices, EpisodeConfig) and of
the simulator's code, and generating them (house layouts, navigation grids, view points, one
geodesic goal field per episode) is most of a run's set-up: 0.5-0.7 s per episode on a
2-core CPU. A repeated run, a sweep's later processes and a resumed run read them back instead.

Entries are keyed by a SHA-256 of those arguments, of every source file of ``sims`` (its
``*.py`` and data files) and of the numpy and jax versions, so an edit to the simulator or an
upgrade never reads episodes an older version made. Entries are zlib-compressed pickles of the
Episodes' fields, their bool arrays (the view-point masks, 70% of the bytes) bit-packed first:
inflating is what reading costs (2,000 hm3d-like episodes: 56 MB on disk, 970 MB unpacked), and
packing cuts those bytes 8x for the masks. An entry is written whole (a temporary file renamed
into place), so processes side by side can share the directory; one that cannot be read is made
again and replaced.

The directory is $OFJAX_EPISODE_CACHE if set (empty: no cache), else
$XDG_CACHE_HOME/ofjax/episodes (~/.cache/ofjax/episodes).
"""
from __future__ import annotations

import functools
import hashlib
import os
import pickle
import tempfile
import zlib

import jax
import numpy as np

from sims import episodes as ep_lib

ENV = "OFJAX_EPISODE_CACHE"
_SIMS = os.path.dirname(os.path.abspath(__file__))


def cache_dir() -> str:
    """The cache directory, "" for none (see the module docstring)."""
    explicit = os.environ.get(ENV)
    if explicit is not None:
        return os.path.expanduser(explicit)
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "ofjax", "episodes")


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 over the sims package's source and data files (names and contents)."""
    h = hashlib.sha256()
    for base, dirs, files in os.walk(_SIMS):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")  # a fixed order, top-down
        for name in sorted(files):
            if name.endswith((".py", ".json")):
                path = os.path.join(base, name)
                h.update(os.path.relpath(path, _SIMS).encode() + b"\0")
                with open(path, "rb") as f:
                    h.update(f.read() + b"\0")
    return h.hexdigest()


def key(split: str, seed: int, house_indices, cfg: ep_lib.EpisodeConfig) -> str:
    """The entry name of these arguments under the current code."""
    args = repr((np.__version__, jax.__version__, split, int(seed),
                 [int(k) for k in house_indices], cfg))
    return hashlib.sha256((code_digest() + args).encode()).hexdigest()[:32]


def make_episodes(split: str, seed: int, house_indices,
                  cfg: ep_lib.EpisodeConfig = ep_lib.EpisodeConfig(),
                  directory: str | None = None) -> ep_lib.Episodes:
    """``sims.episodes.make_episodes`` through the cache in ``directory`` (default
    ``cache_dir()``; "" generates every time)."""
    directory = cache_dir() if directory is None else directory
    if not directory:
        return ep_lib.make_episodes(split, seed, house_indices, cfg)
    path = os.path.join(directory, key(split, seed, house_indices, cfg) + ".episodes")
    try:
        with open(path, "rb") as f:
            return _unpack(pickle.loads(zlib.decompress(f.read())))
    except (OSError, zlib.error, pickle.UnpicklingError, EOFError, AttributeError, ValueError,
            TypeError, KeyError):
        pass  # none yet, or a damaged entry: made (again) below
    eps = ep_lib.make_episodes(split, seed, house_indices, cfg)
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            # level 1: nearly the best ratio here, at a tenth of a second per 64 episodes
            f.write(zlib.compress(pickle.dumps(_pack(eps), protocol=pickle.HIGHEST_PROTOCOL), 1))
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return eps


def _pack(eps: ep_lib.Episodes) -> dict:
    """The fields of ``eps``, each bool array as ("bits", shape, np.packbits of it)."""
    return {k: ("bits", v.shape, np.packbits(v, axis=None))
            if isinstance(v, np.ndarray) and v.dtype == bool else v
            for k, v in vars(eps).items()}


def _unpack(fields: dict) -> ep_lib.Episodes:
    """``_pack``'s inverse (TypeError for what ``_pack`` did not make)."""
    def unpack(v):
        if isinstance(v, tuple) and len(v) == 3 and v[0] == "bits":
            shape, bits = v[1], v[2]
            return np.unpackbits(bits, count=int(np.prod(shape))).reshape(shape).view(bool)
        return v
    return ep_lib.Episodes(**{k: unpack(v) for k, v in fields.items()})
