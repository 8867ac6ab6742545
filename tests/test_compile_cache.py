"""``ofjax`` keeps compiled programs on disk between runs (experiments.cli.compile_cache_dir)."""
import os
import subprocess
import sys

from experiments import cli
def test_cache_dir_precedence(monkeypatch, tmp_path):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "explicit"))
    assert cli.compile_cache_dir() == str(tmp_path / "explicit")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.compile_cache_dir() == str(tmp_path / "xdg" / "ofjax" / "xla")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli.compile_cache_dir() == str(tmp_path / "home" / ".cache" / "ofjax" / "xla")


def test_a_second_run_compiles_nothing(tmp_path):
    """A real ``ofjax world render`` process writes every program it compiles under
    $XDG_CACHE_HOME, the small ones too (JAX's default keeps only those taking a second or
    more), so the same command in a second process reads them all and compiles none."""
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_LOG_COMPILES="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", None)
    cmd = [sys.executable, "-m", "experiments.cli", "world", "render", "--seed", "0", "--pose",
           "1,1,0", "--resolution", "64x48", "--out", str(tmp_path / "view")]
    first = subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
    cache = tmp_path / "xdg" / "ofjax" / "xla"
    assert cache.is_dir() and any(cache.iterdir())
    # JAX logs each program it asks XLA for, and, when the cache answered, the hit
    def asked(log):
        return log.count("Finished XLA compilation of"), log.count("Persistent compilation cache hit")
    programs, hits = asked(first.stderr)
    assert programs > 10 and hits < programs
    second = subprocess.run(cmd, check=True, env=env, capture_output=True, text=True)
    assert asked(second.stderr) == (programs, programs)  # each one read from the cache
