"""policies.pointnav_controller, and `ofjax run --controller pointnav --weights DIR`."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli
from policies import pointnav
from policies import pointnav_controller as pc
from policies.mapping_planner import IDLE_ACTION
from policies.pointnav_convert import save_params

TINY = pointnav.PointNavConfig(input_size=64, base_planes=8, norm_groups=4, hidden_size=16)
CFG = pc.ControllerConfig(policy=TINY)


@pytest.fixture(scope="module")
def weights():
    return pointnav.init_params(jax.random.PRNGKey(0), TINY)


@pytest.fixture(scope="module")
def act():
    return jax.jit(lambda w, s, d, p, g, gy, uy: pc.act(w, s, d, p, g, gy, uy, CFG))


def _depth(seed=0):
    return jnp.asarray(np.random.default_rng(seed).uniform(0.0, 5.0, (72, 96)), jnp.float32)


def test_steps_toward_a_far_goal_and_keeps_its_memory(weights, act):
    s = pc.init(CFG)
    pose, goal = jnp.array([0.0, 0.0, 0.0]), jnp.array([4.0, 1.0])
    s1, action, info = act(weights, s, _depth(), pose, goal, 0.0, False)
    assert int(action) in (1, 2, 3) and not bool(info["unreachable"])
    assert bool(s1.started) and np.any(np.asarray(s1.hidden) != 0)
    assert int(s1.prev_action) == int(action)  # the policy sees what was executed
    # Same goal: the state carries over; a goal moved by > 0.1 m restarts it (VLFM).
    moved = s1.replace(goal=goal + jnp.array([0.5, 0.0]))
    fresh, _, _ = act(weights, s, _depth(1), pose, goal, 0.0, False)
    restarted, _, _ = act(weights, moved, _depth(1), pose, goal, 0.0, False)
    carried, _, _ = act(weights, s1, _depth(1), pose, goal, 0.0, False)
    np.testing.assert_allclose(np.asarray(restarted.hidden), np.asarray(fresh.hidden), atol=1e-6)
    assert not np.allclose(np.asarray(carried.hidden), np.asarray(fresh.hidden), atol=1e-6)


def test_near_the_goal_it_arrives_turns_to_the_yaw_then_idles(weights, act):
    s = pc.init(CFG)
    pose, goal = jnp.array([1.0, 1.0, 0.0]), jnp.array([1.1, 1.0])
    _, action, info = act(weights, s, _depth(), pose, goal, jnp.pi / 2, True)
    assert bool(info["arrived"]) and not bool(info["aligned"]) and int(action) == 2  # turn left
    _, action, info = act(weights, s, _depth(), pose, goal, 0.0, True)
    assert bool(info["aligned"]) and int(action) == IDLE_ACTION


def test_sampled_actions_follow_the_policy_and_need_a_key(weights):
    """sample=True draws from softmax(logits): a certain actor gives its action, a flat one
    (over the three moves) gives each of them; a sampling controller without a key fails."""
    sample = dataclasses.replace(CFG, sample=True)
    pose, goal = jnp.array([0.0, 0.0, 0.0]), jnp.array([4.0, 1.0])

    # the weights are an argument, not closed-over constants: one compile for both actors
    step = jax.jit(jax.vmap(lambda w, k: pc.act(w, pc.init(sample), _depth(), pose, goal, 0.0,
                                                False, sample, k)[1], in_axes=(None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(3), 300)

    def actions(bias):
        w = {**weights, "actor": {"kernel": np.zeros_like(weights["actor"]["kernel"]),
                                  "bias": np.asarray(bias, np.float32)}}
        return np.asarray(step(w, keys))

    assert set(actions([-1e4, -1e4, 1e4, -1e4])) == {2}
    counts = np.bincount(actions([-1e4, 0.0, 0.0, 0.0]), minlength=4)
    assert counts[0] == 0 and np.all(counts[1:] > 60), counts  # ~100 each
    with pytest.raises(ValueError, match="needs a key"):
        pc.act(weights, pc.init(sample), _depth(), pose, goal, 0.0, False, sample)


def test_vmaps_over_episodes(weights):
    n = 3
    s = jax.vmap(lambda _: pc.init(CFG))(jnp.arange(n))
    depth = jnp.stack([_depth(i) for i in range(n)])
    poses = jnp.zeros((n, 3))
    goals = jnp.array([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.0]])
    batched = jax.jit(jax.vmap(lambda s, d, p, g: pc.act(weights, s, d, p, g, 0.0, False, CFG)))
    s, actions, _ = batched(s, depth, poses, goals)
    one = jax.jit(lambda s, d, p, g: pc.act(weights, s, d, p, g, 0.0, False, CFG))
    single = [one(pc.init(CFG), depth[i], poses[i], goals[i]) for i in range(n)]
    assert [int(a) for a in actions] == [int(x[1]) for x in single]
    for i in range(n):
        np.testing.assert_allclose(np.asarray(s.hidden[i]), np.asarray(single[i][0].hidden),
                                   rtol=1e-4, atol=1e-5)


RUN = ["run", "--episodes", "2", "--max-steps", "12", "--plots", "0", "--no-progress"]


def test_ofjax_run_with_the_pointnav_controller(tmp_path, weights, capsys):
    save_params(weights, TINY, str(tmp_path / "w"))
    out = tmp_path / "run"
    assert cli.main(RUN + ["--resolution", "96x72", "--controller", "pointnav", "--weights",
                           str(tmp_path / "w"), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "pointnav" and summary["episodes"] == 2
    config = json.loads((out / "config.json").read_text())
    assert config["loop"]["controller"] == "pointnav"
    assert config["loop"]["pointnav"]["policy"]["input_size"] == 64
    # Errors: weights without the controller, and a camera smaller than the network's input.
    for flags in (["--weights", str(tmp_path / "w")], ["--pointnav-sample"]):
        assert cli.main(RUN + flags) == 2
        assert "pass --controller pointnav" in capsys.readouterr().err
    assert cli.main(RUN + ["--resolution", "64x48", "--controller", "pointnav", "--weights",
                           str(tmp_path / "w")]) == 2
    assert "64x64 depth" in capsys.readouterr().err
    assert cli.main(RUN + ["--controller", "pointnav", "--weights", str(tmp_path)]) == 2
    assert "no PointNav weights" in capsys.readouterr().err


def test_the_shipped_policy_is_the_default_pointnav_weights():
    """policies/weights/pointnav_mjx (PPO-trained here, float16 on disk) loads as the float32
    network its config names, and is what `--controller pointnav` drives with when no --weights
    is given."""
    from experiments.eval import runner
    cfg = runner.RunConfig(controller="pointnav")
    assert cfg.weights == runner.SHIPPED_POINTNAV
    assert not cfg.loop_config((40, 40)).pointnav.sample
    sampled = runner.RunConfig(controller="pointnav", pointnav_sample=True)
    assert sampled.loop_config((40, 40)).pointnav.sample
    params, policy = runner.controller_weights(cfg.weights)
    assert policy == pointnav.PointNavConfig(backbone="resnet18", base_planes=32, input_size=112)
    leaves = jax.tree.leaves(params)
    assert all(leaf.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(leaf))) for leaf in leaves)
    assert min(cfg.width, cfg.height) >= policy.input_size  # the default camera is enough
