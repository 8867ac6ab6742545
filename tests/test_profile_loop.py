"""experiments.bench.profile_loop: scope chains from op names, the HLO map, exclusive times, and a real
CPU trace of a small jitted function with named scopes."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from experiments.bench import profile_loop as pl
def test_scope_chain():
    assert pl.scope_chain("jit(f)/vmap()/while/body/act/cond/branch_1_fun/vmap(controller)/"
                          "relax/while/body/add") == "act/controller/relax"
    assert pl.scope_chain("jit(f)/vmap(jit(detect))/observe/vmap(vmap(render))/mul") == \
        "detect/observe/render"
    assert pl.scope_chain("jit(f)/while/body/add") == "(loop)"
    assert pl.scope_chain("act/act/agent/x") == "act/agent"  # repeats collapse


HLO = """HloModule m
%fused_computation.1 (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %s.1 = f32[4]{0} sine(%p), metadata={op_name="jit(f)/observe/render/sin"}
}

ENTRY %main (a: f32[4]) -> f32[4] {
  %a = f32[4]{0} parameter(0)
  %c.2 = f32[4]{0} cosine(%a), metadata={op_name="jit(f)/act/vmap(agent)/cos"}
  %copy.3 = f32[4]{0} copy(%c.2)
  ROOT %sine_fusion.4 = f32[4]{0} fusion(%copy.3), kind=kLoop, calls=%fused_computation.1
}
"""


def test_hlo_scopes_own_called_and_home_computation():
    s = pl.hlo_scopes(HLO)
    assert s["c.2"] == "act/agent"  # its own metadata
    assert s["sine_fusion.4"] == "observe/render"  # the computation it calls
    assert s["sine_fusion_4"] == "observe/render"  # as a GPU kernel is named
    assert s["copy.3"] == "act/agent"  # the commonest chain of the computation it sits in


def test_exclusive_subtracts_nested_events():
    # a while thunk [0, 10) holding two ops; a later op
    out = dict(pl._exclusive([(0, 10, "while"), (1, 3, "a"), (5, 2, "b"), (12, 4, "c")]))
    assert out == {"while": 5, "a": 3, "b": 2, "c": 4}
    assert pl.attribute({"a": 1.0, "b": 2.0, "zz": 0.5}, {"a": "x", "b": "x"}) == \
        {"x": 3.0, "(runtime)": 0.5}


def test_trace_of_named_scopes(tmp_path):
    """A real CPU trace: the time lands on the scopes the ops were traced under."""
    @jax.jit
    def f(x):
        with jax.named_scope("render"):
            y = jnp.sin(x) @ x
        with jax.named_scope("metrics"):
            z = jnp.cumsum(jnp.cos(y), 0)
        return z

    x = jnp.ones((256, 256))
    scopes = pl.hlo_scopes(f.lower(x).compile().as_text())
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        for _ in range(3):
            f(x).block_until_ready()
    by = pl.attribute(pl.op_times(str(tmp_path)), scopes)
    assert by.get("render", 0.0) > 0.0 and by.get("metrics", 0.0) > 0.0, by
    assert by["render"] + by["metrics"] >= 0.5 * sum(by.values()), by


def test_report_formats():
    r = dict(device="cpu", batch=2, resolution="64x48", frontiers="geometric", controller="map",
             chunk_steps=5, chunks=[dict(active=2, agent_steps=10, seconds=0.25)] * 2,
             steps=10, agent_steps=20, prepare_s=1.0, compile_s=2.0, wall_s=0.5, trace_from=1,
             traced_steps=5, traced_agent_steps=10, traced_s=0.3,
             op_s=0.4, by_scope={"act/controller/relax": 0.3, "(loop)": 0.1},
             top_ops={"fusion.1": [0.3, "act/controller/relax"]})
    text = pl.format_report(r)
    assert "act/controller/relax" in text and "40 agent-steps/s" in text
    with pytest.raises(SystemExit):
        pl.main(["--frontiers", "nonsense"])


def test_run_chunks_bookkeeping(tmp_path):
    """Per-chunk running episodes and agent-steps, the step limit, the stop once all are done,
    and the trace over the later chunks only, on a stand-in chunk program."""
    import dataclasses as dc

    import numpy as np
    from flax import struct

    @struct.dataclass
    class S:
        t: jax.Array
        done: jax.Array

    lcfg = dc.make_dataclass("L", [("num_chunks", int), ("chunk_steps", int)])(5, 10)
    length = np.array([7, 25, 40])  # episode lengths in steps; the limit is 30

    def program(model, tr, s, params):
        t = jnp.minimum(s.t + 10, jnp.asarray(length))
        return S(t=t, done=(t >= jnp.asarray(length)) | (t >= 30)), None

    s0 = S(t=jnp.zeros(3, jnp.int32), done=jnp.zeros(3, bool))
    s, rows, traced = pl._run_chunks(program, None, None, s0, None, lcfg, 30, trace_from=1,
                                     trace_dir=str(tmp_path))
    assert [r["active"] for r in rows] == [3, 2, 2]
    # 7 + 10 + 10; 10 + 10; 5 (the 25-step episode) + 10 (the limit)
    assert [r["agent_steps"] for r in rows] == [27, 20, 15]
    assert traced == 35 and bool(np.asarray(s.done).all())
    assert list(tmp_path.rglob("*.xplane.pb"))
