"""FrontierNet (Sun et al., RA-L 2025) in flax: per-pixel frontier distance and gain from RGB-D.

The network, for N frames (shapes for the default config, S = 320):

  rgbd (N, S, S, 4): RGB / 255 and per-image min-max depth, in [0, 1]
    -> ResNet-34 encoder (4-channel conv1): features at strides 2, 4, 8, 16, 32
       (64, 64, 128, 256, 512 channels)
    -> U-Net decoder, 5 blocks of nearest x2 upsample, concat the encoder feature of that
       stride (none in the last block), two conv3x3-BN-ReLU: 256, 128, 64, 32, 16 channels
    -> two heads on (N, S, S, 16), each conv3x3(16->64)-ReLU-BN, conv3x3(64->64)-ReLU-BN,
       conv1x1: the distance field y (N, S, S) (a final ReLU) and gain logits (N, S, S, 11).

Decoding (``decode``): distance d = 10 exp(-y); a pixel is frontier where d < 0.3; the gain
class k = argmax logits reads as a volume: class 0 none, class k >= 1 the geometric mean of its
bin edges e_{k-1}, e_k (expm1 of the mean of log1p edges), edges 1 ... 3500 in units of
0.01 m^3 (9.1 ... 2958 units, 0.09 ... 29.6 m^3).

Preprocessing (``preprocess``) follows the original: frames scaled by max(S/H, S/W) + 0.02 with
PIL's bicubic filter (8-bit RGB rounded as PIL does), centre-cropped to S x S (torchvision's
rounding), intrinsics scaled and shifted to match. The intrinsics here follow the resize
exactly (fx * W' / W with the integer scaled width W'); the original scales by the unrounded
factor, which is off by up to one part in W'.

BatchNorm keeps torch's running statistics as flax's ``batch_stats`` collection (``mean``,
``var``); ``scale`` and ``bias`` are params. So the variables are {"params", "batch_stats"},
inference uses the running statistics, and ``train=True`` uses batch statistics and updates them
(flax's momentum 0.9 = torch's 0.1; flax averages the biased batch variance, torch the unbiased).
Module names follow torch's where they can; ``ofjax/frontiernet_convert.py`` maps the original
state dict onto them. Everything is pure; jit with ``cfg`` static.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Encoder name -> BasicBlocks per stage (torchvision's resnet18 / resnet34).
ENCODERS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}
STEM_CHANNELS = 64
STAGE_CHANNELS = (64, 128, 256, 512)
_PIL_BITS = 22  # PIL's fixed-point precision for 8-bit resampling (32 - 8 - 2)


@dataclasses.dataclass(frozen=True)
class FrontierNetConfig:
    """Static network, preprocessing and decoding settings; defaults are the original's.

    Attributes:
      input_size: S, the side of the square crop the network sees (a multiple of 32).
      scale_margin: added to max(S/H, S/W) before resizing, so the crop trims every side.
      encoder: "resnet34" (the checkpoint) or "resnet18" (a smaller encoder, same widths).
      in_channels: RGB + depth.
      decoder_channels: widths of the five decoder blocks.
      head_channels: width of both heads' 3x3 convs.
      gain_classes: gain logits; class 0 is "no gain".
      gain_edges: log1p-spaced gain bin edges, in units of gain_unit (one per class).
      gain_unit: m^3 per gain unit (the original's volumes are in 0.01 m^3).
      df_scale: m; the distance-field target is y = -log(d / df_scale + 1e-6).
      frontier_dist: m; a pixel is frontier where the decoded distance is below it.
      max_depth: m; depth 0 (no return) reads as this, as habitat's sensor saturates at its
        range (what the original saw) instead of reading nearest.
    """

    input_size: int = 320
    scale_margin: float = 0.02
    encoder: str = "resnet34"
    in_channels: int = 4
    decoder_channels: tuple[int, ...] = (256, 128, 64, 32, 16)
    head_channels: int = 64
    gain_classes: int = 11
    gain_edges: tuple[float, ...] = (1, 50, 150, 300, 450, 750, 1000, 1500, 2000, 2500, 3500)
    gain_unit: float = 0.01
    df_scale: float = 10.0
    frontier_dist: float = 0.3
    max_depth: float = 5.0

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}: expected one of "
                             f"{', '.join(ENCODERS)}")
        if self.input_size < 32 or self.input_size % 32:
            raise ValueError(f"input_size must be a positive multiple of 32 (the encoder's "
                             f"stride), got {self.input_size}")
        if len(self.decoder_channels) != 5:
            raise ValueError(f"decoder_channels must have 5 widths (one per encoder stride), "
                             f"got {self.decoder_channels}")
        if len(self.gain_edges) != self.gain_classes:
            raise ValueError(f"{self.gain_classes} gain classes need as many edges, got "
                             f"{len(self.gain_edges)}")


# ---------------------------------------------------------------------------------------------
# Preprocessing


def crop_geometry(h: int, w: int, cfg: FrontierNetConfig) -> tuple[int, int, int, int]:
    """(scaled height, scaled width, crop top, crop left) of an h x w frame.

    As the original: PIL's size int(w * scale) x int(h * scale), then torchvision's centre crop
    offsets round((scaled - S) / 2) (Python's round, halves to even).
    """
    s = cfg.input_size
    scale = max(s / h, s / w) + cfg.scale_margin
    sh, sw = int(h * scale), int(w * scale)
    return sh, sw, int(round((sh - s) / 2.0)), int(round((sw - s) / 2.0))


def _bicubic(x):
    """PIL's bicubic kernel (a = -0.5)."""
    x = np.abs(x)
    a = -0.5
    return np.where(x < 1.0, ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0,
                    np.where(x < 2.0, (((x - 5.0) * x + 8.0) * x - 4.0) * a, 0.0))


@functools.lru_cache(maxsize=32)
def resize_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """PIL's BICUBIC resampling of one axis (n_in -> n_out) as taps.

    Returns idx (n_out, T) int32 input indices and w (n_out, T) float64 weights (rows sum to
    1; unused taps have weight 0). When shrinking, the kernel widens by n_in / n_out (PIL's
    antialiasing); output pixel i is centred on input position (i + 0.5) n_in / n_out.
    """
    scale = n_in / n_out
    widen = max(scale, 1.0)
    support = 2.0 * widen
    taps = int(math.ceil(support)) * 2 + 1
    idx = np.zeros((n_out, taps), np.int32)
    w = np.zeros((n_out, taps))
    for i in range(n_out):
        centre = (i + 0.5) * scale
        # C's (int) cast truncates towards zero, as Python's int() does.
        lo = max(int(centre - support + 0.5), 0)
        hi = min(int(centre + support + 0.5), n_in)
        k = _bicubic((np.arange(lo, hi) - centre + 0.5) / widen)
        idx[i, :hi - lo] = np.arange(lo, hi)
        w[i, :hi - lo] = k / k.sum() if k.sum() != 0 else k
    return idx, w


def _resample(x, axis: int, idx: np.ndarray, w: np.ndarray, eight_bit: bool):
    """One PIL pass along ``axis`` of x, output positions given by the rows of idx / w.

    eight_bit: PIL's 8-bit arithmetic (int32 fixed-point weights, round half up, clip to
    [0, 255]); otherwise float32. One term per tap, so no (..., n_out, T) array is formed.
    """
    shape = [1] * x.ndim
    shape[axis] = w.shape[0]
    if eight_bit:
        kk = np.trunc(w * (1 << _PIL_BITS) + np.where(w < 0, -0.5, 0.5)).astype(np.int32)
        acc = jnp.full((), 1 << (_PIL_BITS - 1), jnp.int32)
        for t in range(w.shape[1]):
            acc = acc + jnp.take(x, idx[:, t], axis=axis) * kk[:, t].reshape(shape)
        return jnp.clip(acc >> _PIL_BITS, 0, 255)
    acc = jnp.zeros((), jnp.float32)
    for t in range(w.shape[1]):
        acc = acc + jnp.take(x, idx[:, t], axis=axis) * w[:, t].astype(np.float32).reshape(shape)
    return acc


def resize_crop(image, cfg: FrontierNetConfig):
    """(N, H, W, C) frames -> (N, S, S, C) float32, scaled and centre-cropped as the original.

    uint8 input goes through PIL's 8-bit path (integer results in [0, 255]); any other dtype
    through PIL's float path. Width is resampled first, then height, as PIL does.
    """
    _, h, w, _ = image.shape
    sh, sw, top, left = crop_geometry(h, w, cfg)
    s = cfg.input_size
    eight_bit = image.dtype == jnp.uint8
    x = jnp.asarray(image, jnp.int32 if eight_bit else jnp.float32)
    cols, wc = resize_taps(w, sw)
    x = _resample(x, 2, cols[left:left + s], wc[left:left + s], eight_bit)
    rows, wr = resize_taps(h, sh)
    x = _resample(x, 1, rows[top:top + s], wr[top:top + s], eight_bit)
    return x.astype(jnp.float32)


def crop_intrinsics(K, hw: tuple[int, int], cfg: FrontierNetConfig):
    """Intrinsics (..., 3, 3) of an H x W frame -> those of its S x S crop.

    A pixel edge at x in the frame lands at x W' / W - left in the crop (W' the scaled width),
    so fx, cx scale by W' / W and cx shifts by -left; likewise fy, cy with H' / H and top.
    """
    sh, sw, top, left = crop_geometry(*hw, cfg)
    sx, sy = sw / hw[1], sh / hw[0]
    K = jnp.asarray(K, jnp.float32)
    row0 = K[..., 0, :] * sx - jnp.array([0.0, 0.0, left], jnp.float32) * K[..., 2, :]
    row1 = K[..., 1, :] * sy - jnp.array([0.0, 0.0, top], jnp.float32) * K[..., 2, :]
    return jnp.stack([row0, row1, K[..., 2, :]], axis=-2)


def crop_to_frame(pix, hw: tuple[int, int], cfg: FrontierNetConfig):
    """Pixel indices (..., 2) [u, v] in the S x S crop -> float pixel indices in the H x W frame
    (the inverse of the mapping ``crop_intrinsics`` describes)."""
    sh, sw, top, left = crop_geometry(*hw, cfg)
    ratio = jnp.array([hw[1] / sw, hw[0] / sh], jnp.float32)
    return (pix + 0.5 + jnp.array([left, top], jnp.float32)) * ratio - 0.5


def crop_frames(rgb, depth, cfg: FrontierNetConfig):
    """(rgb (N, S, S, 3) float32 in [0, 255], depth (N, S, S) float32 m) crops.

    Args:
      rgb: (N, H, W, 3) uint8.  depth: (N, H, W) z-depth, m; 0 (no return) reads as max_depth.
    """
    d = jnp.asarray(depth, jnp.float32)
    d = jnp.where(d > 0, d, cfg.max_depth)
    return resize_crop(rgb, cfg), resize_crop(d[..., None], cfg)[..., 0]


def network_input(rgb_crop, depth_crop):
    """Crops from ``crop_frames`` -> rgbd (N, S, S, 4): RGB / 255, depth min-max per image."""
    lo = depth_crop.min(axis=(1, 2), keepdims=True)
    hi = depth_crop.max(axis=(1, 2), keepdims=True)
    d = (depth_crop - lo) / (hi - lo + 1e-6)  # the original's epsilon: a flat frame reads 0
    return jnp.concatenate([rgb_crop / 255.0, d[..., None]], axis=-1)


def preprocess(rgb, depth, K, cfg: FrontierNetConfig):
    """Frames -> (rgbd (N, S, S, 4) float32 in [0, 1], intrinsics of the crop (..., 3, 3)).

    Args:
      rgb: (N, H, W, 3) uint8.  depth: (N, H, W) z-depth, m (0 = no return).
      K: (3, 3) or (N, 3, 3) intrinsics of the H x W frames.
    """
    rgbd = network_input(*crop_frames(rgb, depth, cfg))
    return rgbd, crop_intrinsics(K, depth.shape[1:3], cfg)


# ---------------------------------------------------------------------------------------------
# Decoding


def gain_volumes(cfg: FrontierNetConfig) -> np.ndarray:
    """(C,) float32 m^3 each gain class stands for: 0 for class 0, then the bins' centres."""
    edges = np.log1p(np.asarray(cfg.gain_edges, np.float64))
    centres = np.expm1((edges[:-1] + edges[1:]) / 2.0) * cfg.gain_unit
    return np.concatenate([[0.0], centres]).astype(np.float32)


def distance(df, cfg: FrontierNetConfig):
    """Distance-head output y -> decoded distance to the nearest frontier, m."""
    return cfg.df_scale * jnp.exp(-df)


def decode(df, logits, cfg: FrontierNetConfig):
    """Head outputs -> (frontier mask (...) bool, gain (...) float32 m^3, 0 off the mask).

    Args:
      df: (...) distance-head output.  logits: (..., C) gain logits.
    """
    mask = distance(df, cfg) < cfg.frontier_dist
    gain = jnp.asarray(gain_volumes(cfg))[jnp.argmax(logits, axis=-1)]
    return mask, jnp.where(mask, gain, 0.0)


# ---------------------------------------------------------------------------------------------
# Modules


def _conv(features: int, kernel: int, stride: int, name: str, bias: bool = False) -> nn.Conv:
    """Square conv padded by kernel // 2 on each side, as torch's padding=k // 2."""
    p = kernel // 2
    return nn.Conv(features, (kernel, kernel), strides=stride, padding=((p, p), (p, p)),
                   use_bias=bias, name=name)


BN_EPS = 1e-5  # torch's


def _bn(train: bool, name: str) -> nn.BatchNorm:
    # torch's eps and momentum (flax counts momentum the other way round).
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=BN_EPS, name=name)


def _conv_bn(module: nn.Module, x, features: int, kernel: int, stride: int, conv: str, bn: str,
             train: bool):
    """``bn(conv(x))`` for a bias-free conv named ``conv`` and a BatchNorm named ``bn`` of
    ``module``. In inference the BatchNorm's affine map on its running statistics is folded
    into the conv's kernel (scaled per output channel) and a bias: one pass over the
    activations instead of two (the conv + bias + ReLU fusion), the same function up to float
    rounding. The fold is computed in float32 from the (possibly rounded) variables."""
    if train or module.is_initializing():
        return _bn(train, bn)(_conv(features, kernel, stride, conv)(x))
    params, stats = module.variables["params"], module.variables["batch_stats"][bn]
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    scale = f32(params[bn]["scale"]) * jax.lax.rsqrt(f32(stats["var"]) + BN_EPS)
    bias = f32(params[bn]["bias"]) - f32(stats["mean"]) * scale
    p = kernel // 2
    y = jax.lax.conv_general_dilated(
        x, (f32(params[conv]["kernel"]) * scale).astype(x.dtype), (stride, stride),
        ((p, p), (p, p)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + bias.astype(x.dtype)


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: relu(bn2(conv2(relu(bn1(conv1(x))))) + residual).

    Attributes:
      planes: output channels.  stride: of conv1 and of the downsample.
    The residual is conv1x1 + BN ("downsample_conv", "downsample_bn") when the shape changes.
    """

    planes: int
    stride: int

    @nn.compact
    def __call__(self, x, train: bool):
        y = nn.relu(_conv_bn(self, x, self.planes, 3, self.stride, "conv1", "bn1", train))
        y = _conv_bn(self, y, self.planes, 3, 1, "conv2", "bn2", train)
        if self.stride != 1 or x.shape[-1] != self.planes:
            x = _conv_bn(self, x, self.planes, 1, self.stride, "downsample_conv",
                         "downsample_bn", train)
        return nn.relu(y + x)


class Encoder(nn.Module):
    """ResNet (N, S, S, C) -> its five feature maps, strides 2, 4, 8, 16, 32.

    Stem conv7x7 stride 2 + BN + ReLU (the stride-2 feature), maxpool 3x3 stride 2 pad 1, then
    stages ``layer{1..4}_{block}`` of 64, 128, 256, 512 channels; stages 2-4 start at stride 2.
    """

    cfg: FrontierNetConfig

    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.relu(_conv_bn(self, x, STEM_CHANNELS, 7, 2, "conv1", "bn1", train))
        features = [x]
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for stage, n in enumerate(ENCODERS[self.cfg.encoder]):
            for b in range(n):
                stride = 2 if stage > 0 and b == 0 else 1
                x = BasicBlock(STAGE_CHANNELS[stage], stride,
                               name=f"layer{stage + 1}_{b}")(x, train)
            features.append(x)
        return features


class DecoderBlock(nn.Module):
    """Nearest x2 upsample, concat the skip (if any), then conv1-bn1-ReLU, conv2-bn2-ReLU."""

    features: int

    @nn.compact
    def __call__(self, x, skip, train: bool):
        x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
        if skip is not None:
            x = jnp.concatenate([x, skip], axis=-1)  # torch's cat order: upsampled, then skip
        x = nn.relu(_conv_bn(self, x, self.features, 3, 1, "conv1", "bn1", train))
        return nn.relu(_conv_bn(self, x, self.features, 3, 1, "conv2", "bn2", train))


class Head(nn.Module):
    """conv1 3x3 (bias) - ReLU - bn1 - conv2 3x3 (bias) - ReLU - bn2 - out 1x1 (bias).

    ReLU before BatchNorm is the original's order.
    """

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x, train: bool):
        x = _bn(train, "bn1")(nn.relu(_conv(self.hidden, 3, 1, "conv1", bias=True)(x)))
        x = _bn(train, "bn2")(nn.relu(_conv(self.hidden, 3, 1, "conv2", bias=True)(x)))
        return _conv(self.out, 1, 1, "out", bias=True)(x)


class FrontierNet(nn.Module):
    """rgbd (N, S, S, 4) -> (distance-head output y (N, S, S) >= 0, gain logits (N, S, S, C))."""

    cfg: FrontierNetConfig

    @nn.compact
    def __call__(self, rgbd, train: bool = False):
        cfg = self.cfg
        n, s = rgbd.shape[0], cfg.input_size
        if rgbd.shape != (n, s, s, cfg.in_channels):
            raise ValueError(f"rgbd must be (N, {s}, {s}, {cfg.in_channels}), got {rgbd.shape}")
        features = Encoder(cfg, name="encoder")(rgbd, train)
        x, skips = features[-1], features[-2::-1] + [None]
        for i, (width, skip) in enumerate(zip(cfg.decoder_channels, skips)):
            x = DecoderBlock(width, name=f"decoder_block{i}")(x, skip, train)
        logits = Head(cfg.head_channels, cfg.gain_classes, name="gain_head")(x, train)
        df = nn.relu(Head(cfg.head_channels, 1, name="df_head")(x, train))
        return df[..., 0], logits


# ---------------------------------------------------------------------------------------------
# Pure functions


def _init(key, cfg: FrontierNetConfig):
    """Random variables {"params", "batch_stats"} (flax's initialisers)."""
    s = cfg.input_size
    return FrontierNet(cfg).init(key, jnp.zeros((1, s, s, cfg.in_channels)))


# Jitted without backend optimisation: it runs once, and eager flax init dispatches op by op.
init_variables = jax.jit(_init, static_argnames="cfg",
                         compiler_options={"xla_backend_optimization_level": 0})


def abstract_variables(cfg: FrontierNetConfig):
    """The variables' shapes and dtypes (jax.ShapeDtypeStruct leaves), computing nothing."""
    return jax.eval_shape(functools.partial(_init, cfg=cfg), jax.random.key(0))


def predict(variables, rgbd, cfg: FrontierNetConfig):
    """Inference (BatchNorm on running statistics): rgbd (N, S, S, 4) ->
    (df (N, S, S) raw distance-head output, logits (N, S, S, C))."""
    return FrontierNet(cfg).apply(variables, rgbd)


# One jitted entry shared by the CLI and callers, so equal shapes and configs compile once.
predict_jit = jax.jit(predict, static_argnames="cfg")


DTYPES = ("float32", "bfloat16")


def _in_groups(variables, rgbd, cfg: FrontierNetConfig, max_frames: int, dtype: str):
    # bfloat16: weights, running statistics and input cast, so that every convolution and
    # normalisation runs in it (flax infers the computation dtype from inputs and params).
    variables = jax.tree.map(lambda a: a.astype(dtype), variables)
    rgbd = rgbd.astype(dtype)

    def run(x):
        return jax.tree.map(lambda o: o.astype(jnp.float32), predict(variables, x, cfg))
    if rgbd.shape[0] <= max_frames:
        return run(rgbd)

    def one(x):
        return jax.tree.map(lambda o: o[0], run(x[None]))
    return jax.lax.map(one, rgbd, batch_size=max_frames)


def predict_bounded(variables, rgbd, cfg: FrontierNetConfig, max_frames: int,
                    dtype: str = "float32"):
    """``predict`` that puts at most ``max_frames`` frames through the network at once, also
    when it is vmapped, computing in ``dtype``.

    The U-Net's activations grow with the frames it sees together (at S = 320 in float32, 500
    vmapped episodes asked an H100 for one 29 GiB buffer). Past ``max_frames`` the frames go
    through in consecutive groups (``lax.map``). BatchNorm runs on its running statistics, so
    frames do not interact and each gets the same arithmetic as in ``predict`` (up to the float
    rounding of another convolution batch size). Under vmap (over episodes, or a
    ``sparse_batch`` block of them) the vmapped axis is folded into the frames first, so the
    bound holds for the whole batch; vmapped weights are not folded (plain vmap).

    ``dtype`` "bfloat16" runs the network on weights and input rounded to bfloat16 (half the
    activation memory, and the tensor cores' fast path); the outputs come back as float32.
    It is not the float32 network: on random ResNet-34 weights at 64 x 64 the outputs moved by
    6 to 8% of their range and the decoded frontier mask and gain class agreed on 98% of the
    pixels (tests/test_frontiernet.py).

    Args: as ``predict``; max_frames: static, >= 1; dtype: one of ``DTYPES``.
    Returns: (df (..., N, S, S), logits (..., N, S, S, C)) float32, as ``predict``.
    """
    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    group = functools.partial(_in_groups, cfg=cfg, max_frames=max_frames, dtype=dtype)

    @jax.custom_batching.custom_vmap
    def bounded(variables, rgbd):
        return group(variables, rgbd)

    @bounded.def_vmap
    def rule(n, in_batched, variables, rgbd):
        v_batched, x_batched = in_batched
        if any(jax.tree.leaves(v_batched)) or not x_batched:
            v_axes = jax.tree.map(lambda b: 0 if b else None, v_batched)
            out = jax.vmap(group, in_axes=(v_axes, 0 if x_batched else None), axis_size=n)(
                variables, rgbd)
        else:
            frames = bounded(variables, rgbd.reshape((-1,) + rgbd.shape[2:]))
            out = jax.tree.map(lambda o: o.reshape((n, -1) + o.shape[1:]), frames)
        return out, (True, True)

    return bounded(variables, rgbd)


def param_count(variables) -> int:
    """Values in the tree: params plus running statistics, as torch's state dict counts them
    (without num_batches_tracked)."""
    return sum(int(np.prod(a.shape)) for a in jax.tree.leaves(variables))
