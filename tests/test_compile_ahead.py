"""A run compiles its episode loop in a thread while its episodes are generated
(``runner.compile_ahead``): from stand-in inputs with the shapes and dtypes of the real ones, so
the run's own compile takes that program (``program_cache``'s ``ahead``) and compiles nothing
again, with the rows of a run that compiles after its episodes."""
import dataclasses

import jax
import numpy as np
import pytest

from experiments.eval import program_cache, report, runner
TINY = dict(episodes=2, width=64, height=48, max_steps=20, plots=0, progress=False)


def layout(tree):
    """Each leaf's shape past the episode axis and its dtype."""
    return jax.tree.map(lambda x: (np.shape(x)[1:], np.asarray(x).dtype), tree)


@pytest.mark.parametrize("split, vlm", [("hm3d-like", ("oracle",)),
                                        ("mp3d-like", ("oracle", "semantic"))])
def test_standin_inputs_have_the_runs_shapes(split, vlm):
    cfg = runner.RunConfig(**TINY, split=split, vlm=vlm)
    real, stand = runner.prepare(cfg), runner.standin_inputs(cfg)
    for name in ("truth", "start", "keys", "manager"):
        assert layout(getattr(stand, name)) == layout(getattr(real, name)), name
    assert len(stand.meta) == len(vlm) and stand.variants == real.variants


def test_a_run_compiles_its_loop_once_ahead_with_the_same_rows(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # a cold program cache
    monkeypatch.setenv("OFJAX_PROGRAM_CACHE", "1")
    compiled = []
    real_compile = program_cache._compile_cached

    def counting(flat, flat_fn, path, program):
        compiled.append(path)
        return real_compile(flat, flat_fn, path, program)

    monkeypatch.setattr(program_cache, "_compile_cached", counting)
    cfg = runner.RunConfig(**TINY, out=str(tmp_path / "ahead"))
    summary = runner.run(cfg)
    assert summary["compiled_ahead"] and program_cache._AHEAD == {}  # both programs taken
    assert len(compiled) == len(set(compiled)) == 2  # the chunk and the admission, once each
    # the same run compiled after its episodes, without the program cache
    monkeypatch.setenv("OFJAX_PROGRAM_CACHE", "0")
    plain = runner.run(dataclasses.replace(cfg, out=str(tmp_path / "plain")))
    assert not plain["compiled_ahead"]
    rows = [report.read_jsonl(tmp_path / d / "results.jsonl") for d in ("ahead", "plain")]
    assert rows[0] == rows[1] and len(rows[0]) == 2
