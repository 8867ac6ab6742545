"""Settings for the whole test session.

Many tests compile the same programs (the episode loop at the tests' small resolutions, in this
process and in the ``ofjax`` subprocesses some tests start). A persistent XLA compilation cache
in a directory of its own for this session lets every compile after the first of a program be
a cache read. Results do not depend on it: the cache is keyed by the program, the compile
options and the jax / XLA versions, and the directory is new for every session.
"""
import atexit
import os
import shutil
import tempfile

import jax

_CACHE = tempfile.mkdtemp(prefix="ofjax-tests-xla-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # subprocesses inherit it
jax.config.update("jax_compilation_cache_dir", _CACHE)
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
