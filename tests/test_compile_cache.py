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


def test_a_run_fills_the_cache(tmp_path):
    """A real ``ofjax world render`` process writes its compiled programs under
    $XDG_CACHE_HOME (every program: by default only those taking a second or more)."""
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    subprocess.run([sys.executable, "-m", "experiments.cli", "world", "render", "--seed", "0",
                    "--pose", "1,1,0", "--resolution", "64x48", "--out", str(tmp_path / "view")],
                   check=True, env=env, capture_output=True)
    cache = tmp_path / "xdg" / "ofjax" / "xla"
    assert cache.is_dir() and any(cache.iterdir())
