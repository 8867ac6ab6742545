"""experiments.eval.methods: the methods as ManagerParams values, and what each changes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.perception import VLM_KINDS
from experiments.eval.methods import METHODS, manager_params, stack_params
from ofjax import manager as M

P = M.default_params()
CFG = M.ManagerConfig(max_frontiers=8, max_cleared=8, max_objects=2)
NO = jnp.bool_(False)
merge = jax.jit(M.merge_update)
select = jax.jit(M.select_best)
after = jax.jit(M.after_step)


def _frontiers(rows):
    """rows: (x, y, gain, prob) exploration frontiers in slots 0.. (heading 0, no merging)."""
    a = np.array(rows, np.float32)
    pos = np.concatenate([a[:, :2], np.zeros((len(a), 1), np.float32)], axis=1)
    return merge(M.init_state(CFG), pos, np.zeros(len(a), np.float32), a[:, 2], a[:, 3],
                 np.ones(len(a), bool), P.replace(tau_merge=jnp.float32(0.0)))


def _selected(method, s, pose=(0.0, 0.0, 0.0)):
    return int(select(s, jnp.asarray(pose, jnp.float32), manager_params(method))[0].selected)


def test_every_method_builds_with_field_dtypes_and_a_known_vlm():
    expected = {"openfrontier", "exploration_only", "nearest_frontier", "random_frontier",
                "no_gain", "no_verification", "no_emergency", "oracle_vlm", "gt_path",
                "gt_semantics", "random_actions"}
    assert set(METHODS) == expected
    # the reference agents drive their episodes themselves; every other method is the agent
    assert {n for n, m in METHODS.items() if m.driver != "agent"} == {
        "gt_path", "gt_semantics", "random_actions"}
    for name, m in METHODS.items():
        p = manager_params(name)
        assert (m.vlm is None or m.vlm in VLM_KINDS) and m.doc
        for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(P)):
            assert a.dtype == b.dtype and a.shape == b.shape == (), name
        for k, v in m.manager.items():
            assert getattr(p, k).item() == v, (name, k)
    for name in ("openfrontier", "exploration_only", "oracle_vlm"):  # the VLM is the difference
        jax.tree.map(np.testing.assert_array_equal, manager_params(name), P)
    # the paper's method and its ablations run with the run's VLM, the baselines bring theirs
    assert [METHODS[n].vlm for n in ("openfrontier", "exploration_only", "oracle_vlm")] == [
        None, "constant", "oracle"]


def test_extra_overrides_keep_dtypes_and_apply_after_the_method():
    p = manager_params("no_emergency", t_stall=20, p_presence=1, w_dist=2)
    assert p.t_stall.dtype == jnp.int32 and p.n_emergency.dtype == jnp.int32
    assert p.p_presence.dtype == jnp.float32 and p.w_dist.dtype == jnp.float32
    assert (int(p.t_stall), int(p.n_emergency), float(p.p_presence)) == (20, 0, 1.0)
    assert int(manager_params("no_emergency", n_emergency=2).n_emergency) == 2
    base = P.replace(tau_merge=jnp.float32(4.0))
    assert float(manager_params("no_gain", base).tau_merge) == 4.0


def test_unknown_method_field_or_fractional_int_is_an_error():
    with pytest.raises(ValueError, match="known methods: openfrontier, .*oracle_vlm"):
        manager_params("frontier_net")
    with pytest.raises(ValueError, match="'w_probability'.*known fields: tau_merge, .*w_random"):
        manager_params("openfrontier", w_probability=0.0)
    with pytest.raises(ValueError, match="t_stall is int32"):
        manager_params("openfrontier", t_stall=2.5)
    with pytest.raises(ValueError, match="at least one"):
        stack_params([])


def test_stack_params_leading_axis_and_batched_base():
    names = list(METHODS)
    stacked = stack_params([manager_params(n) for n in names])
    for a, b in zip(jax.tree.leaves(stacked), jax.tree.leaves(P)):
        assert a.shape == (len(names),) and a.dtype == b.dtype
    assert stacked.n_emergency.tolist() == [0 if n == "no_emergency" else 3 for n in names]
    # a sweep on top of a method: a batched base gets the method's values on every row
    sweep = stack_params([P.replace(tau_merge=jnp.float32(v)) for v in (0.5, 1.8, 4.0)])
    p = manager_params("nearest_frontier", sweep)
    assert p.w_prob.shape == (3,) and p.w_prob.tolist() == [0.0] * 3
    np.testing.assert_array_equal(p.tau_merge, sweep.tau_merge)
    assert p.t_stall.dtype == jnp.int32


def test_all_methods_in_one_vmap_equal_their_single_runs():
    s = _frontiers([(1, 0, 0.6, 0.5), (-5, 0, 4.0, 0.5), (0, 3, 2.0, 0.9), (2, 2, 1.0, 0.0)])
    names = list(METHODS)
    pose = jnp.array([0.2, 0.1, 0.0])
    out, ok = jax.jit(jax.vmap(M.select_best, in_axes=(None, None, 0)))(
        s, pose, stack_params([manager_params(n) for n in names]))
    for g, n in enumerate(names):
        one, ok1 = select(s, pose, manager_params(n))
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[g]), (one, ok1), (out, ok))


def test_nearest_frontier_takes_the_near_one_where_the_paper_takes_the_far_gain():
    # u = p ĝ / d: near 0.5 * 0.6 / 1 = 0.3 < far 0.5 * 4 / 5 = 0.4
    s = _frontiers([(1, 0, 0.6, 0.5), (-5, 0, 4.0, 0.5)])
    assert _selected("openfrontier", s) == 1 and _selected("exploration_only", s) == 1
    assert _selected("nearest_frontier", s) == 0
    # nearest ignores p too: a p = 0 frontier nearby still wins
    s = _frontiers([(-5, 0, 4.0, 1.0), (0, 1, 0.6, 0.0)])
    assert _selected("openfrontier", s) == 0 and _selected("nearest_frontier", s) == 1


def test_no_gain_follows_p_where_the_paper_follows_p_times_gain():
    s = _frontiers([(3, 0, 0.6, 0.9), (0, 3, 3.0, 0.5)])  # equal d: p ĝ 0.54 vs 1.5
    assert _selected("openfrontier", s) == 1 and _selected("no_gain", s) == 0


def test_random_frontier_is_deterministic_and_ignores_gain_p_and_distance():
    rng = np.random.default_rng(3)
    differs = 0
    for _ in range(10):
        rows = np.stack([rng.uniform(-6, 6, 5), rng.uniform(-6, 6, 5), rng.uniform(0.5, 3, 5),
                         rng.uniform(0, 1, 5)], axis=1)
        s = _frontiers(rows)
        want = int(np.argmax(np.asarray(M.position_score(s.pos[:5]))))
        picks = {_selected("random_frontier", s, pose) for pose in
                 ((0, 0, 0), (5, -5, 1), (-6, 6, 3), (0, 0, 0))}
        assert picks == {want}
        differs += want != _selected("openfrontier", s)
    assert differs >= 3  # not the paper's choice in disguise


def _at_viewpoint(params, presence):
    """Robot at a freshly inserted viewpoint; the VLM's presence probability is `presence`."""
    s = jax.jit(M.insert_objects)(M.init_state(CFG), jnp.array([[1.0, 0, 0.5]]),
                                  jnp.array([True]), jnp.zeros(3), params)
    s, _ = select(s, jnp.zeros(3), params)
    return after(s, jnp.array([0.3, 0.0, 0.0]), jnp.float32(presence), NO, NO, params)


@pytest.mark.parametrize("presence", [0.0, 0.5])
def test_no_verification_confirms_what_p_presence_rejects(presence):
    paper = _at_viewpoint(manager_params("openfrontier"), presence)
    assert not bool(paper.has_target) and bool(paper.objects.rejected[0])
    ablated = _at_viewpoint(manager_params("no_verification"), presence)
    assert bool(ablated.has_target) and not bool(ablated.objects.rejected[0])
    assert int(ablated.vlm_presence_queries) == 1  # asked; the answer no longer matters
    np.testing.assert_allclose(ablated.target, [1.0, 0.0, 0.5])


def test_no_emergency_fails_on_the_first_empty_set_instead_of_rotating():
    s, ok = select(M.init_state(CFG), jnp.zeros(3), manager_params("openfrontier"))
    assert bool(ok) and int(s.kind[s.selected]) == M.ROTATION and int(s.emergency_count) == 1
    s, ok = select(M.init_state(CFG), jnp.zeros(3), manager_params("no_emergency"))
    assert not bool(ok) and bool(s.done) and int(s.failure) == M.FAIL_NO_FRONTIERS
    assert not bool(s.valid.any())
    # with exploration frontiers left it behaves like the paper's method
    f = _frontiers([(1, 0, 0.6, 0.5), (-5, 0, 4.0, 0.5)])
    assert _selected("no_emergency", f) == _selected("openfrontier", f)
