"""The jitted frontier manager against its Python reference, plus focused tests per helper."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ofjax import manager as M
from ofjax import objects as O
from ofjax.reference.manager import RefManager

P = M.default_params()
CFG = M.ManagerConfig(max_frontiers=16, max_cleared=24, max_objects=4)
K, NDET, T, SEEDS = 11, 2, 150, 16


def ref_params(p):
    return {k: v.item() for k, v in vars(p).items()}


# -- randomized closed-loop episodes --------------------------------------------------------
# Per-step uniforms, by column: proposal offset x/y, z, heading, gain, prob, valid (K each),
# detection seen (NDET), presence switch and value, arrived, unreachable, blocked.
_NU = 7 * K + NDET + 5


def _episode_inputs(u, z, t, pose, knobs):
    """Step t's proposals / detections / controller flags from its uniforms u (_NU,) and normals
    z (NDET, 2); knobs: per-episode rates. One random draw per episode keeps compiles short."""
    p_prop, spread, p_unreach, drought, objs_xy = knobs
    col = lambda j, n=K: u[j * K:j * K + n]  # noqa: E731
    off = spread * (2 * jnp.stack([col(0), col(1)], axis=1) - 1)
    prop_pos = jnp.concatenate([pose[:2] + off, col(2)[:, None]], axis=1)
    rest = u[7 * K:]
    seen = (jnp.linalg.norm(objs_xy - pose[:2], axis=1) < 3.0) & (rest[:NDET] < 0.3)
    det = jnp.concatenate([objs_xy + 0.15 * z, jnp.full((NDET, 1), 0.5)], axis=1)
    flags = rest[NDET:]
    return M.StepInputs(
        robot_pose=pose, keyframe=(t % 3) == 0, prop_pos=prop_pos,
        prop_heading=np.pi * (2 * col(3) - 1), prop_gain=0.05 + 2.95 * col(4), prop_prob=col(5),
        prop_valid=(col(6) < p_prop) & (t < drought), obj_pos=det, obj_valid=seen,
        presence_p=jnp.where(flags[0] < 0.2, jnp.float32(0.7), flags[1]),
        arrived=flags[2] < 0.03, unreachable=flags[3] < p_unreach,
    )


def _drive(pose, gxy, gyaw, use_yaw, blocked):
    """Holonomic test robot: 0.25 m toward the goal or a turn of at most 30 deg toward its yaw."""
    vec = gxy - pose[:2]
    dist = jnp.linalg.norm(vec)
    move = jnp.where(dist > 1e-6, vec / jnp.maximum(dist, 1e-6) * jnp.minimum(0.25, dist), 0.0)
    turn = jnp.clip(M.wrap(gyaw - pose[2]), -np.pi / 6, np.pi / 6)
    moving = ~use_yaw & ~blocked & (dist > 1e-6)
    xy = jnp.where(moving, pose[:2] + move, pose[:2])
    yaw = jnp.where(use_yaw, M.wrap(pose[2] + turn),
                    jnp.where(moving, jnp.arctan2(vec[1], vec[0]), pose[2]))
    return jnp.concatenate([xy, yaw[None]]).astype(jnp.float32)


def run_episode(key, params):
    """T manager steps with a closed-loop test robot; returns per-step inputs, states, ok, goals."""
    k = jax.random.split(key, 9)
    knobs = (jax.random.uniform(k[0], minval=0.05, maxval=0.6),
             jax.random.uniform(k[1], minval=1.0, maxval=4.0),
             jnp.where(jax.random.uniform(k[2]) < 0.3, 0.3, 0.02),
             jax.random.randint(k[3], (), 10, 2 * T),
             jax.random.uniform(k[4], (NDET, 2), minval=-4.0, maxval=4.0))
    p_block = jax.random.uniform(k[5], maxval=0.9)

    def body(carry, xs):
        state, pose = carry
        t, u, z = xs
        inp = _episode_inputs(u, z, t, pose, knobs)
        state, ok = M.manager_step(state, inp, params)
        gxy, gyaw, use_yaw = M.goal(state, pose)
        pose = _drive(pose, gxy, gyaw, use_yaw, u[-1] < p_block)
        return (state, pose), (inp, state, ok, (gxy, gyaw, use_yaw))

    pose0 = jnp.array([0.0, 0.0, jax.random.uniform(k[6], minval=-3, maxval=3)], jnp.float32)
    xs = (jnp.arange(T), jax.random.uniform(k[7], (T, _NU)),
          jax.random.normal(k[8], (T, NDET, 2)))
    _, out = jax.lax.scan(body, (M.init_state(CFG), pose0), xs)
    return out


def _cleared_in_order(s):
    n, c = int(s.cleared_valid.sum()), s.cleared_valid.shape[0]
    nxt = int(s.cleared_next)
    order = list(range(n)) if n < c else [(nxt + j) % c for j in range(c)]
    return np.asarray(s.cleared_pos)[order]


def _assert_same(ref, s, ok, ok_ref, g, g_ref, where):
    valid = np.array([f is not None for f in ref.slots])
    np.testing.assert_array_equal(np.asarray(s.valid), valid, err_msg=where)
    for i in np.flatnonzero(valid):
        f = ref.slots[i]
        np.testing.assert_allclose(s.pos[i], f["pos"], atol=1e-3, err_msg=where)
        assert abs(_wrap_np(s.heading[i] - f["heading"])) < 1e-3, where
        assert (int(s.kind[i]), int(s.obj[i])) == (f["kind"], f["obj"]), where
    assert int(s.selected) == ref.selected, where
    cleared = _cleared_in_order(s)
    assert len(cleared) == len(ref.cleared), where
    if len(cleared):
        np.testing.assert_allclose(cleared, np.array(ref.cleared), atol=1e-3, err_msg=where)
    ov = np.array([o is not None for o in ref.objects])
    np.testing.assert_array_equal(np.asarray(s.objects.valid), ov, err_msg=where)
    for x in np.flatnonzero(ov):
        o = ref.objects[x]
        np.testing.assert_allclose(s.objects.pos[x], o["pos"], atol=1e-3, err_msg=where)
        assert int(s.objects.count[x]) == o["count"], where
        assert bool(s.objects.rejected[x]) == o["rejected"], where
    scalars = (s.stall, s.has_target, s.done, s.failure, s.emergency_count, s.g_min_scale,
               s.vlm_presence_queries, ok)
    expect = (ref.stall, ref.has_target, ref.done, ref.failure, ref.emergency_count,
              ref.g_min_scale, ref.vlm_presence_queries, ok_ref)
    assert tuple(np.asarray(v).item() for v in scalars) == expect, where
    if ref.has_target:
        np.testing.assert_allclose(s.target, ref.target, atol=1e-3, err_msg=where)
    np.testing.assert_allclose(g[0], g_ref[0], atol=1e-3, err_msg=where)
    assert abs(_wrap_np(g[1] - g_ref[1])) < 1e-3 and bool(g[2]) == g_ref[2], where


TRACES = []
GRID = [P.replace(tau_merge=jnp.float32(v)) for v in (0.5, 1.8, 4.0)]  # paper's 1.8 in the middle
KEYS = jax.random.split(jax.random.PRNGKey(0), SEEDS)


def _run_counted(keys, params):
    TRACES.append(1)
    return jax.vmap(run_episode, in_axes=(0, None))(keys, params)


run_seeds = jax.jit(jax.vmap(run_episode, in_axes=(0, None)))  # (S,) keys, one params
run_grid = jax.jit(jax.vmap(_run_counted, in_axes=(None, 0)))  # (S,) keys x (G,) params


@pytest.fixture(scope="module")
def grid_out():
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *GRID)
    return jax.tree.map(np.asarray, run_grid(KEYS, stacked))


def _wrap_np(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _replay(inps, states, oks, goals, p, events):
    """Feed one episode's recorded inputs to the reference; compare after every step."""
    ref = RefManager(CFG.max_frontiers, CFG.max_cleared, CFG.max_objects)
    for t in range(T):
        at = lambda tree: jax.tree.map(lambda a: a[t], tree)  # noqa: E731
        inp, s, g = at(inps), at(states), at(goals)
        props = list(zip(inp.prop_pos.tolist(), inp.prop_heading.tolist(), inp.prop_gain.tolist(),
                         inp.prop_prob.tolist(), inp.prop_valid.tolist()))
        dets = list(zip(inp.obj_pos.tolist(), inp.obj_valid.tolist()))
        n_cleared, queries = len(ref.cleared), ref.vlm_presence_queries
        n_rej = sum(bool(o and o["rejected"]) for o in ref.objects)
        ok_ref = ref.step(inp.robot_pose.tolist(), bool(inp.keyframe), props, dets,
                          float(inp.presence_p), bool(inp.arrived), bool(inp.unreachable), p)
        g_ref = ref.goal(inp.robot_pose.tolist())
        _assert_same(ref, s, bool(oks[t]), ok_ref, g, g_ref, f"step {t}")
        events["drops"] += len(ref.cleared) > n_cleared and ref.vlm_presence_queries == queries
        events["rejected"] += sum(bool(o and o["rejected"]) for o in ref.objects) > n_rej
        events["confirmed"] += ref.has_target and ref.vlm_presence_queries > queries
        events["emergencies"] += ref.emergency_count > 0 and ok_ref
        if ref.done:
            events["no_frontiers" if ref.failure else "stop"] += 1
            return


def test_random_episodes_match_reference(grid_out):
    """Every grid setting, every seed, every step: the same decisions as the reference."""
    events = dict(drops=0, confirmed=0, rejected=0, emergencies=0, no_frontiers=0, stop=0)
    for g, params in enumerate(GRID):
        for e in range(SEEDS):
            episode = jax.tree.map(lambda a: a[g, e], grid_out)
            _replay(*episode, ref_params(params), events)
    assert all(v > 0 for v in events.values()), events


def test_param_grid_compiles_once_and_matches_separate_runs(grid_out):
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs) + 0, *GRID)
    run_grid(KEYS, stacked)  # new buffers, same shapes: no retrace
    assert len(TRACES) == 1
    for g, params in enumerate(GRID):
        single = jax.tree.map(np.asarray, run_seeds(KEYS, params))
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[g]), single, grid_out)
    valid = grid_out[1].valid
    assert not np.array_equal(valid[0], valid[2])  # the grid changes decisions


# -- SelectBest's weights (the baselines as parameter values) ---------------------------
_f32 = jnp.float32
WGRID = [P.replace(w_prob=_f32(0), w_gain=_f32(0)),  # nearest frontier: u = 1 / d
         P.replace(w_gain=_f32(0)),  # no gain: u = p / d
         P.replace(w_random=_f32(1))]  # random frontier: u' = r


@pytest.fixture(scope="module")
def wgrid_out():
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *WGRID)
    return jax.tree.map(np.asarray, run_grid(KEYS, stacked))


def test_weighted_selection_matches_reference(wgrid_out, grid_out):
    events = dict(drops=0, confirmed=0, rejected=0, emergencies=0, no_frontiers=0, stop=0)
    for g, params in enumerate(WGRID):
        for e in range(SEEDS):
            episode = jax.tree.map(lambda a: a[g, e], wgrid_out)
            _replay(*episode, ref_params(params), events)
        # each setting decides differently from the paper's utility (grid row 1: defaults)
        assert not np.array_equal(wgrid_out[1].selected[g], grid_out[1].selected[1]), g
    assert all(v > 0 for v in events.values()), events


def test_vmapped_weight_rows_equal_unbatched_runs(wgrid_out):
    for g, params in enumerate(WGRID):
        single = jax.tree.map(np.asarray, run_seeds(KEYS, params))
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[g]), single, wgrid_out)
    assert len(TRACES) == 1  # a weight grid is the tau grid's program, not a new one


def test_position_score_matches_reference_bit_for_bit():
    from ofjax.reference.manager import position_score
    xy = np.random.default_rng(0).uniform(-30, 30, (500, 3)).astype(np.float32)
    xy[:8, :2] = [[0, 0], [-0.125, 0], [0.124, -0.001], [1e-8, -1e-8], [5, 5], [-5, -5],
                  [5, -5], [12.5, 0.375]]
    r = np.asarray(jax.jit(M.position_score)(jnp.asarray(xy)))
    assert r.dtype == np.float32 and r.shape == (500,)
    assert np.array_equal(r, [position_score(v) for v in xy.tolist()])
    assert 0.0 <= r.min() and r.max() < 1.0 and abs(r.mean() - 0.5) < 0.05
    assert len(np.unique(r)) > 490  # distinct cells, distinct scores


def test_random_score_fixed_while_the_frontier_exists():
    s = merge(M.init_state(CFG), *_props([(2, 0, 0, 1, 1), (0, 4, 0, 1, 1)]), P)
    r0 = np.asarray(s.rand[:2])
    np.testing.assert_array_equal(r0, M.position_score(s.pos[:2]))
    s = merge(s, *_props([(2.6, 0.3, 0, 3, 0.2)]), P)  # merges into slot 0: a newer observation
    assert int(s.valid.sum()) == 2 and float(s.pos[0, 0]) == pytest.approx(2.6)
    assert float(s.rand[0]) == r0[0] != float(M.position_score(s.pos[0]))
    pr = P.replace(w_random=_f32(1))
    picks = {int(select(s, jnp.array([x, 0.0, 0.0]), pr)[0].selected) for x in (-3.0, 0.0, 3.0)}
    assert picks == {int(np.argmax(r0))}  # wherever the robot stands


@pytest.mark.parametrize("w", [dict(w_prob=0.0), dict(w_gain=0.0), dict(w_dist=0.0),
                               dict(w_prob=0.0, w_gain=0.0), dict(w_dist=2.0),
                               dict(w_random=1.0), dict(w_random=0.25)])
def test_select_best_weights_match_reference_on_random_sets(w):
    """One SelectBest on random frontier sets (some p = 0: 0^0 = 1) against the reference."""
    params = P.replace(**{k: _f32(v) for k, v in w.items()})
    rng = np.random.default_rng(len(str(w)))
    for trial in range(20):
        n = rng.integers(1, CFG.max_frontiers + 1)
        prob = rng.uniform(0, 1, n) * (rng.uniform(size=n) > 0.2)
        rows = np.stack([rng.uniform(-6, 6, n), rng.uniform(-6, 6, n), rng.uniform(-3, 3, n),
                         rng.uniform(0.5, 3, n), prob], axis=1)
        s = merge(M.init_state(CFG), *_props(rows), P.replace(tau_merge=_f32(0.0)))
        pose = jnp.asarray(rng.uniform(-6, 6, 3), jnp.float32)
        s, ok = select(s, pose, params)
        ref = RefManager(CFG.max_frontiers, CFG.max_cleared, CFG.max_objects)
        ref.merge_update([(r[:2].tolist() + [0.0],) + tuple(r[2:].tolist()) + (True,)
                          for r in np.asarray(rows, np.float32)], ref_params(P) | {"tau_merge": 0})
        assert ref.select_best(pose.tolist(), ref_params(params)) == bool(ok)
        assert int(s.selected) == ref.selected, (w, trial)


def test_select_best_weights_vmap_rows_equal_unbatched():
    rows = [dict(), dict(w_prob=0.0, w_gain=0.0), dict(w_gain=0.0), dict(w_random=1.0),
            dict(w_dist=0.0, w_random=0.5)]
    batch = [P.replace(**{k: _f32(v) for k, v in r.items()}) for r in rows]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *batch)
    props = _props([(1, 0, 0, 0.6, 0.9), (-4, 1, 0, 3.0, 0.9), (0, 6, 0, 2.0, 0.1),
                    (2, -2, 0, 1.0, 0.0)])
    s = merge(M.init_state(CFG), *props, P)
    pose = jnp.array([0.5, 0.5, 0.0])
    vs, vok = jax.jit(jax.vmap(M.select_best, in_axes=(None, None, 0)))(s, pose, stacked)
    for g, params in enumerate(batch):
        one, ok = select(s, pose, params)
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[g]), (one, ok), (vs, vok))
    assert len(set(np.asarray(vs.selected).tolist())) >= 3  # the rows really decide differently


# -- focused helper tests -------------------------------------------------------------------
def _props(rows):
    """rows: list of (x, y, heading, gain, prob) -> merge_update arguments."""
    a = np.array(rows, np.float32)
    pos = np.concatenate([a[:, :2], np.zeros((len(a), 1), np.float32)], axis=1)
    return pos, a[:, 2], a[:, 3], a[:, 4], np.ones(len(a), bool)


merge = jax.jit(M.merge_update)
select = jax.jit(M.select_best)
after = jax.jit(M.after_step)


@pytest.mark.parametrize("dx,merged", [(1.7, True), (1.9, False)])
def test_merge_within_and_beyond_tau(dx, merged):
    s = merge(M.init_state(CFG), *_props([(0, 0, 0, 1, 1)]), P)
    s = merge(s, *_props([(dx, 0, 0, 2, 1)]), P)
    assert int(s.valid.sum()) == (1 if merged else 2)
    assert float(s.gain[0]) == (2.0 if merged else 1.0)  # the newer observation replaces it
    # the heading term: same place, opposite direction is 2 alpha = 20 m away
    s = merge(s, *_props([(0, 0, np.pi, 1, 1)]), P)
    assert int(s.valid.sum()) == (2 if merged else 3)


def test_merge_full_set_evicts_only_weaker():
    cfg = M.ManagerConfig(max_frontiers=3)
    s = merge(M.init_state(cfg), *_props([(0, 0, 0, 1, 0.5), (5, 0, 0, 1, 0.2),
                                          (10, 0, 0, 1, 0.9)]), P)
    s = merge(s, *_props([(20, 0, 0, 1, 0.1)]), P)  # g = 0.1 < weakest 0.2: discarded
    assert float(s.pos[1, 0]) == 5.0
    s = merge(s, *_props([(20, 0, 0, 1, 0.3)]), P)  # g = 0.3 > 0.2: evicts slot 1
    assert float(s.pos[1, 0]) == 20.0


def test_prune_near_cleared_spares_rotation():
    s = merge(M.init_state(CFG), *_props([(0.4, 0, 0, 1, 1), (0.6, 3, 0, 1, 1)]), P)
    s = s.replace(cleared_pos=s.cleared_pos.at[0].set(0.0), cleared_valid=s.cleared_valid.at[0]
                  .set(True), kind=s.kind.at[1].set(M.ROTATION), pos=s.pos.at[1].set(0.1))
    s = jax.jit(M.prune)(s, P)
    assert s.valid.tolist()[:2] == [False, True]


def test_viewpoint_placed_r_sep_before_object_facing_it():
    s = jax.jit(M.insert_objects)(M.init_state(CFG), jnp.array([[3.0, 4.0, 0.5], [0, 0, 0]]),
                                  jnp.array([True, False]), jnp.zeros(3), P)
    i = int(jnp.argmax(s.valid))
    np.testing.assert_allclose(s.pos[i], [3 - 0.7 * 0.6, 4 - 0.7 * 0.8, 0.5], atol=1e-5)
    np.testing.assert_allclose(s.heading[i], math.atan2(4, 3), atol=1e-6)
    assert int(s.kind[i]) == M.VIEWPOINT and int(s.obj[i]) == 0
    # a second detection within r_obj_merge only moves the mean; no second viewpoint
    s = jax.jit(M.insert_objects)(s, jnp.array([[3.2, 4.0, 0.5], [0, 0, 0]]),
                                  jnp.array([True, False]), jnp.zeros(3), P)
    assert int(s.valid.sum()) == 1 and int(s.objects.count[0]) == 2
    np.testing.assert_allclose(s.objects.pos[0], [3.1, 4.0, 0.5], atol=1e-5)


def test_viewpoint_selected_before_any_exploration_frontier():
    s = merge(M.init_state(CFG), *_props([(0.5, 0, 0, 29.0, 1.0)]), P)
    s = jax.jit(M.insert_objects)(s, jnp.array([[9.0, 0, 0.5]]), jnp.array([True]),
                                  jnp.zeros(3), P)
    s, ok = select(s, jnp.zeros(3), P)
    assert bool(ok) and int(s.kind[s.selected]) == M.VIEWPOINT


def test_stall_after_exactly_t_stall_non_progress_steps():
    s, _ = select(merge(M.init_state(CFG), *_props([(5, 0, 0, 1, 1)]), P), jnp.zeros(3), P)
    pose, no = jnp.zeros(3), jnp.bool_(False)
    s = after(s, pose, 0.0, no, no, P)  # first step: d < d_prev = 1e9 counts as progress
    for k in range(1, int(P.t_stall) + 1):
        assert bool(s.valid[0]), k
        s = after(s, pose, 0.0, no, no, P)
    assert not bool(s.valid[0]) and int(s.selected) == -1
    np.testing.assert_allclose(s.cleared_pos[0], [5, 0, 0])


@pytest.mark.parametrize("p,confirmed", [(0.7, False), (0.71, True)])
def test_presence_threshold_is_strict(p, confirmed):
    s = jax.jit(M.insert_objects)(M.init_state(CFG), jnp.array([[1.0, 0, 0.5]]),
                                  jnp.array([True]), jnp.zeros(3), P)
    s, _ = select(s, jnp.zeros(3), P)
    at_vp = jnp.array([0.3, 0.0, 0.0])  # viewpoint at x = 1 - 0.7
    s = after(s, at_vp, jnp.float32(p), jnp.bool_(False), jnp.bool_(False), P)
    assert int(s.vlm_presence_queries) == 1
    assert bool(s.has_target) == confirmed and bool(s.objects.rejected[0]) == (not confirmed)
    assert bool(s.done) == confirmed  # 0.7 m from the target < r_goal: STOP at once
    if confirmed:
        np.testing.assert_allclose(s.target, [1.0, 0, 0.5])


def test_verify_and_set_target_rejects_unless_confirmed():
    objects = O.absorb(O.empty_objects(2), jnp.array([[1.0, 2.0, 0.5]]), jnp.array([True]), 0.5)
    yes, no = jnp.bool_(True), jnp.bool_(False)
    out, ok, x = O.verify_and_set_target(objects, jnp.int32(0), yes, no, 0.9, 0.7)
    assert bool(ok) and not bool(out.rejected[0])
    np.testing.assert_allclose(x, [1.0, 2.0, 0.5])
    for query, dropped, p in ((yes, no, 0.7), (no, yes, 0.9)):  # not above / never verified
        out, ok, _ = O.verify_and_set_target(objects, jnp.int32(0), query, dropped, p, 0.7)
        assert not bool(ok) and bool(out.rejected[0])


def test_emergency_rounds_halve_g_min_then_fail():
    s, pose, no = M.init_state(CFG), jnp.array([1.0, 2.0, 0.0]), jnp.bool_(False)
    for rnd in range(int(P.n_emergency)):
        s, ok = select(s, pose, P)
        assert bool(ok) and int(s.emergency_count) == rnd + 1
        assert float(s.g_min_scale) == 0.5 ** rnd
        np.testing.assert_allclose(s.heading[:3], [np.pi / 2, -np.pi / 2, -np.pi], atol=1e-6)
        for _ in range(3):  # the test turns straight to each selected rotation's heading
            h = s.heading[s.selected]
            s = after(s, jnp.array([1.0, 2.0, h]), 0.0, no, no, P)
            s, _ = select(s, pose, P) if bool(s.valid.any()) else (s, None)
        assert not bool(s.valid.any())
    s, ok = select(s, pose, P)
    assert not bool(ok) and bool(s.done) and int(s.failure) == M.FAIL_NO_FRONTIERS


def test_exploration_frontier_ends_emergency():
    s, _ = select(M.init_state(CFG), jnp.zeros(3), P)
    s = s.replace(valid=s.valid & False, selected=jnp.int32(-1))
    s, _ = select(s, jnp.zeros(3), P)
    assert float(s.g_min_scale) == 0.5
    s = merge(s, *_props([(3, 0, 0, 0.3, 1)]), P)  # 0.3 >= g_min * 0.5 passes the filter
    s, _ = select(s, jnp.zeros(3), P)
    assert int(s.emergency_count) == 0 and float(s.g_min_scale) == 1.0
