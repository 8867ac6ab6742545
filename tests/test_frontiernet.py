"""ofjax/frontiernet.py and frontiernet_convert.py against the original layout and a torch module.

* The torch reference (tests/torch_frontiernet.py) has exactly the checkpoint's keys and shapes
  (the key list in shared/reference); ``torch_shapes`` agrees with it for both encoders, and
  the value counts are pinned.
* Parity: random torch weights, BatchNorm affines and running statistics, converted with
  ``torch_to_flax``; df and logits match torch's eval-mode forward (relative error < 1e-4) at
  64 x 64 for both encoders and once at 320 x 320. A swapped mean / var, scale / bias, kernel
  transpose or skip order moves them far past that.
* Converter: errors name every bad key at once; a state dict nested under "state_dict" or
  "model" converts alike; num_batches_tracked is optional. ``load_checkpoint`` reads plain and
  nested files without running code in them.
* Save / load round trip; the CLI end to end on a .pth written here (convert, eval against
  torch, one-line errors). ``train=True`` normalises with batch statistics and updates them.
"""
from __future__ import annotations

import dataclasses
import math
import re
import sys
from pathlib import Path

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest
import torch

import torch_frontiernet as tf
import sparse_batch
from experiments import cli
from ofjax import frontiernet as fn
from ofjax import frontiernet_convert as fc
from test_pointnav import OpensFile, _one_error_line, assert_round_trip, rel_err

_KEYS = "reference/frontiernet_state_dict_keys.txt"
_PLACES = [Path(__file__).resolve().parents[1] / "shared" / _KEYS, Path("/work/shared") / _KEYS]
KEYS_FILE = next((p for p in _PLACES if p.exists()), _PLACES[0])
# State-dict values without num_batches_tracked: params plus BatchNorm running statistics.
VALUES = {"resnet34": 24_552_588, "resnet18": 14_437_004}
TOL = 1e-4
CFG64 = fn.FrontierNetConfig(input_size=64)


def key_file() -> dict[str, tuple[int, ...]]:
    """key -> shape, in the file's order."""
    shapes = {}
    for line in KEYS_FILE.read_text().splitlines():
        m = re.fullmatch(r"(\S+) \(([\d, ]*)\)", line.strip())
        if m:
            shapes[m[1]] = tuple(int(v) for v in m[2].split(",") if v.strip())
    return shapes


def numpy_state(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in model.state_dict().items()}


def torch_forward(model, rgbd: np.ndarray):
    """(df (N, S, S), logits (N, S, S, C)) of the torch module on NHWC input."""
    with torch.no_grad():
        df, logits = model(torch.from_numpy(rgbd).permute(0, 3, 1, 2))
    return df[:, 0].numpy(), logits.permute(0, 2, 3, 1).numpy()


def shapes_of(tree):
    return jax.tree.map(lambda a: tuple(a.shape), tree)


@pytest.fixture(scope="module")
def r34():
    """(torch model, converted variables, 64 x 64 inputs, torch outputs) for resnet34."""
    model = tf.randomize(tf.TwoHeadUnet("resnet34"), seed=1)
    variables = fc.torch_to_flax(numpy_state(model), CFG64)
    x = np.random.default_rng(2).random((2, 64, 64, 4), dtype=np.float32)
    return model, variables, x, torch_forward(model, x)


# --- layout ----------------------------------------------------------------------------------


@pytest.mark.skipif(not KEYS_FILE.exists(), reason=f"{KEYS_FILE} not available")
def test_torch_reference_has_the_checkpoint_layout():
    shapes = key_file()
    sd = tf.TwoHeadUnet("resnet34").state_dict()
    assert list(sd) == list(shapes)
    assert {k: tuple(v.shape) for k, v in sd.items()} == shapes
    assert fc.torch_shapes(fn.FrontierNetConfig()) == shapes
    assert list(fc.torch_shapes(fn.FrontierNetConfig())) == list(shapes)


@pytest.mark.parametrize("encoder", ["resnet34", "resnet18"])
def test_value_counts_and_converted_tree(encoder):
    cfg = fn.FrontierNetConfig(encoder=encoder)
    sd = {k: tuple(v.shape) for k, v in tf.TwoHeadUnet(encoder).state_dict().items()}
    assert fc.torch_shapes(cfg) == sd
    counted = {k: s for k, s in sd.items() if not k.endswith("num_batches_tracked")}
    assert sum(math.prod(s) for s in counted.values()) == VALUES[encoder]
    abstract = fn.abstract_variables(cfg)
    assert fn.param_count(abstract) == VALUES[encoder]
    converted = fc.torch_to_flax({k: np.zeros(s, np.float32) for k, s in sd.items()}, cfg)
    assert shapes_of(converted) == shapes_of(abstract)


# --- parity ----------------------------------------------------------------------------------


def test_parity_resnet34(r34):
    _, variables, x, (df, logits) = r34
    got_df, got_logits = fn.predict_jit(variables, x, cfg=CFG64)
    assert got_df.shape == (2, 64, 64) and got_logits.shape == (2, 64, 64, 11)
    assert rel_err(got_df, df) < TOL
    assert rel_err(got_logits, logits) < TOL
    assert (df > 0).mean() > 0.2  # the final ReLU leaves enough of the field to compare


def test_parity_resnet34_at_320(r34):
    model, variables, _, _ = r34
    # batch 2, as the CLI test's calls: one compilation serves both
    x = np.random.default_rng(3).random((2, 320, 320, 4), dtype=np.float32)
    df, logits = torch_forward(model, x)
    got_df, got_logits = fn.predict_jit(variables, x, cfg=fn.FrontierNetConfig())
    assert rel_err(got_df, df) < TOL
    assert rel_err(got_logits, logits) < TOL


def test_parity_resnet18():
    cfg = dataclasses.replace(CFG64, encoder="resnet18")
    model = tf.randomize(tf.TwoHeadUnet("resnet18"), seed=4)
    x = np.random.default_rng(5).random((1, 64, 64, 4), dtype=np.float32)
    df, logits = torch_forward(model, x)
    got_df, got_logits = fn.predict_jit(fc.torch_to_flax(numpy_state(model), cfg), x, cfg=cfg)
    assert rel_err(got_df, df) < TOL
    assert rel_err(got_logits, logits) < TOL


def test_train_mode_uses_and_updates_batch_statistics(r34):
    _, variables, x, (df, _) = r34
    train = jax.jit(lambda v, x: fn.FrontierNet(CFG64).apply(v, x, train=True,
                                                            mutable=["batch_stats"]))
    (train_df, _), updates = train(variables, x)
    assert np.abs(np.asarray(train_df) - df).max() > 1e-2
    old = variables["batch_stats"]["encoder"]["bn1"]["mean"]
    new = updates["batch_stats"]["encoder"]["bn1"]["mean"]
    assert new.shape == old.shape and np.abs(np.asarray(new) - old).max() > 1e-4


def test_config_checks():
    with pytest.raises(ValueError, match="unknown encoder"):
        fn.FrontierNetConfig(encoder="resnet50")
    with pytest.raises(ValueError, match="multiple of 32"):
        fn.FrontierNetConfig(input_size=100)
    with pytest.raises(ValueError, match="rgbd must be"):
        fn.predict(fn.abstract_variables(CFG64), jnp.zeros((1, 32, 32, 4)), CFG64)


def conv_frames(jaxpr) -> list[int]:
    """Leading (frame) extent of every convolution's input in a jaxpr, nested bodies included."""
    sizes = [e.invars[0].aval.shape[0] for e in jaxpr.eqns
             if e.primitive.name == "conv_general_dilated"]
    for sub in jax.extend.core.subjaxprs(jaxpr):
        sizes += conv_frames(sub)
    return sizes


def test_predict_bounded_caps_frames_and_matches_predict(r34):
    """At most max_frames frames meet in one convolution, alone, vmapped and inside a
    sparse_batch block of vmapped episodes, and the outputs are predict's."""
    _, variables, _, _ = r34
    x = np.random.default_rng(3).random((3, 2, 64, 64, 4), dtype=np.float32)
    want = fn.predict_jit(variables, x.reshape(6, 64, 64, 4), cfg=CFG64)

    def bounded(x, m):
        return fn.predict_bounded(variables, x, CFG64, m)
    on = jnp.ones(3, bool)
    ways = {  # name -> (function, its arguments, max_frames)
        "alone": (lambda x: bounded(x.reshape(6, 64, 64, 4), 4), (x,), 4),
        "vmapped": (jax.vmap(lambda e: bounded(e, 3)), (x,), 3),
        # blocks of 3 and 2 episodes: 6 frames = a group of 4 and the 2 left; 4 frames
        "sparse block": (jax.vmap(lambda p, e: sparse_batch.cond(
            p, lambda e: bounded(e, 4), e, min_batch=1, levels=2, ratio=2)), (on, x), 4),
    }
    for name, (f, args, m) in ways.items():
        frames = conv_frames(jax.make_jaxpr(f)(*args).jaxpr)
        assert frames and max(frames) <= m, (name, sorted(set(frames)))
    # Each compile of the network costs seconds on the CPU: the values once, on the path
    # with the most folding (vmap, a block, groups and a remainder).
    f, args, _ = ways["sparse block"]
    for g, w in zip(jax.jit(f)(*args), want):  # another convolution batch: rounding only
        assert rel_err(np.asarray(g).reshape(w.shape), np.asarray(w)) < TOL
    # The reference: plain predict under vmap puts all six frames through at once.
    assert max(conv_frames(jax.make_jaxpr(jax.vmap(
        lambda e: fn.predict(variables, e, CFG64)))(x).jaxpr)) == 6
    with pytest.raises(ValueError, match="max_frames"):
        bounded(x[0], 0)


def test_bfloat16_is_the_same_network_rounded(r34):
    """bfloat16 moves the outputs (so it really computes in it) by a few percent of their range
    (a wrong cast or layout moves them by their whole range) and keeps the decoding."""
    _, variables, x, (df, logits) = r34
    got = fn.predict_bounded(variables, x, CFG64, 8, "bfloat16")
    assert all(o.dtype == jnp.float32 for o in got)
    for g, w in zip(got, (df, logits)):
        assert 1e-3 < rel_err(g, w) < 0.15
    m_got, _ = fn.decode(*got, CFG64)
    m_want, _ = fn.decode(jnp.asarray(df), jnp.asarray(logits), CFG64)
    assert np.mean(np.asarray(m_got) == np.asarray(m_want)) > 0.95
    assert np.mean(np.asarray(got[1]).argmax(-1) == logits.argmax(-1)) > 0.95
    with pytest.raises(ValueError, match="dtype"):
        fn.predict_bounded(variables, x, CFG64, 8, "float16")


# --- converter -------------------------------------------------------------------------------


def test_converter_names_every_bad_key():
    cfg = fn.FrontierNetConfig()
    sd = {k: np.zeros(s, np.float32) for k, s in fc.torch_shapes(cfg).items()}
    del sd["df_regression_head.6.bias"]
    del sd["encoder.layer3.4.bn2.running_var"]
    sd["module.encoder.extra.weight"] = np.zeros(3, np.float32)
    sd["decoder.blocks.0.conv1.0.weight"] = np.zeros((256, 512, 3, 3), np.float32)
    with pytest.raises(ValueError) as e:
        fc.torch_to_flax(sd, cfg)
    msg = str(e.value)
    for name in ["df_regression_head.6.bias", "encoder.layer3.4.bn2.running_var",
                 "module.encoder.extra.weight",
                 "decoder.blocks.0.conv1.0.weight (256, 512, 3, 3)"]:
        assert name in msg
    assert "\n" not in msg


def test_nested_state_dicts_and_optional_counters(r34):
    model, variables, _, _ = r34
    sd = numpy_state(model)
    bare = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    for holder in ({"state_dict": sd, "epoch": 3}, {"model": sd}, bare):
        got = fc.torch_to_flax(holder, CFG64)
        assert jax.tree.structure(got) == jax.tree.structure(variables)
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(got),
                                                        jax.tree.leaves(variables)))


def test_load_checkpoint_plain_nested_and_safe(tmp_path, r34):
    model = r34[0]
    ref = numpy_state(model)
    for i, obj in enumerate([model.state_dict(),
                             {"model": model.state_dict(), "optimizer": {"lr": 1e-3},
                              "hook": OpensFile(str(tmp_path / "pwned"))}]):
        torch.save(obj, tmp_path / f"c{i}.pth")
        sd = fc.load_checkpoint(str(tmp_path / f"c{i}.pth"))
        assert list(sd) == list(ref) and all(np.array_equal(sd[k], ref[k]) for k in ref)
    assert not (tmp_path / "pwned").exists()
    torch.save([1, 2], tmp_path / "list.pth")
    with pytest.raises(ValueError, match="expected a state dict"):
        fc.load_checkpoint(str(tmp_path / "list.pth"))


def test_save_load_round_trip(tmp_path, r34):
    # decoder_channels and gain_edges are tuples: JSON lists must come back as tuples
    assert_round_trip(fc, r34[1], dataclasses.replace(CFG64, max_depth=4.0),
                      str(tmp_path / "w"))


# --- CLI -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def converted(r34, tmp_path_factory):
    """(weights folder from `ofjax frontiernet convert`, a folder for files) for r34's model."""
    d = tmp_path_factory.mktemp("frontiernet_cli")
    torch.save(r34[0].state_dict(), d / "ckpt.pth")
    assert cli.main(["frontiernet", "convert", str(d / "ckpt.pth"), str(d / "weights")]) == 0
    return d / "weights", d


def test_cli_eval_matches_torch(r34, converted):
    weights, d = converted
    x = np.random.default_rng(6).random((3, 320, 320, 4), dtype=np.float32)
    df, logits = torch_forward(r34[0], x)
    np.savez(d / "in.npz", rgbd=x)
    assert cli.main(["frontiernet", "eval", "--weights", str(weights), "--inputs",
                     str(d / "in.npz"), "--out", str(d / "out.npz"), "--batch", "2"]) == 0
    with np.load(d / "out.npz") as out:
        assert out["df"].shape == (3, 320, 320) and out["logits"].shape == (3, 320, 320, 11)
        assert out["df"].dtype == np.float32 and out["logits"].dtype == np.float32
        assert rel_err(out["df"], df) < TOL
        assert rel_err(out["logits"], logits) < TOL


def test_cli_bad_inputs(converted, capsys, monkeypatch):
    weights, d = converted
    good = np.zeros((1, 320, 320, 4), np.float32)
    bad = [({"depth": good}, "lacks rgbd"),
           ({"rgbd": good[:, :64]}, "rgbd must be (N, 320, 320, 4)"),
           ({"rgbd": good.astype(np.float64)}, "rgbd must be float32"),
           ({"rgbd": good + 2.0}, "[0, 1]")]
    for i, (arrays, needle) in enumerate(bad):
        np.savez(d / f"bad{i}.npz", **arrays)
        _one_error_line(capsys, ["frontiernet", "eval", "--weights", str(weights), "--inputs",
                                 str(d / f"bad{i}.npz"), "--out", str(d / "o.npz")], needle)
    (d / "junk.npz").write_text("not an archive")
    _one_error_line(capsys, ["frontiernet", "eval", "--weights", str(weights), "--inputs",
                             str(d / "junk.npz"), "--out", str(d / "o.npz")], "cannot read")
    _one_error_line(capsys, ["frontiernet", "eval", "--weights", str(d / "nowhere"), "--inputs",
                             str(d / "bad0.npz"), "--out", str(d / "o.npz")], "config.json")
    torch.save({"state_dict": {"df_regression_head.6.bias": torch.zeros(1)}}, d / "part.pth")
    _one_error_line(capsys, ["frontiernet", "convert", str(d / "part.pth"), str(d / "w2")],
                    "missing keys: decoder.blocks.0.conv1.0.weight")
    _one_error_line(capsys, ["frontiernet", "convert", str(d / "part.pth"), str(d / "w2"),
                             "--encoder", "resnet50"], "unknown encoder")
    monkeypatch.setitem(sys.modules, "torch", None)  # as if torch were not installed
    _one_error_line(capsys, ["frontiernet", "convert", str(d / "part.pth"), str(d / "w2")],
                    "pip install 'ofjax[convert]'")
