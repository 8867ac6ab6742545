"""Settings for the whole test session.

Many tests compile the same programs (the episode loop at the tests' small resolutions, in this
process and in the ``ofjax`` subprocesses some tests start). A persistent XLA compilation cache
in a directory of its own for this session lets every compile after the first of a program be
a cache read. Results do not depend on it: the cache is keyed by the program, the compile
options and the jax / XLA versions, and the directory is new for every session.

Under pytest-xdist (pyproject's addopts) the controller makes the directory before it starts
the workers, which inherit it through ``OFJAX_TEST_XLA_CACHE``: a program one worker compiled
is a cache read for the other. Only the process that made the directory removes it. Generated
episodes (``sims.episode_cache``) are shared the same way, in a directory of their own.
"""
import atexit
import os
import shutil
import tempfile

import jax

from experiments.cli import COMPILE_CACHE_BYTES
from sims import episode_cache

_OWNER = "OFJAX_TEST_XLA_CACHE" not in os.environ
if _OWNER:
    os.environ["OFJAX_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="ofjax-tests-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["OFJAX_TEST_XLA_CACHE"], ignore_errors=True)
    os.environ[episode_cache.ENV] = tempfile.mkdtemp(prefix="ofjax-tests-episodes-")
    atexit.register(shutil.rmtree, os.environ[episode_cache.ENV], ignore_errors=True)
_CACHE = os.environ["OFJAX_TEST_XLA_CACHE"]
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # subprocesses inherit it
jax.config.update("jax_compilation_cache_dir", _CACHE)
# the CLI's bound: with one, JAX locks the directory, which the processes sharing it need
jax.config.update("jax_compilation_cache_max_size", COMPILE_CACHE_BYTES)

# Files that each take a minute or more on the 2-core CI machine. They are scheduled first, so
# that neither xdist worker is left running one of them alone at the end.
_SLOW_FIRST = ("test_resume.py", "test_distributed.py", "test_train_pointnav.py",
               "test_train_frontiernet.py", "test_sweep.py", "test_episode_video.py",
               "test_cli.py", "test_refill.py", "test_vlm_loop.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_SLOW_FIRST)}
    # a stable sort: the other files keep their order
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
