"""experiments.train.frontiernet_data and train_frontiernet: batches, a fixed-batch fit, a tiny
resumed run with its log, curves, weights and held-out scores, and the CLI's flag errors."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli
from experiments.train import frontiernet_data as fd
from experiments.train import train_frontiernet as tf
from ofjax import frontiernet as fnet
from ofjax.frontiernet_convert import load_params
from sims.render import Camera

DATA = fd.DataConfig(camera=Camera(width=40, height=30), trajectory_keyframes=2)
NET = fnet.FrontierNetConfig(input_size=32, encoder="resnet18",
                             decoder_channels=(16, 16, 8, 8, 8), head_channels=8)
TINY = tf.TrainConfig(houses=2, batch=2, iterations=3, minutes=5, checkpoint_every=1,
                      eval_houses=1, eval_keyframes=3, data=DATA, net=NET,
                      optim=tf.OptimConfig(warmup=0))


@pytest.fixture(scope="module")
def houses():
    return fd.make_house_set(DATA, tf.FIRST_TRAINING_HOUSE, 2)


def batches(hs, seed, n=3):
    w = fd.reset(hs, np.array([0, 1, 1]), jax.random.PRNGKey(seed), DATA)
    out = []
    for _ in range(n):
        w, b = fd.keyframes(hs, w, DATA, NET)
        out.append(jax.tree.map(np.asarray, b))
    return out


def test_batches_have_fixed_shapes_and_repeat_with_the_seed(houses):
    first, again, other = batches(houses, 0), batches(houses, 0), batches(houses, 1)
    for b in first:
        assert b.rgbd.shape == (3, 32, 32, 4) and b.rgbd.dtype == np.float32
        assert b.df.shape == (3, 32, 32) and b.gain.shape == (3, 32, 32)
        assert b.gain.dtype == np.int32 and b.valid.shape == (3,) and b.valid.all()
        assert b.rgbd.min() >= 0 and b.rgbd.max() <= 1 and np.isfinite(b.df).all()
        assert b.gain.min() >= 0 and b.gain.max() < NET.gain_classes
        # frontier pixels (class >= 1) are those within frontier_dist of a frontier cell
        d = 10 * (np.exp(-b.df.astype(np.float64)) - 1e-6)
        assert (d[b.gain > 0] < 0.3 + 1e-4).all() and (d[b.gain == 0] > 0.3 - 1e-4).all()
    for a, b in zip(first, again):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(x, y)
    assert not np.array_equal(first[-1].rgbd, other[-1].rgbd)
    assert any((b.gain > 0).any() for b in first + other)


FIRST_LOSS = {}  # dtype -> the first step's loss


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_loss_falls_on_a_fixed_batch(houses, dtype):
    batch = batches(houses, 0, n=1)[0]
    cfg = dataclasses.replace(TINY, optim=tf.OptimConfig(lr=3e-3, warmup=0, compute_dtype=dtype),
                              iterations=100).programs
    v = fnet.init_variables(jax.random.PRNGKey(0), NET)
    params, stats, opt = v["params"], v["batch_stats"], tf.optimizer(cfg).init(v["params"])
    step = jax.jit(tf.update, static_argnames="cfg")
    losses = []
    for _ in range(8):
        params, stats, opt, s = step(params, stats, opt, batch, cfg=cfg)
        losses.append(float(s["loss"]))
    assert all(b < a for a, b in zip(losses, losses[1:])) and losses[-1] < 0.9 * losses[0], losses
    # BatchNorm ran in training mode: the running statistics moved
    assert any(not np.allclose(a, b) for a, b in
               zip(jax.tree.leaves(stats), jax.tree.leaves(v["batch_stats"])))
    # mixed precision keeps float32 weights, optimiser state and statistics
    assert {a.dtype for a in jax.tree.leaves((params, stats, opt))
            if jnp.issubdtype(a.dtype, jnp.floating)} == {jnp.dtype("float32")}
    FIRST_LOSS[dtype] = losses[0]
    if len(FIRST_LOSS) == 2:  # the same first step, rounded: close, not equal
        a, b = FIRST_LOSS["float32"], FIRST_LOSS["bfloat16"]
        assert a != b and abs(a - b) < 0.05 * a, FIRST_LOSS


def test_train_resume_log_weights_and_eval(tmp_path):
    out = str(tmp_path / "run")
    # A budget shorter than one iteration: the run checkpoints after its first and stops.
    first = tf.train(dataclasses.replace(TINY, minutes=1e-4), out, progress=False)
    assert first["iterations"] == 1 and first["keyframes"] == 2 and "eval/recall" not in first
    v1, cfg = load_params(out + "/weights")
    assert cfg == NET
    # The next run resumes there (new walks at iteration 2) and finishes with the evaluation.
    second = tf.train(TINY, out, progress=False)
    assert second["iterations"] == 3 and second["this_run_iterations"] == 2
    assert second["eval/keyframes"] == 3
    assert all(0 <= second[f"eval/{k}"] <= 1 or np.isnan(second[f"eval/{k}"])
               for k in ("precision", "recall", "gain_accuracy"))
    rows = [json.loads(line) for line in open(out + "/log.jsonl")]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) and 0 <= r["frontier_fraction"] < 1 for r in rows)
    v3, _ = load_params(out + "/weights")
    for part in ("params", "batch_stats"):
        assert any(not np.array_equal(a, b) for a, b in
                   zip(jax.tree.leaves(v1[part]), jax.tree.leaves(v3[part])))
    assert (tmp_path / "run" / "curves.png").stat().st_size > 1000
    df, logits = fnet.predict_jit(v3, jnp.zeros((1, 32, 32, 4)), cfg=cfg)
    assert df.shape == (1, 32, 32) and logits.shape == (1, 32, 32, 11)


@pytest.mark.parametrize("flags, match", [
    (["--input-size", "100"], "multiple of 32"),
    (["--encoder", "vgg"], "unknown encoder"),
    (["--resolution", "abc"], "bad resolution"),
    (["--batch", "0"], "--batch must be positive"),
    (["--dtype", "float16"], "--dtype: compute_dtype must be one of"),
    (["--first-house", "99990", "--houses", "20"], "held out")])
def test_bad_training_flags(tmp_path, capsys, flags, match):
    assert cli.main(["frontiernet", "train", "--out", str(tmp_path)] + flags) == 2
    assert match in capsys.readouterr().err
