"""sims.episode_cache: generated episodes read back from disk equal freshly generated ones."""
import dataclasses
import os
import pickle
import zlib

import numpy as np
import pytest

from sims import episode_cache
from sims import episodes as ep_lib

CFG = ep_lib.EpisodeConfig(episodes_per_house=2)


def _same(a: ep_lib.Episodes, b: ep_lib.Episodes):
    for f in dataclasses.fields(ep_lib.Episodes):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "houses":
            for g in dataclasses.fields(x):
                np.testing.assert_array_equal(getattr(x, g.name), getattr(y, g.name), g.name)
        elif isinstance(x, np.ndarray):
            assert (x.dtype, x.shape) == (y.dtype, y.shape), f.name
            np.testing.assert_array_equal(x, y, f.name)
        else:
            assert x == y, f.name


@pytest.fixture(scope="module")
def fresh():
    return ep_lib.make_episodes("hm3d-like", 3, [5, 6], CFG)


def test_a_cached_entry_is_the_generated_episodes(tmp_path, fresh, monkeypatch):
    first = episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, str(tmp_path))
    _same(first, fresh)
    assert len(list(tmp_path.glob("*.episodes"))) == 1 and not list(tmp_path.glob("*.tmp"))

    def fail(*args, **kwargs):
        raise AssertionError("generated again")

    monkeypatch.setattr(ep_lib, "make_episodes", fail)
    _same(episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, str(tmp_path)), fresh)
    # other arguments are other entries
    with pytest.raises(AssertionError, match="generated again"):
        episode_cache.make_episodes("hm3d-like", 4, [5, 6], CFG, str(tmp_path))
    with pytest.raises(AssertionError, match="generated again"):
        episode_cache.make_episodes("hm3d-like", 3, [5, 6], dataclasses.replace(CFG, context=0.5),
                                    str(tmp_path))


def test_an_entry_holds_bool_arrays_as_bits_and_an_old_style_entry_is_made_again(tmp_path,
                                                                                   fresh):
    episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, str(tmp_path))
    (entry,) = tmp_path.glob("*.episodes")
    fields = pickle.loads(zlib.decompress(entry.read_bytes()))
    kind, shape, bits = fields["view_points"]
    assert kind == "bits" and shape == fresh.view_points.shape
    assert bits.nbytes == -(-fresh.view_points.size // 8)
    entry.write_bytes(zlib.compress(pickle.dumps(fresh)))  # a whole pickled Episodes
    _same(episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, str(tmp_path)), fresh)
    assert isinstance(pickle.loads(zlib.decompress(entry.read_bytes())), dict)


def test_a_damaged_entry_is_made_again_and_no_directory_means_no_cache(tmp_path, fresh):
    episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, str(tmp_path))
    (entry,) = tmp_path.glob("*.episodes")
    entry.write_bytes(entry.read_bytes()[:100])  # a write cut short by something else
    _same(episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, str(tmp_path)), fresh)
    assert entry.stat().st_size > 1000  # replaced by a whole one
    _same(episode_cache.make_episodes("hm3d-like", 3, [5, 6], CFG, ""), fresh)
    assert len(list(tmp_path.iterdir())) == 1


def test_the_key_follows_the_simulators_code(monkeypatch):
    before = episode_cache.key("hm3d-like", 0, [1, 2], CFG)
    assert episode_cache.key("hm3d-like", 0, [1, 2], CFG) == before
    assert episode_cache.key("hm3d-like", 0, [1, 3], CFG) != before
    monkeypatch.setattr(episode_cache, "code_digest", lambda: "an edited simulator")
    assert episode_cache.key("hm3d-like", 0, [1, 2], CFG) != before


def test_the_directory_comes_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(episode_cache.ENV, str(tmp_path / "e"))
    assert episode_cache.cache_dir() == str(tmp_path / "e")
    monkeypatch.setenv(episode_cache.ENV, "")
    assert episode_cache.cache_dir() == ""
    monkeypatch.delenv(episode_cache.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert episode_cache.cache_dir() == os.path.join(str(tmp_path), "ofjax", "episodes")
