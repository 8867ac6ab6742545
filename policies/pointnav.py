"""habitat-baselines' PointNavResNetPolicy (DD-PPO PointNav, the policy VLFM's weights fit) in flax.

The network, for N environments and one step (shapes for the default config):

  depth (N, 224, 224, 1) in [0, 1] -> 2x2 average pool -> ResNet (GroupNorm) -> (N, 4, 4, 256)
    -> compression conv3x3 + GroupNorm(1) + ReLU -> (N, 4, 4, 128)
    -> flatten in torch's C, H, W order -> visual_fc Linear(2048, 512) + ReLU
  pointgoal (rho, theta) -> goal_embedding Linear([rho, cos(-theta), sin(-theta)]) -> 32
  previous action -> prev_action_embedding Embedding(5, 32) of (action + 1), 0 at episode start
  concat(visual 512, goal 32, action 32) -> 2-layer LSTM (hidden 512) -> actor logits (4),
  critic value (1)

The recurrent state is habitat's (N, 2 * layers, hidden) array [h_l0, h_l1, c_l0, c_l1]; it is
zeroed where ``mask`` is 0 (an episode's first step) before the step, as habitat does.

Parameter names follow the module names here; ``policies/pointnav_convert.py`` maps habitat's
state dict onto them. Actions: STOP 0, MOVE_FORWARD 1, TURN_LEFT 2, TURN_RIGHT 3.

Everything is pure: ``step`` and ``unroll`` take ``cfg`` as a static argument under jit.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# habitat sizes the compression so that its flattened output has about this many values.
_COMPRESSED_SIZE = 2048
# Backbone name -> (block kind, blocks per stage), as habitat's resnet18 / resnet50.
BACKBONES = {"resnet18": ("basic", (2, 2, 2, 2)), "resnet50": ("bottleneck", (3, 4, 6, 3))}
EXPANSION = {"basic": 1, "bottleneck": 4}
RESIZE_MODES = ("cv2_area", "torch_area")


@dataclasses.dataclass(frozen=True)
class PointNavConfig:
    """Static network settings; defaults are VLFM's checkpoint (habitat's resnet18 PointNav).

    Attributes:
      backbone: "resnet18" (BasicBlock [2, 2, 2, 2], the checkpoint) or "resnet50"
        (Bottleneck [3, 4, 6, 3], the paper's table).
      base_planes: channels of the first stage (stages have 1, 2, 4, 8 times as many).
      norm_groups: GroupNorm groups in the backbone (habitat: base_planes // 2).
      hidden_size: LSTM width and visual_fc output.
      num_layers: LSTM layers.
      num_actions: action logits (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT).
      goal_embedding, action_embedding: widths of the two small embeddings.
      depth_min, depth_max: m, the depth sensor's range; depth is clipped to it, then mapped
        linearly to [0, 1].
      input_size: S, the square depth input (S x S) the network sees.
      resize: how ``preprocess_depth`` shrinks a frame to S x S: "cv2_area" (cv2.INTER_AREA) or
        "torch_area" (torch's interpolate(mode="area"), i.e. adaptive average pooling, which is
        what VLFM's ``image_resize`` calls, hence the default: the weights saw that). They
        differ when the ratio is not an integer (480 x 640 -> 224 x 224).
    """

    backbone: str = "resnet18"
    base_planes: int = 32
    norm_groups: int = 16
    hidden_size: int = 512
    num_layers: int = 2
    num_actions: int = 4
    goal_embedding: int = 32
    action_embedding: int = 32
    depth_min: float = 0.5
    depth_max: float = 5.0
    input_size: int = 224
    resize: str = "torch_area"

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}: expected one of "
                             f"{', '.join(BACKBONES)}")
        if self.resize not in RESIZE_MODES:
            raise ValueError(f"unknown resize {self.resize!r}: expected one of "
                             f"{', '.join(RESIZE_MODES)}")
        if self.input_size < 2:
            raise ValueError(f"input_size must be at least 2, got {self.input_size}")

    @property
    def final_spatial(self) -> int:
        """Side of the backbone's output: the pooled input shrinks 32x, rounding up."""
        return math.ceil(self.input_size // 2 / 32)

    @property
    def final_channels(self) -> int:
        kind, _ = BACKBONES[self.backbone]
        return self.base_planes * 8 * EXPANSION[kind]

    @property
    def compression_channels(self) -> int:
        """habitat's round(2048 / (h w)): 128 at 224 x 224 input."""
        return round(_COMPRESSED_SIZE / self.final_spatial ** 2)

    @property
    def state_rows(self) -> int:
        """Rows of the recurrent state: h and c per LSTM layer."""
        return 2 * self.num_layers


# ---------------------------------------------------------------------------------------------
# Inputs


def _area_weights(n_in: int, n_out: int, mode: str) -> np.ndarray:
    """(n_out, n_in) float32 resampling weights along one axis (each row sums to 1).

    cv2_area: output cell i covers the input interval [i s, (i + 1) s), s = n_in / n_out, and
    each input pixel weighs by its overlap with it. torch_area: the integer bins
    [floor(i s), ceil((i + 1) s)) averaged uniformly (adaptive average pooling).
    """
    if mode not in RESIZE_MODES:
        raise ValueError(f"unknown resize {mode!r}: expected one of {', '.join(RESIZE_MODES)}")
    if n_out > n_in:
        raise ValueError(f"area resize only shrinks: {n_in} -> {n_out}")
    i = np.arange(n_out)[:, None]
    j = np.arange(n_in)[None, :]
    if mode == "cv2_area":
        scale = n_in / n_out
        overlap = np.minimum((i + 1) * scale, j + 1) - np.maximum(i * scale, j)
        w = np.clip(overlap, 0.0, None) / scale
    else:
        lo, hi = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        w = ((j >= lo) & (j < hi)) / (hi - lo)
    return w.astype(np.float32)


def area_resize(image, size: tuple[int, int], mode: str = "cv2_area"):
    """(..., H, W) -> (..., h, w) area-interpolated shrink, as two matmuls with fixed weights.

    ``mode`` as ``PointNavConfig.resize``; jax.image.resize has no area mode.
    """
    h_in, w_in = image.shape[-2:]
    if (h_in, w_in) == tuple(size):
        return jnp.asarray(image)
    rows = _area_weights(h_in, size[0], mode)
    cols = _area_weights(w_in, size[1], mode)
    # HIGHEST: on GPU the default matmul precision would round depth to ~3 digits.
    return jnp.einsum("ih,...hw,jw->...ij", rows, image, cols,
                      precision=jax.lax.Precision.HIGHEST)


def preprocess_depth(depth_m, cfg: PointNavConfig):
    """Metric z-depth (..., H, W) in m -> policy input (..., S, S, 1) in [0, 1].

    As habitat's depth sensor and VLFM: clip to [depth_min, depth_max], map linearly to [0, 1],
    then area-resize the frame to S x S. A 0 ("no return", how ``sims.render`` and most depth
    drivers mark a pixel with nothing in range) reads as depth_max: habitat's sensor, which the
    weights were trained on, saturates there for everything beyond its range.
    """
    d = jnp.asarray(depth_m, jnp.float32)
    d = jnp.clip(jnp.where(d > 0, d, cfg.depth_max), cfg.depth_min, cfg.depth_max)
    d = (d - cfg.depth_min) / (cfg.depth_max - cfg.depth_min)
    s = cfg.input_size
    return area_resize(d, (s, s), cfg.resize)[..., None]


def pointgoal(pose, goal_xy):
    """(rho, theta) (..., 2) of world goal ``goal_xy`` (..., 2) seen from ``pose`` (..., 3).

    pose is (x, y, yaw) in the world (yaw counter-clockwise from +x); rho in m, theta in rad in
    (-pi, pi], positive when the goal is to the agent's left.
    """
    d = goal_xy - pose[..., :2]
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    forward = c * d[..., 0] + s * d[..., 1]
    left = -s * d[..., 0] + c * d[..., 1]
    return jnp.stack([jnp.hypot(forward, left), jnp.arctan2(left, forward)], -1)


def initial_state(n: int, cfg: PointNavConfig):
    """(n, 2 * layers, hidden) zeros: the recurrent state before any step."""
    return jnp.zeros((n, cfg.state_rows, cfg.hidden_size), jnp.float32)


# ---------------------------------------------------------------------------------------------
# Modules


def _conv(features: int, kernel: int, stride: int, name: str) -> nn.Conv:
    """Bias-free square conv padded by kernel // 2 on each side, as every conv in habitat's
    ResNet (7x7 pad 3, 3x3 pad 1, 1x1 pad 0)."""
    p = kernel // 2
    return nn.Conv(features, (kernel, kernel), strides=stride, padding=((p, p), (p, p)),
                   use_bias=False, name=name)


def _norm(groups: int, name: str) -> nn.GroupNorm:
    # torch's eps; the two-pass variance keeps float32 parity with torch's GroupNorm.
    return nn.GroupNorm(num_groups=groups, epsilon=1e-5, use_fast_variance=False, name=name)


class BasicBlock(nn.Module):
    """relu(norm2(conv2(relu(norm1(conv1(x))))) + residual): two 3x3 convs, expansion 1.

    Attributes:
      planes: output channels.  stride: of conv1 and of the downsample.  groups: GroupNorm's.
    The residual is a 1x1 conv + GroupNorm ("downsample") when the shape changes.
    """

    planes: int
    stride: int
    groups: int

    @nn.compact
    def __call__(self, x):
        y = nn.relu(_norm(self.groups, "norm1")(_conv(self.planes, 3, self.stride, "conv1")(x)))
        y = _norm(self.groups, "norm2")(_conv(self.planes, 3, 1, "conv2")(y))
        return nn.relu(y + _residual(x, self.planes, self.stride, self.groups))


class Bottleneck(nn.Module):
    """habitat's resnet50 block: 1x1 (planes), 3x3 (planes, stride), 1x1 (4 planes), each with
    GroupNorm, ReLU between them and after the residual sum.

    Attributes: as ``BasicBlock``; the output has 4 * planes channels.
    """

    planes: int
    stride: int
    groups: int

    @nn.compact
    def __call__(self, x):
        y = nn.relu(_norm(self.groups, "norm1")(_conv(self.planes, 1, 1, "conv1")(x)))
        y = nn.relu(_norm(self.groups, "norm2")(_conv(self.planes, 3, self.stride, "conv2")(y)))
        y = _norm(self.groups, "norm3")(_conv(self.planes * 4, 1, 1, "conv3")(y))
        return nn.relu(y + _residual(x, self.planes * 4, self.stride, self.groups))


def _residual(x, out: int, stride: int, groups: int):
    """x, or its 1x1-conv + GroupNorm projection to ``out`` channels where the block changes
    stride or width. Called inside a block's compact ``__call__``: the params are the block's.
    """
    if stride == 1 and x.shape[-1] == out:
        return x
    x = _conv(out, 1, stride, "downsample_conv")(x)
    return _norm(groups, "downsample_norm")(x)


class ResNet(nn.Module):
    """habitat's GroupNorm ResNet: (N, H, W, C) -> (N, ceil(H / 32), ceil(W / 32), channels).

    Stem: conv7x7 stride 2 + GroupNorm + ReLU + maxpool 3x3 stride 2 pad 1; then four stages
    ``layer{1..4}_{block}`` of width base, 2 base, 4 base, 8 base; stages 2-4 start with stride 2.
    """

    cfg: PointNavConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.cfg
        kind, blocks = BACKBONES[cfg.backbone]
        block = BasicBlock if kind == "basic" else Bottleneck
        x = _conv(cfg.base_planes, 7, 2, "stem_conv")(x)
        x = nn.relu(_norm(cfg.norm_groups, "stem_norm")(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for stage, n in enumerate(blocks):
            for b in range(n):
                stride = 2 if stage > 0 and b == 0 else 1
                x = block(cfg.base_planes * 2 ** stage, stride, cfg.norm_groups,
                          name=f"layer{stage + 1}_{b}")(x)
        return x


class VisualEncoder(nn.Module):
    """Depth (N, S, S, 1) in [0, 1] -> (N, 512) visual features.

    2x2 average pool, ResNet, compression conv3x3 + GroupNorm(1) + ReLU to
    (N, f, f, compression_channels), flatten in C, H, W order (torch's, which visual_fc's
    weights expect), Linear + ReLU.
    """

    cfg: PointNavConfig

    @nn.compact
    def __call__(self, depth):
        cfg = self.cfg
        x = nn.avg_pool(depth, (2, 2), strides=(2, 2))
        x = ResNet(cfg, name="backbone")(x)
        x = _conv(cfg.compression_channels, 3, 1, "compression_conv")(x)
        x = nn.relu(_norm(1, "compression_norm")(x))
        x = jnp.transpose(x, (0, 3, 1, 2)).reshape(x.shape[0], -1)
        return nn.relu(nn.Dense(cfg.hidden_size, name="visual_fc")(x))


class LSTMStack(nn.Module):
    """``num_layers`` LSTM cells applied in sequence for one step (torch's nn.LSTM semantics).

    Takes x (N, in) and habitat's state (N, 2 L, H) = [h_0 .. h_{L-1}, c_0 .. c_{L-1}];
    returns the top layer's h (N, H) and the new state. Cell ``layer{l}`` holds flax's per-gate
    kernels ``i{i,f,g,o}`` (input) and ``h{i,f,g,o}`` (hidden, with the summed bias).
    """

    hidden_size: int
    num_layers: int

    @nn.compact
    def __call__(self, x, state):
        n_layers = self.num_layers
        hs, cs = [], []
        for layer in range(n_layers):
            cell = nn.OptimizedLSTMCell(self.hidden_size, name=f"layer{layer}")
            (c, h), x = cell((state[:, n_layers + layer], state[:, layer]), x)
            hs.append(h)
            cs.append(c)
        return x, jnp.stack(hs + cs, axis=1)


class PointNavPolicy(nn.Module):
    """One step of N environments: (depth, pointgoal, prev_action, mask, state) ->
    (logits (N, A), value (N,), new state (N, 2 L, H)).

    Inputs: depth (N, S, S, 1) float in [0, 1]; pointgoal (N, 2) (rho m, theta rad, positive
    left); prev_action (N,) int, the action taken before this step; mask (N,), 0 at an
    episode's first step (the state and the previous action are then ignored); state as
    ``initial_state``.
    """

    cfg: PointNavConfig

    @nn.compact
    def __call__(self, depth, pointgoal, prev_action, mask, state):
        cfg = self.cfg
        n, s = depth.shape[0], cfg.input_size
        if depth.shape != (n, s, s, 1):
            raise ValueError(f"depth must be (N, {s}, {s}, 1), got {depth.shape}")
        if state.shape != (n, cfg.state_rows, cfg.hidden_size):
            raise ValueError(f"state must be (N, {cfg.state_rows}, {cfg.hidden_size}) with "
                             f"N = {n}, got {state.shape}")
        keep = jnp.asarray(mask) != 0
        visual = VisualEncoder(cfg, name="visual_encoder")(depth)
        rho, theta = pointgoal[:, 0], pointgoal[:, 1]
        goal = jnp.stack([rho, jnp.cos(-theta), jnp.sin(-theta)], -1)
        goal = nn.Dense(cfg.goal_embedding, name="goal_embedding")(goal)
        # Index 0 is habitat's "no previous action" token for an episode's first step.
        token = jnp.where(keep, prev_action + 1, 0)
        prev = nn.Embed(cfg.num_actions + 1, cfg.action_embedding,
                        name="prev_action_embedding")(token)
        x = jnp.concatenate([visual, goal, prev], -1)
        state = jnp.where(keep[:, None, None], state, 0.0)
        x, state = LSTMStack(cfg.hidden_size, cfg.num_layers, name="lstm")(x, state)
        logits = nn.Dense(cfg.num_actions, name="actor")(x)
        value = nn.Dense(1, name="critic")(x)[:, 0]
        return logits, value, state


# ---------------------------------------------------------------------------------------------
# Pure functions


def _init(key, cfg: PointNavConfig):
    """Random parameters (flax's initialisers; real weights come from ``pointnav_convert``)."""
    s = cfg.input_size
    return PointNavPolicy(cfg).init(
        key, jnp.zeros((1, s, s, 1)), jnp.zeros((1, 2)), jnp.zeros((1,), jnp.int32),
        jnp.zeros((1,)), initial_state(1, cfg))["params"]


# Jitted (run eagerly, flax's init dispatches every layer op by op: ~25 s on a CPU) without
# backend optimisation: the program runs once, and optimising it took ~17 s of a CPU's compile.
init_params = jax.jit(_init, static_argnames="cfg",
                      compiler_options={"xla_backend_optimization_level": 0})


def abstract_params(cfg: PointNavConfig):
    """The parameter tree's shapes and dtypes (jax.ShapeDtypeStruct leaves), computing nothing."""
    return jax.eval_shape(functools.partial(_init, cfg=cfg), jax.random.key(0))


def step(params, obs_depth, pointgoal, prev_action, mask, hidden, cfg: PointNavConfig):
    """One step of N environments -> (logits (N, A), value (N,), hidden (N, 2 L, H)).

    Arguments as ``PointNavPolicy``; jit with ``cfg`` static.
    """
    return PointNavPolicy(cfg).apply({"params": params}, obs_depth, pointgoal, prev_action,
                                     mask, hidden)


def unroll(params, depth, pointgoal, prev_actions, masks, hidden, cfg: PointNavConfig):
    """T steps as a scan: inputs with a leading time axis (T, N, ...), ``hidden`` (N, 2 L, H)
    before step 0 -> (logits (T, N, A), values (T, N), hidden after step T - 1)."""
    def one(h, x):
        logits, value, h = step(params, *x, h, cfg)
        return h, (logits, value)

    hidden, (logits, values) = jax.lax.scan(one, hidden, (depth, pointgoal, prev_actions, masks))
    return logits, values, hidden


# One jitted entry shared by the CLI and callers, so equal shapes and configs compile once.
unroll_jit = jax.jit(unroll, static_argnames="cfg")


def param_count(params) -> int:
    return sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
