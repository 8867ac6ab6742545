"""policies/pointnav.py and pointnav_convert.py against habitat's layout and a torch reference.

* The torch reference (tests/torch_pointnav.py) has exactly the checkpoint's keys and shapes
  (the key list in shared/reference), and ``habitat_shapes`` agrees with it for both backbones.
* Parity: random torch weights (GroupNorm affines too) converted with ``torch_to_flax``; T steps
  with an episode restart in the middle for one environment; logits, values and the recurrent
  state match torch's step-by-step forward. Any layout slip (gate order, the C, H, W flatten,
  a transposed kernel, the goal's cos / sin, the action token) moves the logits far past 1e-4.
* Converter errors name every bad key at once; ``load_checkpoint`` reads a checkpoint whose
  config holds arbitrary objects without importing or calling them.
* Save / load round trip; the CLI end to end (convert, eval against torch, one-line errors).
* Area resize against cv2 / torch, ``preprocess_depth`` and ``pointgoal`` against NumPy.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import os
import re
import sys
import typing
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
import torch

import torch_pointnav as tp
from experiments import cli
from policies import pointnav as pn
from policies import pointnav_convert as pc

# habitat's key list (shared/reference, beside the checkout or in it); the counts are pinned
# below as well, so only the exact key comparison needs the file.
_KEYS = "reference/pointnav_state_dict_keys.txt"
_PLACES = [Path(__file__).resolve().parents[1] / "shared" / _KEYS, Path("/work/shared") / _KEYS]
KEYS_FILE = next((p for p in _PLACES if p.exists()), _PLACES[0])
# torch's nn.LSTM keeps bias_ih and bias_hh (4 H each per layer); flax keeps their sum.
TORCH_PARAMS = {"resnet18": 8_476_421, "resnet50": 12_454_917}
FLAX_PARAMS = {b: n - 2 * 4 * 512 for b, n in TORCH_PARAMS.items()}
TOL = 1e-4


def habitat_key_file() -> tuple[dict[str, tuple[int, ...]], int]:
    """(key -> shape in file order, the file's own 'total params')."""
    shapes, total = {}, None
    for line in KEYS_FILE.read_text().splitlines():
        m = re.fullmatch(r"(\S+) \(([\d, ]*)\)", line.strip())
        if m:
            shapes[m[1]] = tuple(int(v) for v in m[2].split(",") if v.strip())
        elif line.startswith("total params"):
            total = int(line.split()[-1])
    return shapes, total


def shapes_of(tree):
    return jax.tree.map(lambda a: tuple(a.shape), tree)


def rel_err(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def numpy_state(model: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in model.state_dict().items()}


def random_inputs(t: int, n: int, seed: int) -> dict[str, np.ndarray]:
    """T steps of N envs; every env starts at step 0 and env 1 restarts at step 2."""
    rng = np.random.default_rng(seed)
    masks = np.ones((t, n), bool)
    masks[0] = False
    masks[2, 1] = False
    pointgoal = np.stack([rng.uniform(0.0, 10.0, (t, n)), rng.uniform(-np.pi, np.pi, (t, n))], -1)
    return {"depth": rng.random((t, n, 224, 224, 1), dtype=np.float32),
            "pointgoal": pointgoal.astype(np.float32), "masks": masks,
            "prev_actions": rng.integers(0, 4, (t, n)).astype(np.int64)}


def torch_unroll(model, x):
    """habitat's step-by-step rollout: (logits (T, N, 4), values (T, N), final hidden)."""
    n = x["depth"].shape[1]
    hidden = torch.zeros(n, 4, 512)
    logits, values = [], []
    with torch.no_grad():
        for t in range(x["depth"].shape[0]):
            lg, v, hidden = model(torch.from_numpy(x["depth"][t]),
                                  torch.from_numpy(x["pointgoal"][t]),
                                  torch.from_numpy(x["prev_actions"][t])[:, None],
                                  torch.from_numpy(x["masks"][t])[:, None], hidden)
            logits.append(lg.numpy())
            values.append(v.numpy())
    return np.stack(logits), np.stack(values), hidden.numpy()


def flax_unroll(params, x, cfg):
    n = x["depth"].shape[1]
    return pn.unroll_jit(params, x["depth"], x["pointgoal"], x["prev_actions"].astype(np.int32),
                         x["masks"], pn.initial_state(n, cfg), cfg=cfg)


@pytest.fixture(scope="module")
def r18():
    """(torch model, converted params, inputs, torch outputs) for resnet18, T=5, N=3."""
    model = tp.randomize(tp.PointNavResNetPolicy("resnet18"), seed=1)
    params = pc.torch_to_flax(numpy_state(model), pn.PointNavConfig())
    x = random_inputs(5, 3, seed=2)
    return model, params, x, torch_unroll(model, x)


# --- layout --------------------------------------------------------------------------------


@pytest.mark.skipif(not KEYS_FILE.exists(), reason=f"{KEYS_FILE} not available")
def test_torch_reference_has_the_checkpoint_layout():
    shapes, total = habitat_key_file()
    sd = tp.PointNavResNetPolicy("resnet18").state_dict()
    assert list(sd) == list(shapes)
    assert {k: tuple(v.shape) for k, v in sd.items()} == shapes
    assert sum(math.prod(s) for s in shapes.values()) == total == TORCH_PARAMS["resnet18"]
    assert pc.habitat_shapes(pn.PointNavConfig()) == shapes


@pytest.mark.parametrize("backbone", ["resnet18", "resnet50"])
def test_param_counts_and_converted_tree(backbone):
    cfg = pn.PointNavConfig(backbone=backbone)
    model = tp.PointNavResNetPolicy(backbone)
    sd = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert pc.habitat_shapes(cfg) == sd
    assert sum(math.prod(s) for s in sd.values()) == TORCH_PARAMS[backbone]
    init = pn.abstract_params(cfg)
    assert pn.param_count(init) == FLAX_PARAMS[backbone]
    converted = pc.torch_to_flax({k: np.zeros(s, np.float32) for k, s in sd.items()}, cfg)
    assert shapes_of(converted) == shapes_of(init)


# --- parity ----------------------------------------------------------------------------------


def test_parity_resnet18(r18):
    _, params, x, (logits, values, hidden) = r18
    fl, fv, fh = flax_unroll(params, x, pn.PointNavConfig())
    assert rel_err(fl, logits) < TOL
    assert rel_err(fv, values) < TOL
    assert rel_err(fh, hidden) < TOL
    # the restart of env 1 at step 2 matters: without it, its logits there differ
    model = r18[0]
    no_restart = {**x, "masks": (np.arange(len(x["masks"]))[:, None] > 0) | x["masks"]}
    assert np.abs(torch_unroll(model, no_restart)[0][2, 1] - logits[2, 1]).max() > 1e-3


def test_parity_resnet50():
    cfg = pn.PointNavConfig(backbone="resnet50")
    model = tp.randomize(tp.PointNavResNetPolicy("resnet50"), seed=3)
    x = random_inputs(4, 2, seed=4)
    logits, values, hidden = torch_unroll(model, x)
    fl, fv, fh = flax_unroll(pc.torch_to_flax(numpy_state(model), cfg), x, cfg)
    assert rel_err(fl, logits) < TOL
    assert rel_err(fv, values) < TOL
    assert rel_err(fh, hidden) < TOL


# --- converter -------------------------------------------------------------------------------


def test_converter_names_every_bad_key():
    sd = {k: np.zeros(s, np.float32) for k, s in pc.habitat_shapes(pn.PointNavConfig()).items()}
    del sd["critic.fc.bias"]
    del sd["net.visual_encoder.backbone.layer3.1.convs.4.weight"]
    sd["actor_critic.net.extra.weight"] = np.zeros(3, np.float32)
    sd["net.visual_fc.1.weight"] = np.zeros((512, 4096), np.float32)
    with pytest.raises(ValueError) as e:
        pc.torch_to_flax(sd, pn.PointNavConfig())
    msg = str(e.value)
    for name in ["critic.fc.bias", "net.visual_encoder.backbone.layer3.1.convs.4.weight",
                 "actor_critic.net.extra.weight", "net.visual_fc.1.weight (512, 4096)"]:
        assert name in msg
    assert "\n" not in msg


class Mode(enum.Enum):
    A = 1


class FakeConfig:
    """Stands for habitat's omegaconf config: classes, an enum, typing.Any, nested state."""

    def __init__(self):
        self._content = {"backbone": "resnet18", "sizes": [1, 2], "mode": Mode.A}
        self._meta = {"ref_type": typing.Any, "object_type": dict}


class OpensFile:
    """Unpickling this would create ``path`` (via io.open)."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


class MakesDir(OpensFile):
    def __reduce__(self):
        return (os.mkdir, (self.path,))


def test_load_checkpoint_is_safe_and_exact(tmp_path):
    model = tp.randomize(tp.PointNavResNetPolicy("resnet18"), seed=5)
    path = tmp_path / "ckpt.pth"
    torch.save({"config": {"cfg": FakeConfig(), "x": OpensFile(str(tmp_path / "pwned"))},
                "state_dict": model.state_dict(), "extra_state": {"step": 3}}, path)
    sd = pc.load_checkpoint(str(path))
    assert not (tmp_path / "pwned").exists()
    ref = numpy_state(model)
    assert list(sd) == list(ref)
    assert all(np.array_equal(sd[k], ref[k]) for k in ref)

    torch.save({"config": MakesDir(str(tmp_path / "dir")), "state_dict": {}}, path)
    with pytest.raises(ValueError, match="cannot read"):
        pc.load_checkpoint(str(path))
    assert not (tmp_path / "dir").exists()

    torch.save(model.state_dict(), path)  # a bare state dict is not habitat's checkpoint
    with pytest.raises(ValueError, match="state_dict"):
        pc.load_checkpoint(str(path))


def assert_round_trip(convert, tree, cfg, folder: str) -> None:
    """``convert``'s save_params / load_params give back the tree and config exactly, and
    refuse to overwrite."""
    convert.save_params(tree, cfg, folder)
    loaded, cfg2 = convert.load_params(folder)
    assert cfg2 == cfg and hash(cfg2) == hash(cfg)  # still usable as a jit-static argument
    assert jax.tree.structure(loaded) == jax.tree.structure(tree)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(loaded),
                                                    jax.tree.leaves(tree)))
    with pytest.raises(ValueError, match="already holds"):
        convert.save_params(tree, cfg, folder)


def test_save_load_round_trip(tmp_path, r18):
    _, params, _, _ = r18
    cfg = dataclasses.replace(pn.PointNavConfig(), depth_max=4.0, resize="cv2_area")
    assert_round_trip(pc, params, cfg, str(tmp_path / "w"))


def test_half_precision_weights(tmp_path, r18):
    """float16 storage: about half the bytes on disk, float32 back, fp16 rounding only."""
    _, params, _, _ = r18
    cfg = pn.PointNavConfig()
    pc.save_params(params, cfg, str(tmp_path / "w32"))
    pc.save_params(params, cfg, str(tmp_path / "w16"), dtype=np.float16)
    size = {k: sum(f.stat().st_size for f in (tmp_path / k).rglob("*") if f.is_file())
            for k in ("w32", "w16")}
    assert size["w16"] < 0.6 * size["w32"]
    loaded, _ = pc.load_params(str(tmp_path / "w16"))
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        assert a.dtype == np.float32
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
        assert np.array_equal(a, np.asarray(b).astype(np.float16).astype(np.float32))


# --- CLI -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def converted(r18, tmp_path_factory):
    """(weights folder from `ofjax pointnav convert`, a folder for files) for r18's model."""
    model = r18[0]
    d = tmp_path_factory.mktemp("pointnav_cli")
    torch.save({"config": FakeConfig(), "state_dict": model.state_dict()}, d / "ckpt.pth")
    assert cli.main(["pointnav", "convert", str(d / "ckpt.pth"), str(d / "weights")]) == 0
    return d / "weights", d


def test_cli_eval_matches_torch(r18, converted):
    _, _, x, (logits, values, hidden) = r18
    weights, d = converted
    np.savez(d / "in.npz", **x)
    assert cli.main(["pointnav", "eval", "--weights", str(weights), "--inputs",
                     str(d / "in.npz"), "--out", str(d / "out.npz")]) == 0
    with np.load(d / "out.npz") as out:
        assert out["logits"].shape == (5, 3, 4) and out["hidden"].shape == (3, 4, 512)
        assert rel_err(out["logits"], logits) < TOL
        assert rel_err(out["values"], values) < TOL
        assert rel_err(out["hidden"], hidden) < TOL


def _one_error_line(capsys, argv, needle):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ofjax: error: ") and needle in err[0], err


def _bad_inputs():
    t, n = 2, 1
    good = {"depth": np.zeros((t, n, 224, 224, 1), np.float32),
            "pointgoal": np.zeros((t, n, 2), np.float32), "masks": np.ones((t, n), bool),
            "prev_actions": np.zeros((t, n), np.int64)}
    yield {k: v for k, v in good.items() if k != "masks"}, "lacks masks"
    yield {**good, "pointgoal": np.zeros((t, n, 3), np.float32)}, "pointgoal must be (2, 1, 2)"
    yield {**good, "depth": np.zeros((t, n, 224, 224), np.float32)}, "depth must be"
    yield {**good, "depth": good["depth"].astype(np.float64)}, "depth must be float32"
    yield {**good, "depth": good["depth"] + 2.0}, "[0, 1]"
    yield {**good, "prev_actions": np.full((t, n), 4)}, "prev_actions must lie in [0, 4)"
    yield {**good, "masks": np.ones((t, n), np.float32)}, "masks must be bool or integer"


def test_cli_bad_inputs(converted, capsys, monkeypatch):
    weights, d = converted
    for i, (arrays, needle) in enumerate(_bad_inputs()):
        np.savez(d / f"bad{i}.npz", **arrays)
        _one_error_line(capsys, ["pointnav", "eval", "--weights", str(weights), "--inputs",
                                 str(d / f"bad{i}.npz"), "--out", str(d / "o.npz")], needle)
    _one_error_line(capsys, ["pointnav", "eval", "--weights", str(d / "nowhere"), "--inputs",
                             str(d / "bad0.npz"), "--out", str(d / "o.npz")], "config.json")
    torch.save({"state_dict": {"critic.fc.bias": torch.zeros(1)}}, d / "partial.pth")
    _one_error_line(capsys, ["pointnav", "convert", str(d / "partial.pth"), str(d / "w2")],
                    "missing keys: action_distribution.linear.bias")
    _one_error_line(capsys, ["pointnav", "convert", str(d / "partial.pth"), str(d / "w2"),
                             "--backbone", "resnet34"], "unknown backbone")
    monkeypatch.setitem(sys.modules, "torch", None)  # as if torch were not installed
    _one_error_line(capsys, ["pointnav", "convert", str(d / "partial.pth"), str(d / "w2")],
                    "pip install 'ofjax[convert]'")


# --- inputs ----------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(480, 640), (448, 224), (300, 250)])
def test_area_resize_matches_cv2(shape):
    img = np.random.default_rng(0).random(shape, dtype=np.float32)
    ref = cv2.resize(img, (224, 224), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(pn.area_resize(img, (224, 224)), ref, atol=2e-6)
    batch = np.stack([img, 1.0 - img])
    np.testing.assert_allclose(pn.area_resize(batch, (224, 224))[1], 1.0 - ref, atol=2e-6)


def test_area_resize_torch_mode_matches_interpolate():
    img = np.random.default_rng(1).random((2, 480, 640), dtype=np.float32)
    ref = torch.nn.functional.interpolate(torch.from_numpy(img)[:, None], size=(224, 224),
                                          mode="area")[:, 0].numpy()
    np.testing.assert_allclose(pn.area_resize(img, (224, 224), "torch_area"), ref, atol=2e-6)


def test_preprocess_depth_matches_numpy():
    cfg = pn.PointNavConfig(resize="cv2_area")
    depth = np.random.default_rng(2).uniform(0.0, 7.0, (2, 480, 640)).astype(np.float32)
    depth[:, :40] = 0.0  # no return
    far = np.where(depth > 0, depth, 5.0)  # "no return" reads as the far end of the range
    ref = np.stack([cv2.resize((np.clip(d, 0.5, 5.0) - 0.5) / 4.5, (224, 224),
                               interpolation=cv2.INTER_AREA) for d in far])[..., None]
    out = pn.preprocess_depth(depth, cfg)
    assert out.shape == (2, 224, 224, 1)
    np.testing.assert_allclose(out, ref, atol=2e-6)
    assert pn.preprocess_depth(depth[0], cfg).shape == (224, 224, 1)


def test_pointgoal_matches_numpy():
    rng = np.random.default_rng(3)
    pose = np.concatenate([rng.uniform(-5, 5, (64, 2)), rng.uniform(-7, 7, (64, 1))], -1)
    goal = rng.uniform(-5, 5, (64, 2))
    rel = ((goal[:, 0] - pose[:, 0]) + 1j * (goal[:, 1] - pose[:, 1])) * np.exp(-1j * pose[:, 2])
    out = np.asarray(pn.pointgoal(pose.astype(np.float32), goal.astype(np.float32)))
    np.testing.assert_allclose(out[:, 0], np.abs(rel), atol=1e-5)
    np.testing.assert_allclose(out[:, 1], np.angle(rel), atol=1e-5)
    # facing +y, a goal at -x is 1 m to the left: theta = +pi / 2
    left = pn.pointgoal(np.array([0.0, 0.0, np.pi / 2], np.float32), np.array([-1.0, 0.0]))
    np.testing.assert_allclose(left, [1.0, np.pi / 2], atol=1e-6)
