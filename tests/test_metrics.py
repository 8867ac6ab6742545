"""Habitat ObjectNav metrics: hand-worked episodes, bounds, and JAX vs the NumPy reference."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import metrics


@jax.jit
def _scan_metrics(pos, d, s, success_distance):
    def body(m, x):
        return metrics.update(m, *x), None
    m, _ = jax.lax.scan(body, metrics.init(pos[0], d[0]), (pos[1:], d[1:], s))
    return metrics.finalize(m, success_distance)


def run_jax(positions, stop_called, dtg, success_distance=0.1, extra_steps=0):
    """Runs the JAX updater over a trajectory in one compiled scan; ``extra_steps`` more STOP
    steps with random moves after a STOP mimic a batched loop that keeps stepping after the end."""
    positions = np.asarray(positions, np.float32)
    dtg = np.asarray(dtg, np.float32)
    stop = np.zeros(len(positions) - 1, bool)
    stop[-1] = stop_called
    if extra_steps:
        rng = np.random.default_rng(0)
        positions = np.concatenate([positions, rng.normal(size=(extra_steps, 2))], 0)
        dtg = np.concatenate([dtg, np.zeros(extra_steps, np.float32)])
        stop = np.concatenate([stop, np.ones(extra_steps, bool)])
    got = _scan_metrics(positions, dtg, stop, jnp.float32(success_distance))
    return {k: float(v) for k, v in got.items()}


# Each case: positions, stop_called, dtg per row, expected (success, spl, soft_spl).
HAND_CASES = [
    # Straight success: d0 = 1.0, three steps 0.25 + 0.25 + 0.5 = 1.0 then STOP (no move) at
    # dtg 0.05 < 0.1. L = 1.0 -> SPL = 1 * 1.0 / max(1.0, 1.0) = 1;
    # SoftSPL = max(0, 1 - 0.05/1.0) * 1 = 0.95.
    ([[0, 0], [0.25, 0], [0.5, 0], [1.0, 0], [1.0, 0]], True, [1.0, 0.75, 0.5, 0.05, 0.05],
     (1.0, 1.0, 0.95)),
    # Detour success: d0 = 1.0; path (0,0)->(0,1)->(1,1)->(1,0) has L = 3.0; STOP with dtg 0.
    # SPL = 1.0 / 3.0; SoftSPL = (1 - 0) * 1/3 = 1/3.
    ([[0, 0], [0, 1], [1, 1], [1, 0], [1, 0]], True, [1.0, 1.4, 1.0, 0.0, 0.0],
     (1.0, 1.0 / 3.0, 1.0 / 3.0)),
    # STOP too far: d0 = 2.0, one 0.5 m step, STOP at dtg 1.5 >= 0.1: Success = SPL = 0;
    # SoftSPL = (1 - 1.5/2.0) * 2.0 / max(2.0, 0.5) = 0.25.
    ([[0, 0], [0.3, 0.4], [0.3, 0.4]], True, [2.0, 1.5, 1.5], (0.0, 0.0, 0.25)),
    # Timeout at the goal: never calls STOP; path (0,0)->(2,0)->(2,1)->(2,0), L = 2 + 1 + 1 = 4,
    # ends at dtg 0 with d0 = 2.0. Success = 0 (no STOP); SoftSPL = (1 - 0/2) * 2.0 / 4.0 = 0.5.
    ([[0, 0], [2, 0], [2, 1], [2, 0]], False, [2.0, 0.5, 1.0, 0.0], (0.0, 0.0, 0.5)),
    # Overshoot: dtg at the end (3.0) exceeds d0 (1.0): soft success clamps to 0.
    ([[0, 0], [3, 0], [3, 0]], True, [1.0, 3.0, 3.0], (0.0, 0.0, 0.0)),
]


@pytest.mark.parametrize("case", HAND_CASES)
def test_hand_worked_episodes(case):
    pos, stop, dtg, (succ, spl, soft) = case
    for got in (metrics.habitat_metrics_np(pos, stop, dtg), run_jax(pos, stop, dtg)):
        assert got["success"] == pytest.approx(succ)
        assert got["spl"] == pytest.approx(spl, abs=1e-6)
        assert got["soft_spl"] == pytest.approx(soft, abs=1e-6)


def test_steps_after_stop_do_not_count():
    pos, stop, dtg, (succ, spl, soft) = HAND_CASES[1]
    got = run_jax(pos, stop, dtg, extra_steps=5)
    assert got["spl"] == pytest.approx(spl, abs=1e-6)
    assert got["num_steps"] == len(pos) - 1
    assert got["path_length"] == pytest.approx(3.0)


def test_success_distance_is_strict_and_traced():
    pos, dtg = [[0, 0], [1, 0], [1, 0]], [1.0, 0.1, 0.1]
    assert run_jax(pos, True, dtg)["success"] == 0.0  # DTG < 0.1 is strict
    assert run_jax(pos, True, dtg, success_distance=0.2)["success"] == 1.0


def test_random_trajectories_jax_matches_numpy():
    rng = np.random.default_rng(1)
    for _ in range(30):
        t = int(rng.choice([2, 9, 40]))  # few lengths: few compilations
        pos = np.cumsum(rng.normal(scale=0.2, size=(t, 2)), 0).astype(np.float32)
        dtg = rng.uniform(0.0, 0.3, size=t).astype(np.float32)
        dtg[0] = rng.uniform(0.5, 5.0)
        stop = bool(rng.integers(0, 2))
        ref = metrics.habitat_metrics_np(pos, stop, dtg)
        got = run_jax(pos, stop, dtg, extra_steps=3 * stop)
        for k in ref:
            assert got[k] == pytest.approx(ref[k], rel=1e-5, abs=1e-5), k
        assert got["spl"] <= got["success"] + 1e-7
        assert 0.0 <= got["soft_spl"] <= 1.0
        assert 0.0 <= got["spl"] <= 1.0


def test_degenerate_d0_gives_zero():
    for d0 in (0.0, np.inf):
        got = run_jax([[0, 0], [0, 0]], True, [d0, 0.0])
        assert got["spl"] == 0.0 and got["soft_spl"] == 0.0
        assert metrics.habitat_metrics_np([[0, 0], [0, 0]], True, [d0, 0.0])["spl"] == 0.0


def test_paper_success_matches_numpy():
    rng = np.random.default_rng(2)
    fn = jax.jit(metrics.paper_success)
    for _ in range(50):
        o = 6
        lo = rng.uniform(-3, 3, size=(o, 3))
        aabb = np.concatenate([lo, lo + rng.uniform(0.2, 1.0, size=(o, 3))], 1).astype(np.float32)
        goal, vis = rng.random(o) < 0.5, rng.random(o) < 0.5
        pos = rng.uniform(-4, 4, size=2).astype(np.float32)
        stop = bool(rng.integers(0, 2))
        want = metrics.paper_success_np(stop, pos, aabb, goal, vis)
        assert float(fn(jnp.bool_(stop), pos, aabb, goal, vis)) == want


def test_paper_success_hand_case():
    # chair footprint x in [1, 2], y in [0, 1]; stop at (2.6, 0.5): 0.6 m from it -> success when
    # visible; stop at (3.1, 0.5): 1.1 m -> fail; invisible instance -> fail.
    aabb = np.array([[1, 0, 0, 2, 1, 1]], np.float32)
    yes = np.array([True])
    assert float(metrics.paper_success(True, np.array([2.6, 0.5]), aabb, yes, yes)) == 1.0
    assert float(metrics.paper_success(True, np.array([3.1, 0.5]), aabb, yes, yes)) == 0.0
    assert float(metrics.paper_success(True, np.array([2.6, 0.5]), aabb, yes, ~yes)) == 0.0
    assert float(metrics.paper_success(False, np.array([2.6, 0.5]), aabb, yes, yes)) == 0.0
