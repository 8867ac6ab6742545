"""habitat's PointNavResNetPolicy checkpoint -> ``policies.pointnav`` params, and orbax storage.

``load_checkpoint`` reads the .pth (torch is needed here only: ``pip install 'ofjax[convert]'``),
``torch_to_flax`` checks every key and shape against ``habitat_shapes`` and re-lays the arrays:

  conv weight (O, I, kh, kw) -> kernel (kh, kw, I, O); linear weight (out, in) -> kernel
  (in, out); GroupNorm weight -> scale; Embedding weight as is; LSTM ``weight_ih_l{k}`` /
  ``weight_hh_l{k}`` (4 H, in), gates stacked i, f, g, o -> flax's per-gate kernels
  ``i{gate}`` / ``h{gate}`` (in, H); ``bias_ih + bias_hh`` -> the ``h{gate}`` biases.

``save_params`` / ``load_params`` keep the params (orbax) and the config (config.json) in one
directory (``weightio``); loading needs neither torch nor habitat.
"""
from __future__ import annotations

import re

import numpy as np

import weightio
from policies.pointnav import BACKBONES, EXPANSION, PointNavConfig, abstract_params

_GATES = ("i", "f", "g", "o")  # torch's order of the stacked LSTM gates
_BACKBONE = "net.visual_encoder.backbone"

# habitat module -> flax module path, for the modules outside the backbone's stages.
_MODULES = {
    "net.prev_action_embedding": ("prev_action_embedding",),
    "net.tgt_embeding": ("goal_embedding",),  # sic: habitat's spelling
    f"{_BACKBONE}.conv1.0": ("visual_encoder", "backbone", "stem_conv"),
    f"{_BACKBONE}.conv1.1": ("visual_encoder", "backbone", "stem_norm"),
    "net.visual_encoder.compression.0": ("visual_encoder", "compression_conv"),
    "net.visual_encoder.compression.1": ("visual_encoder", "compression_norm"),
    "net.visual_fc.1": ("visual_encoder", "visual_fc"),
    "action_distribution.linear": ("actor",),
    "critic.fc": ("critic",),
}
# A block's ``convs`` Sequential interleaves conv, GroupNorm, ReLU: index k is conv or norm
# number k // 3 + 1 (BasicBlock uses 0, 1, 3, 4; Bottleneck 0, 1, 3, 4, 6, 7).
_BLOCK_MODULE = re.compile(
    rf"{re.escape(_BACKBONE)}\.layer(\d)\.(\d+)\.(convs|downsample)\.(\d)$")
_LSTM_KEY = re.compile(r"net\.state_encoder\.rnn\.(weight_ih|weight_hh|bias_ih|bias_hh)_l(\d+)$")


def habitat_shapes(cfg: PointNavConfig) -> dict[str, tuple[int, ...]]:
    """Every key of habitat's state dict for ``cfg``, with its torch shape."""
    out: dict[str, tuple[int, ...]] = {}

    def conv(name, o, i, k):
        out[f"{name}.weight"] = (o, i, k, k)

    def affine(name, n):  # GroupNorm and Linear biases share the weight / bias naming
        out[f"{name}.weight"], out[f"{name}.bias"] = (n,), (n,)

    out["net.prev_action_embedding.weight"] = (cfg.num_actions + 1, cfg.action_embedding)
    out["net.tgt_embeding.weight"] = (cfg.goal_embedding, 3)
    out["net.tgt_embeding.bias"] = (cfg.goal_embedding,)
    conv(f"{_BACKBONE}.conv1.0", cfg.base_planes, 1, 7)
    affine(f"{_BACKBONE}.conv1.1", cfg.base_planes)
    kind, blocks = BACKBONES[cfg.backbone]
    expansion = EXPANSION[kind]
    width_in = cfg.base_planes
    for stage, n in enumerate(blocks):
        planes = cfg.base_planes * 2 ** stage
        for b in range(n):
            name = f"{_BACKBONE}.layer{stage + 1}.{b}"
            if kind == "basic":
                convs = [(planes, width_in, 3), (planes, planes, 3)]
            else:
                convs = [(planes, width_in, 1), (planes, planes, 3), (planes * 4, planes, 1)]
            for j, (o, i, k) in enumerate(convs):
                conv(f"{name}.convs.{3 * j}", o, i, k)
                affine(f"{name}.convs.{3 * j + 1}", o)
            if b == 0 and (stage > 0 or width_in != planes * expansion):
                conv(f"{name}.downsample.0", planes * expansion, width_in, 1)
                affine(f"{name}.downsample.1", planes * expansion)
            width_in = planes * expansion
    c = cfg.compression_channels
    conv("net.visual_encoder.compression.0", c, cfg.final_channels, 3)
    affine("net.visual_encoder.compression.1", c)
    out["net.visual_fc.1.weight"] = (cfg.hidden_size, c * cfg.final_spatial ** 2)
    out["net.visual_fc.1.bias"] = (cfg.hidden_size,)
    h = cfg.hidden_size
    width_in = cfg.hidden_size + cfg.goal_embedding + cfg.action_embedding
    for layer in range(cfg.num_layers):
        rnn = "net.state_encoder.rnn"
        out[f"{rnn}.weight_ih_l{layer}"] = (4 * h, width_in)
        out[f"{rnn}.weight_hh_l{layer}"] = (4 * h, h)
        out[f"{rnn}.bias_ih_l{layer}"] = (4 * h,)
        out[f"{rnn}.bias_hh_l{layer}"] = (4 * h,)
        width_in = h
    out["action_distribution.linear.weight"] = (cfg.num_actions, h)
    out["action_distribution.linear.bias"] = (cfg.num_actions,)
    out["critic.fc.weight"] = (1, h)
    out["critic.fc.bias"] = (1,)
    return out


def _flax_module(module: str) -> tuple[str, ...]:
    """habitat module name (a checked key without .weight / .bias) -> flax module path."""
    if module in _MODULES:
        return _MODULES[module]
    stage, block, seq, index = _BLOCK_MODULE.match(module).groups()
    k = int(index)
    if seq == "downsample":
        leaf = "downsample_conv" if k == 0 else "downsample_norm"
    else:
        leaf = f"{'conv' if k % 3 == 0 else 'norm'}{k // 3 + 1}"
    return ("visual_encoder", "backbone", f"layer{stage}_{block}", leaf)


def _leaf(path: tuple[str, ...], kind: str, value: np.ndarray) -> tuple[str, np.ndarray]:
    """(flax param name, array) for one non-LSTM torch tensor."""
    if kind == "bias":
        return "bias", value
    if value.ndim == 4:
        return "kernel", value.transpose(2, 3, 1, 0)
    if path[-1] == "prev_action_embedding":
        return "embedding", value
    if value.ndim == 2:
        return "kernel", value.T
    return "scale", value  # a GroupNorm weight


def torch_to_flax(state_dict: dict[str, np.ndarray], cfg: PointNavConfig) -> dict:
    """habitat's state dict (numpy arrays) -> params for ``pointnav.step`` with ``cfg``.

    Raises ValueError listing all unknown keys, missing keys and wrong shapes.
    """
    weightio.check_state_dict(state_dict, habitat_shapes(cfg),
                              f"habitat's PointNavResNetPolicy ({cfg.backbone})")
    params: dict = {}

    def put(path, name, value):
        node = params
        for p in path:
            node = node.setdefault(p, {})
        node[name] = np.asarray(value, np.float32)

    h = cfg.hidden_size
    for key, value in state_dict.items():
        value = np.asarray(value)
        lstm = _LSTM_KEY.match(key)
        if lstm is None:
            module, kind = key.rsplit(".", 1)
            path = _flax_module(module)
            put(path, *_leaf(path, kind, value))
            continue
        what, layer = lstm.groups()
        path = ("lstm", f"layer{layer}")
        for g, gate in enumerate(_GATES):
            rows = value[g * h:(g + 1) * h]
            if what == "weight_ih":
                put(path + (f"i{gate}",), "kernel", rows.T)
            elif what == "weight_hh":
                put(path + (f"h{gate}",), "kernel", rows.T)
            elif what == "bias_ih":  # torch adds its two biases; flax keeps one, on h{gate}
                other = np.asarray(state_dict[f"net.state_encoder.rnn.bias_hh_l{layer}"])
                put(path + (f"h{gate}",), "bias", rows + other[g * h:(g + 1) * h])
            # bias_hh: already added to bias_ih's
    return params


def load_checkpoint(path: str) -> dict[str, np.ndarray]:
    """The ``state_dict`` of a habitat checkpoint {"config": ..., "state_dict": ...} as numpy.

    Read with ``weightio.read_torch_file`` (no code in the file runs; habitat's omegaconf
    "config" is replaced by inert placeholders and not read: the architecture comes from
    ``PointNavConfig``). The state dict's keys are returned exactly as stored.
    """
    ckpt = weightio.read_torch_file(path)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise ValueError(f"{path} is not a habitat checkpoint: expected a dict with a "
                         f"'state_dict' entry")
    return weightio.tensors_to_numpy(ckpt["state_dict"], path)


def save_params(params, cfg: PointNavConfig, out_dir: str, dtype=None) -> None:
    """Writes ``out_dir``/params (orbax) and ``out_dir``/config.json; out_dir/params must not
    exist yet. ``dtype=np.float16`` halves the files (``weightio.save_params``)."""
    weightio.save_params(params, cfg, out_dir, dtype)


def load_params(out_dir: str) -> tuple[dict, PointNavConfig]:
    """(params, cfg) from a ``save_params`` directory; the tree must match the config's."""
    return weightio.load_params(out_dir, PointNavConfig, abstract_params, "PointNav")
