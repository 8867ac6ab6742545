"""The learned frontier detector in the episode loop: `ofjax run --frontiers learned
--frontier-weights DIR`.

The network is a resnet18 FrontierNet at 64 x 64 with random weights, its heads' biases raised
so that every pixel is a frontier of the top gain class (random heads mark none, and then no
slot would be valid and nothing would be compared); the sensor is 48 x 36, so the
preprocessing resizes up to the network's input.

* ``loop.observe``, vmapped over episodes as the loop runs it, hands the agent exactly the
  Frontiers of ``learned_frontiers.detect`` on the batch of rendered keyframes, with each
  episode's own g_min (the manager's threshold times its relaxation scale), also when the
  loop puts one frame at a time through the network (``network_frames``).
* End to end through the CLI: the run finishes, writes its results, records the detector in
  summary.json and config.json, and its agents asked about the network's frontiers; the flag
  pair and folders that hold no FrontierNet weights are one-line errors.
"""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli

from experiments.eval import loop, runner
from ofjax import frontiernet as fn
from ofjax import learned_frontiers as lf
from ofjax.frontiernet_convert import save_params
from ofjax.manager import default_params
from sims import episodes as ep_lib
from sims import objectnav_episodes
from sims.render import intrinsics

NET = fn.FrontierNetConfig(input_size=64, encoder="resnet18")
RESOLUTION = (48, 36)


def frontier_everywhere(variables):
    """``variables`` with the distance head's output raised past 3.5 (decoded distance < 0.3 m
    at every pixel) and the gain head's top class (29.6 m^3) winning everywhere."""
    variables = jax.tree.map(lambda x: x, variables)  # new containers: the edits stay local
    heads = variables["params"]
    heads["df_head"]["out"]["bias"] = heads["df_head"]["out"]["bias"] + 5.0
    heads["gain_head"]["out"]["bias"] = heads["gain_head"]["out"]["bias"].at[-1].add(50.0)
    return variables


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("frontiernet") / "w")
    save_params(frontier_everywhere(fn.init_variables(jax.random.key(0), cfg=NET)), NET, out)
    return out


@pytest.mark.parametrize("sparse_min_batch", [32, 1])
def test_the_loop_hands_the_agent_the_networks_frontiers(weights_dir, sparse_min_batch):
    # One frame per network call inside the loop (its vmap and sparse blocks folded into
    # groups), against detect on the whole batch at once; with min batch 1 the keyframes go
    # through the network one group of network_frames at a time (sparse_batch.cond's groups).
    cfg = runner.RunConfig(episodes=2, width=RESOLUTION[0], height=RESOLUTION[1],
                           frontiers="learned", frontier_weights=weights_dir, network_frames=1)
    chunks, rows, _ = runner.select_episodes(cfg, ep_lib.EpisodeConfig())
    truth, start, _ = objectnav_episodes.episode_inputs(chunks, rows)
    lcfg = dataclasses.replace(cfg.loop_config(truth.goal_field.shape[-2:]),
                               sparse_min_batch=sparse_min_batch)
    assert lcfg.agent.frontiers == "learned" and lcfg.agent.frontiernet == NET
    assert lcfg.agent.learned == lf.LearnedFrontierConfig(network_frames=1)
    variables, _ = runner.detector_weights(weights_dir)
    s = jax.jit(jax.vmap(lambda tr, p, k: loop.reset(tr, p, k, lcfg),
                         in_axes=(loop.TRUTH_AXES, 0, 0)))(
        truth, jnp.asarray(start), jax.random.split(jax.random.PRNGKey(0), 2))
    # Episode 1's threshold is out of reach: its slots must all drop, episode 0's must not.
    scale = jnp.array([1.0, 1e6], jnp.float32)
    s = s.replace(agent=s.agent.replace(manager=s.agent.manager.replace(g_min_scale=scale)))
    params = loop.LoopParams(default_params(), None, variables)
    observe = jax.jit(jax.vmap(lambda tr, s, pa: loop.observe(tr, s, pa, lcfg),
                               in_axes=(loop.TRUTH_AXES, 0, loop.params_axes())))
    obs = observe(truth, s, params)
    want = lf.detect(variables, obs.frame.rgb, obs.frame.depth, obs.T_wc,
                     intrinsics(lcfg.camera), NET, lf.LearnedFrontierConfig(),
                     g_min=default_params().g_min * scale)
    got = obs.frontiers
    assert np.asarray(want.valid[0]).any() and not np.asarray(want.valid[1]).any()
    np.testing.assert_array_equal(np.asarray(got.valid), np.asarray(want.valid))
    for name in ("pix", "pos", "heading", "gain"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)),
                                   np.asarray(getattr(want, name)), atol=1e-5, err_msg=name)


RUN = ["run", "--episodes", "2", "--max-steps", "12", "--plots", "0", "--no-progress",
       "--resolution", "x".join(map(str, RESOLUTION))]


def test_ofjax_run_with_the_learned_detector(tmp_path, weights_dir, capsys):
    out = tmp_path / "run"
    assert cli.main(RUN + ["--frontiers", "learned", "--frontier-weights", weights_dir,
                           "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and sum(r["vlm_queries"] for r in rows) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frontiers"] == "learned" and summary["episodes"] == 2
    config = json.loads((out / "config.json").read_text())
    assert config["run"]["frontier_weights"] == weights_dir
    assert config["loop"]["agent"]["frontiers"] == "learned"
    assert config["loop"]["agent"]["frontiernet"]["input_size"] == NET.input_size
    # Errors: the pair of flags, a folder without weights, another network's weights.
    assert cli.main(RUN + ["--frontiers", "learned"]) == 2
    assert "go together" in capsys.readouterr().err
    assert cli.main(RUN + ["--frontier-weights", weights_dir]) == 2
    assert "go together" in capsys.readouterr().err
    assert cli.main(RUN + ["--frontiers", "learned", "--frontier-weights", str(tmp_path)]) == 2
    assert "no FrontierNet weights" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"hidden_size": 16}))
    assert cli.main(RUN + ["--frontiers", "learned", "--frontier-weights", str(other)]) == 2
    err = capsys.readouterr().err
    assert "--frontier-weights" in err and "hidden_size" in err and len(err.splitlines()) == 1
