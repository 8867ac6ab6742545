"""The original FrontierNet state dict -> ``ofjax.frontiernet`` variables, and orbax storage.

``load_checkpoint`` reads a .pth (torch is needed here only: ``pip install 'ofjax[convert]'``):
a plain state dict, or a dict holding one under "state_dict" or "model". ``torch_to_flax``
checks every key and shape against ``torch_shapes`` and re-lays the arrays:

  conv weight (O, I, kh, kw) -> params kernel (kh, kw, I, O); conv bias -> params bias;
  BatchNorm weight / bias -> params scale / bias, running_mean / running_var -> batch_stats
  mean / var (eval mode); num_batches_tracked is optional and dropped.

Module mapping (torch -> flax): encoder.conv1 / bn1 / layer{s}.{b}.{conv,bn}{1,2} /
layer{s}.{b}.downsample.{0,1} -> encoder/conv1 / bn1 / layer{s}_{b}/{conv,bn}{1,2} /
layer{s}_{b}/downsample_{conv,bn}; decoder.blocks.{i}.conv{j}.{0,1} ->
decoder_block{i}/{conv,bn}{j}; segmentation_head / df_regression_head .{0,2,3,5,6} ->
gain_head / df_head /{conv1, bn1, conv2, bn2, out}.

``save_params`` / ``load_params`` keep the variables and the config in one directory
(``weightio``); loading needs no torch.
"""
from __future__ import annotations

import re

import numpy as np

import weightio
from ofjax.frontiernet import (ENCODERS, STEM_CHANNELS, STAGE_CHANNELS, FrontierNetConfig,
                               abstract_variables)

_HEADS = {"segmentation_head": "gain_head", "df_regression_head": "df_head"}
_HEAD_LAYERS = {"0": "conv1", "2": "bn1", "3": "conv2", "5": "bn2", "6": "out"}
# torch module (a checked key without its last part) -> flax module path, by pattern.
_RULES = [
    (re.compile(r"encoder\.(conv1|bn1)$"), lambda m: ("encoder", m[1])),
    (re.compile(r"encoder\.layer(\d)\.(\d+)\.((?:conv|bn)[12])$"),
     lambda m: ("encoder", f"layer{m[1]}_{m[2]}", m[3])),
    (re.compile(r"encoder\.layer(\d)\.(\d+)\.downsample\.([01])$"),
     lambda m: ("encoder", f"layer{m[1]}_{m[2]}", ("downsample_conv", "downsample_bn")[int(m[3])])),
    (re.compile(r"decoder\.blocks\.(\d)\.conv([12])\.([01])$"),
     lambda m: (f"decoder_block{m[1]}", ("conv", "bn")[int(m[3])] + m[2])),
    (re.compile(r"(segmentation_head|df_regression_head)\.(\d)$"),
     lambda m: (_HEADS[m[1]], _HEAD_LAYERS[m[2]])),
]
_BN_STATS = {"running_mean": "mean", "running_var": "var"}
_OPTIONAL = "num_batches_tracked"
_HOLDERS = ("state_dict", "model")


def torch_shapes(cfg: FrontierNetConfig) -> dict[str, tuple[int, ...]]:
    """Every key of the original's state dict for ``cfg``, with its torch shape, in order."""
    out: dict[str, tuple[int, ...]] = {}

    def conv(name, o, i, k, bias=False):
        out[f"{name}.weight"] = (o, i, k, k)
        if bias:
            out[f"{name}.bias"] = (o,)

    def bn(name, n):
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            out[f"{name}.{leaf}"] = (n,)
        out[f"{name}.{_OPTIONAL}"] = ()

    conv("encoder.conv1", STEM_CHANNELS, cfg.in_channels, 7)
    bn("encoder.bn1", STEM_CHANNELS)
    width = STEM_CHANNELS
    for stage, n in enumerate(ENCODERS[cfg.encoder]):
        planes = STAGE_CHANNELS[stage]
        for b in range(n):
            name = f"encoder.layer{stage + 1}.{b}"
            conv(f"{name}.conv1", planes, width, 3)
            bn(f"{name}.bn1", planes)
            conv(f"{name}.conv2", planes, planes, 3)
            bn(f"{name}.bn2", planes)
            if b == 0 and stage > 0:
                conv(f"{name}.downsample.0", planes, width, 1)
                bn(f"{name}.downsample.1", planes)
            width = planes
    # The decoder meets the encoder's features deepest first; the last block has no skip.
    skips = list(STAGE_CHANNELS[-2::-1]) + [STEM_CHANNELS, 0]
    for i, (dec, skip) in enumerate(zip(cfg.decoder_channels, skips)):
        conv(f"decoder.blocks.{i}.conv1.0", dec, width + skip, 3)
        bn(f"decoder.blocks.{i}.conv1.1", dec)
        conv(f"decoder.blocks.{i}.conv2.0", dec, dec, 3)
        bn(f"decoder.blocks.{i}.conv2.1", dec)
        width = dec
    hidden = cfg.head_channels
    for head, channels in (("segmentation_head", cfg.gain_classes), ("df_regression_head", 1)):
        conv(f"{head}.0", hidden, width, 3, bias=True)
        bn(f"{head}.2", hidden)
        conv(f"{head}.3", hidden, hidden, 3, bias=True)
        bn(f"{head}.5", hidden)
        conv(f"{head}.6", channels, hidden, 1, bias=True)
    return out


def state_dict_of(ckpt):
    """The state dict in ``ckpt``: ckpt itself, or its "state_dict" / "model" entry."""
    if not isinstance(ckpt, dict):
        raise ValueError(f"expected a state dict (a dict of tensors), got {type(ckpt).__name__}")
    for key in _HOLDERS:
        if isinstance(ckpt.get(key), dict):
            return ckpt[key]
    return ckpt


def _flax_module(module: str) -> tuple[str, ...]:
    """torch module name (a checked key without its last part) -> flax module path."""
    return next(path(m) for pattern, path in _RULES if (m := pattern.match(module)))


def torch_to_flax(state_dict: dict, cfg: FrontierNetConfig) -> dict:
    """The original state dict (numpy arrays; or a dict holding it under "state_dict" or
    "model") -> variables {"params", "batch_stats"} for ``frontiernet.predict`` with ``cfg``.

    Raises ValueError listing all unknown keys, missing keys and wrong shapes.
    """
    state_dict = state_dict_of(state_dict)
    weightio.check_state_dict(state_dict, torch_shapes(cfg), f"FrontierNet ({cfg.encoder})",
                              optional=_OPTIONAL)
    variables: dict = {"params": {}, "batch_stats": {}}
    for key, value in state_dict.items():
        module, leaf = key.rsplit(".", 1)
        if leaf == _OPTIONAL:
            continue
        value = np.asarray(value, np.float32)
        if leaf in _BN_STATS:
            collection, name = "batch_stats", _BN_STATS[leaf]
        elif value.ndim == 4:
            collection, name, value = "params", "kernel", value.transpose(2, 3, 1, 0)
        else:  # a conv bias, or a BatchNorm affine (the only 1-D weights here)
            collection, name = "params", "scale" if leaf == "weight" else leaf
        node = variables[collection]
        for p in _flax_module(module):
            node = node.setdefault(p, {})
        node[name] = value
    return variables


def load_checkpoint(path: str) -> dict[str, np.ndarray]:
    """The state dict of a FrontierNet .pth as numpy, keys exactly as stored.

    Read with ``weightio.read_torch_file``: no code in the file runs, non-tensor objects
    (training configs, optimiser classes) become inert placeholders.
    """
    ckpt = weightio.read_torch_file(path)
    try:
        state_dict = state_dict_of(ckpt)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return weightio.tensors_to_numpy(state_dict, path)


def save_params(variables, cfg: FrontierNetConfig, out_dir: str) -> None:
    """Writes ``out_dir``/params (orbax) and ``out_dir``/config.json; out_dir/params must not
    exist yet."""
    weightio.save_params(variables, cfg, out_dir)


def load_params(out_dir: str) -> tuple[dict, FrontierNetConfig]:
    """(variables, cfg) from a ``save_params`` directory."""
    return weightio.load_params(out_dir, FrontierNetConfig, abstract_variables, "FrontierNet")
