"""experiments.train.train_pointnav: a tiny run, resumed, with its log, curves, weights and eval."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from experiments import cli
from experiments.train import train_pointnav as tp
from policies import pointnav, ppo
from policies.pointnav_convert import load_params
from sims import pointnav_task as pt
from sims.render import Camera

TINY = tp.TrainConfig(
    envs=2, iterations=1, minutes=5, checkpoint_every=1, eval_houses=1,
    policy=pointnav.PointNavConfig(input_size=64, base_planes=8, norm_groups=4, hidden_size=16),
    task=pt.PointNavTaskConfig(camera=Camera(width=64, height=64), max_steps=8,
                               episodes_per_house=2),
    ppo=ppo.PPOConfig(rollout_steps=4, minibatches=2))


def test_train_resume_log_weights_and_eval(tmp_path):
    out = str(tmp_path / "run")
    first = tp.train(TINY, out, progress=False)
    assert first["iterations"] == 1 and first["eval/episodes"] == 2
    w1, _ = load_params(out + "/weights")
    # A second run with a larger target resumes from the checkpoint instead of starting over.
    second = tp.train(dataclasses.replace(TINY, iterations=3), out, progress=False)
    assert second["iterations"] == 3 and second["this_run_iterations"] == 2
    assert second["env_steps"] == 3 * TINY.envs * TINY.ppo.rollout_steps
    rows = [json.loads(line) for line in open(out + "/log.jsonl")]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert all(np.isfinite(r["loss/value"]) and 0 <= r["nav/success"] <= 1 for r in rows)
    w3, cfg = load_params(out + "/weights")
    assert cfg == TINY.policy
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(w1), jax.tree.leaves(w3)))
    assert (tmp_path / "run" / "curves.png").stat().st_size > 1000
    assert 0.0 <= second["eval/success"] <= 1.0 and 0.0 <= second["eval/spl"] <= 1.0
    # A new run folder warm-started from those weights begins at exactly them.
    # ... and with --iterations 0 it only scores them: the held-out result of the run they
    # came from (`ofjax pointnav train --iterations 0 --init DIR`)
    warm = dataclasses.replace(TINY, iterations=0, init=out + "/weights")
    scored = tp.train(warm, str(tmp_path / "warm"), progress=False)
    assert scored["iterations"] == 0
    for k in ("eval/episodes", "eval/success", "eval/spl", "eval/sampled_success",
              "eval/sampled_spl"):
        assert scored[k] == second[k], k
    w0, _ = load_params(str(tmp_path / "warm" / "weights"))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(w3), jax.tree.leaves(w0)))
    other = dataclasses.replace(warm, policy=dataclasses.replace(TINY.policy, hidden_size=8))
    with pytest.raises(ValueError, match="policy, not the"):
        tp.train(other, str(tmp_path / "other"), progress=False)


@pytest.mark.parametrize("flags, match", [
    (["--input-size", "200"], "exceeds the sensor"),
    (["--resolution", "abc"], "bad --resolution"),
    (["--envs", "0"], "must be positive"),
    (["--iterations", "-1"], "must not be negative")])
def test_bad_training_flags(tmp_path, capsys, flags, match):
    assert cli.main(["pointnav", "train", "--out", str(tmp_path)] + flags) == 2
    assert match in capsys.readouterr().err


def test_sampled_evaluation_is_argmax_when_the_policy_is_certain():
    """An actor that puts all its mass on one action samples that action, so the sampled and
    argmax evaluations agree episode by episode; a flat actor's sampled evaluation is the same
    on a second call (a fixed key per pool episode)."""
    params = pointnav.init_params(jax.random.PRNGKey(0), TINY.policy)
    env = tp.make_env(TINY, tp.EVAL_HOUSE_OFFSET, TINY.eval_houses)  # train's: no new compile

    def with_actor(bias):
        actor = {"kernel": np.zeros_like(params["actor"]["kernel"]),
                 "bias": np.asarray(bias, np.float32)}
        return {**params, "actor": actor}

    forward = with_actor([-1e4, 1e4, -1e4, -1e4])  # always MOVE_FORWARD
    a, s = (tp.evaluate(forward, env, TINY.programs, sampled) for sampled in (False, True))
    np.testing.assert_array_equal(a["success"], s["success"])
    np.testing.assert_allclose(a["spl"], s["spl"])
    flat = with_actor([0.0, 0.0, 0.0, 0.0])
    one, two = (tp.evaluate(flat, env, TINY.programs, True) for _ in range(2))
    np.testing.assert_array_equal(one["success"], two["success"])
    np.testing.assert_array_equal(one["spl"], two["spl"])
