"""experiments.bench.bench_program: equations are counted per named stage, a sub-program once per
place it is used (as lowering copies it), and the script runs on a small batch."""
import jax
import jax.numpy as jnp

from experiments.bench import bench_program
def test_stage_counts_expand_each_use_of_a_sub_program():
    @jax.jit
    def inner(x):
        return jnp.sin(x) * 2.0  # two equations

    def f(x):
        with jax.named_scope("render"):
            y = inner(x) + 1.0  # 2 + 1
        with jax.named_scope("detect"):
            y = inner(y)  # 2
            y = jax.lax.cond(y.sum() > 0, inner, lambda v: v, y)  # 2 in one branch, 0 in other
        return y - 1.0  # 1, outside any stage

    counts = bench_program.stage_counts(jax.make_jaxpr(f)(jnp.ones(3)))
    assert counts["render"] == 3 and counts["other"] >= 1
    # inner, the predicate (sum, gt, convert to the branch index), inner in the cond's branch
    assert counts["detect"] == 2 + 3 + 2


def test_counts_the_chunk_program_of_a_small_batch(capsys):
    bench_program.main(["--batch", "2", "--no-compile"])
    out = capsys.readouterr().out
    assert "jaxpr equations" in out and "controller" in out and "StableHLO ops" in out
