"""Train FrontierNet (``ofjax.frontiernet``) on simulator ground truth, resumably, with optax.

``python -m experiments.train.train_frontiernet --out DIR`` (or ``ofjax frontiernet train``): each
iteration is one compiled call that takes a keyframe from each of ``batch`` walkers in the
training houses (``experiments.train.frontiernet_data``: rendered, labelled from the exact geometry
by ``sims.frontier_labels``, preprocessed as the original) and makes one AdamW step; every
``trajectory_keyframes`` iterations the walkers start new walks. Nothing is stored but the
run folder.

Loss per batch, over the pixels of valid rows (F = the label's frontier pixels, class >= 1):
  * distance field: smooth L1 (Huber, ``huber_delta``) between the head's y and the target y,
    pixel weight 1 + ``df_frontier_weight`` on F (frontier pixels are a few percent);
  * gain: softmax cross-entropy of the 11 logits against the class, pixel weight 1 on F and
    ``background_weight`` elsewhere (class 0 there; ``decode`` reads the gain only on
    predicted frontier pixels);
each a weighted mean, total = df + ``gain_weight`` x gain. BatchNorm runs in training mode
(batch statistics, running averages updated into ``batch_stats``). AdamW with a linear warm-up
and a cosine decay over ``iterations``, gradients clipped by global norm.

Runs are resumable (``experiments.train.training``): DIR/checkpoints (params, batch_stats, optimiser,
walkers, PRNG key), DIR/log.jsonl, DIR/curves.png, and DIR/weights in the ``ofjax frontiernet
eval --weights`` format (``ofjax.frontiernet_convert.load_params``). Training houses are
``first_house`` .. + ``houses`` - 1 (default from 10,000: clear of the ObjectNav evaluation's
houses, which count from 0, and of the held-out ones); when training is complete,
``eval_keyframes`` keyframes of walks in ``eval_houses`` held-out houses (from 100,000 on) are
scored with the running statistics: frontier-pixel precision and recall (predicted: decoded
distance < 0.3 m; true: the label's frontier pixels) and gain-class accuracy (argmax = label on
the true frontier pixels).
"""
from __future__ import annotations

import dataclasses
import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments.train import frontiernet_data as fd
from experiments.train import training
from experiments.cli_args import parse_resolution
from experiments.errors import UsageError
from experiments.train_flags import add_frontiernet_arguments as add_arguments  # noqa: F401
from experiments.train.training import EVAL_HOUSE_OFFSET
from ofjax import frontiernet as fnet
from ofjax.frontiernet_convert import save_params
from sims.render import Camera

# Training houses start here: the ObjectNav evaluation draws its houses from 0 on (hundreds of
# them for the benchmark-sized runs), the held-out ones lie from EVAL_HOUSE_OFFSET on.
FIRST_TRAINING_HOUSE = 10_000


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW and its schedule.

    Attributes:
      lr: peak learning rate.  warmup: iterations of the linear warm-up from 0.
      final_fraction: the cosine decay ends at lr x this, at the last iteration.
      weight_decay: AdamW's decoupled weight decay.  clip_norm: global gradient-norm clip.
      compute_dtype: "float32", or "bfloat16": mixed precision, the forward and backward
        pass on bfloat16 copies of the weights and input, while the weights AdamW updates,
        its state, the BatchNorm running statistics and the loss stay float32.
    """

    lr: float = 1e-3
    warmup: int = 500
    final_fraction: float = 0.05
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.compute_dtype not in fnet.DTYPES:
            raise ValueError(f"compute_dtype must be one of {', '.join(fnet.DTYPES)}, got "
                             f"{self.compute_dtype!r}")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights (see the module docstring).

    Attributes:
      huber_delta: smooth-L1 transition of the distance loss, in units of y.
      df_frontier_weight: extra distance-loss weight of frontier pixels.
      background_weight: cross-entropy weight of non-frontier pixels.
      gain_weight: weight of the cross-entropy term in the total.
    """

    huber_delta: float = 1.0
    df_frontier_weight: float = 4.0
    background_weight: float = 0.1
    gain_weight: float = 1.0


@dataclasses.dataclass(frozen=True)
class Programs:
    """What the compiled programs depend on (their static argument)."""

    data: fd.DataConfig
    net: fnet.FrontierNetConfig
    optim: OptimConfig
    loss: LossConfig
    iterations: int


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
      houses: training houses; first_house: the first one's index (below 100,000).
      batch: walkers = keyframes per iteration.
      iterations: optimiser steps in total (across resumed runs).
      minutes: wall-clock budget of this run (checkpointed before it ends).
      checkpoint_every: iterations between checkpoints.
      eval_houses, eval_keyframes: the held-out evaluation at the end (0 houses: none).
      data, net, optim, loss: walks and labels, network, optimiser, loss.
    """

    houses: int = 1024
    first_house: int = FIRST_TRAINING_HOUSE
    batch: int = 32
    iterations: int = 20_000
    minutes: float = 9.0
    checkpoint_every: int = 250
    eval_houses: int = 64
    eval_keyframes: int = 2048
    data: fd.DataConfig = fd.DataConfig()
    net: fnet.FrontierNetConfig = fnet.FrontierNetConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()

    @property
    def programs(self) -> Programs:
        """The static part the compiled programs depend on (minutes, checkpoints and the
        evaluation do not recompile them)."""
        return Programs(data=self.data, net=self.net, optim=self.optim, loss=self.loss,
                        iterations=self.iterations)


def optimizer(cfg: Programs) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW on the warm-up + cosine schedule over the run."""
    o = cfg.optim
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, o.lr, min(o.warmup, max(cfg.iterations - 1, 1)), max(cfg.iterations, 2),
        end_value=o.lr * o.final_fraction)
    return optax.chain(optax.clip_by_global_norm(o.clip_norm),
                       optax.adamw(schedule, weight_decay=o.weight_decay))


def losses(df, logits, batch: fd.Batch, cfg: LossConfig) -> dict:
    """{"loss", "loss/df", "loss/gain"} of head outputs df (B, S, S), logits (B, S, S, C)."""
    frontier = batch.gain > 0
    valid = batch.valid[:, None, None]
    w_df = jnp.where(valid, 1.0 + cfg.df_frontier_weight * frontier, 0.0)
    l_df = jnp.sum(w_df * optax.huber_loss(df, batch.df, delta=cfg.huber_delta)) / jnp.maximum(
        w_df.sum(), 1e-6)
    w_ce = jnp.where(valid, jnp.where(frontier, 1.0, cfg.background_weight), 0.0)
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, batch.gain)
    l_ce = jnp.sum(w_ce * ce) / jnp.maximum(w_ce.sum(), 1e-6)
    return {"loss": l_df + cfg.gain_weight * l_ce, "loss/df": l_df, "loss/gain": l_ce}


def counts(df, logits, batch: fd.Batch, net: fnet.FrontierNetConfig) -> dict:
    """Pixel counts over valid rows: tp, fp, fn (frontier pixels) and gain_hit (argmax = label
    on the true frontier pixels); int32 scalars."""
    pred = fnet.distance(df, net) < net.frontier_dist
    true = batch.gain > 0
    valid = batch.valid[:, None, None]
    hit = true & (jnp.argmax(logits, -1) == batch.gain)
    return {k: jnp.sum(v & valid, dtype=jnp.int32) for k, v in
            (("tp", pred & true), ("fp", pred & ~true), ("fn", ~pred & true), ("gain_hit", hit))}


def scores(c: dict) -> dict:
    """precision, recall, gain_accuracy of summed ``counts`` (NaN when undefined)."""
    tp, fp, fn, hit = (float(c[k]) for k in ("tp", "fp", "fn", "gain_hit"))
    ratio = lambda a, b: a / b if b > 0 else float("nan")  # noqa: E731
    return {"precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn),
            "gain_accuracy": ratio(hit, tp + fn)}


def update(params, batch_stats, opt_state, batch: fd.Batch, cfg: Programs):
    """One optimiser step on a batch: (params, batch_stats, opt_state, stats)."""
    model = fnet.FrontierNet(cfg.net)
    dtype = cfg.optim.compute_dtype

    def loss_fn(params):
        # The cast is inside the differentiated function: gradients arrive in float32.
        low = jax.tree.map(lambda a: a.astype(dtype), params)
        (df, logits), new = model.apply({"params": low, "batch_stats": batch_stats},
                                        batch.rgbd.astype(dtype), train=True,
                                        mutable=["batch_stats"])
        df, logits = df.astype(jnp.float32), logits.astype(jnp.float32)
        terms = losses(df, logits, batch, cfg.loss)
        return terms["loss"], (terms, new["batch_stats"], df, logits)

    (_, (terms, batch_stats, df, logits)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        params)
    updates, opt_state = optimizer(cfg).update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    c = counts(df, logits, batch, cfg.net)
    stats = {**terms, "grad_norm": optax.tree.norm(grads),
             "frontier_fraction": jnp.mean(batch.gain > 0),
             "train/precision": c["tp"] / jnp.maximum(c["tp"] + c["fp"], 1),
             "train/recall": c["tp"] / jnp.maximum(c["tp"] + c["fn"], 1)}
    return params, batch_stats, opt_state, stats


@functools.partial(jax.jit, static_argnames="cfg", donate_argnums=(1, 2, 3, 4))
def iteration(hs: fd.HouseSet, params, batch_stats, opt_state, walkers: fd.Walkers,
              cfg: Programs):
    """A keyframe from every walker, then one step: (params, batch_stats, opt_state, walkers,
    stats)."""
    walkers, batch = fd.keyframes(hs, walkers, cfg.data, cfg.net)
    params, batch_stats, opt_state, stats = update(params, batch_stats, opt_state, batch, cfg)
    return params, batch_stats, opt_state, walkers, stats


@functools.partial(jax.jit, static_argnames="net")
def _eval_counts(variables, batch: fd.Batch, net: fnet.FrontierNetConfig):
    df, logits = fnet.predict(variables, batch.rgbd, net)
    return counts(df, logits, batch, net)


def evaluate(variables, hs: fd.HouseSet, cfg: TrainConfig) -> dict:
    """Scores of ``cfg.eval_keyframes`` keyframes of walks in ``hs`` (walker b in house
    b mod H, fixed seeds), in batches of ``cfg.batch``; rows past the count are masked."""
    b, walk = cfg.batch, cfg.data.trajectory_keyframes
    total = {"tp": 0, "fp": 0, "fn": 0, "gain_hit": 0}
    walkers = None
    for i in range(-(-cfg.eval_keyframes // b)):
        if i % walk == 0:
            walkers = fd.reset(hs, np.arange(b) % hs.size,
                               jax.random.PRNGKey(cfg.data.seed + 1 + i // walk), cfg.data)
        walkers, batch = fd.keyframes(hs, walkers, cfg.data, cfg.net)
        batch = batch.replace(valid=batch.valid & (i * b + jnp.arange(b) < cfg.eval_keyframes))
        for k, v in _eval_counts(variables, batch, cfg.net).items():
            total[k] += int(v)
    return scores(total)


def train(cfg: TrainConfig, out: str, progress: bool = True) -> dict:
    """Train (resuming from ``out``/checkpoints if present); returns the run's summary."""
    t_start = training.start(out, cfg)
    hs = fd.make_house_set(cfg.data, cfg.first_house, cfg.houses)
    key, k_init, k_walk = jax.random.split(jax.random.PRNGKey(cfg.data.seed), 3)
    variables = fnet.init_variables(k_init, cfg.net)
    state = {"params": variables["params"], "batch_stats": variables["batch_stats"],
             "opt_state": optimizer(cfg.programs).init(variables["params"]),
             "walkers": _new_walks(hs, k_walk, cfg), "key": key, "iteration": jnp.int32(0)}
    hs = jax.device_put(hs, jax.devices()[0])

    def step(state, it):
        key, walkers = state["key"], state["walkers"]
        if it % cfg.data.trajectory_keyframes == 0 and it > 0:
            key, sub = jax.random.split(key)
            walkers = _new_walks(hs, sub, cfg)
        params, batch_stats, opt_state, walkers, stats = iteration(
            hs, state["params"], state["batch_stats"], state["opt_state"], walkers,
            cfg.programs)
        return {"params": params, "batch_stats": batch_stats, "opt_state": opt_state,
                "walkers": walkers, "key": key}, stats

    count = ("keyframes", cfg.batch, "keyframes_per_s")
    done = training.run(
        out, state, step, iterations=cfg.iterations, minutes=cfg.minutes,
        checkpoint_every=cfg.checkpoint_every, t_start=t_start, count=count,
        postfix=lambda s: {"loss": f"{s['loss']:.3f}", "P": f"{s['train/precision']:.2f}",
                           "R": f"{s['train/recall']:.2f}"},
        progress=progress)
    variables = {"params": done.state["params"], "batch_stats": done.state["batch_stats"]}
    summary = training.finish(
        out, lambda path: save_params(variables, cfg.net, path),
        ("loss", "loss/df", "loss/gain", "train/precision", "train/recall"), done, count)
    summary["params"] = fnet.param_count(variables)
    if done.iterations >= cfg.iterations and cfg.eval_houses:
        held_out = fd.make_house_set(cfg.data, EVAL_HOUSE_OFFSET, cfg.eval_houses)
        summary.update({"eval/keyframes": cfg.eval_keyframes,
                        **{f"eval/{k}": v for k, v in evaluate(variables, held_out,
                                                                cfg).items()}})
    return training.write_summary(out, summary)


def _new_walks(hs: fd.HouseSet, key, cfg: TrainConfig) -> fd.Walkers:
    """Fresh walks of the ``batch`` walkers, each in a house drawn uniformly."""
    k_house, k_walk = jax.random.split(key)
    house = jax.random.randint(k_house, (cfg.batch,), 0, hs.size)
    return fd.reset(hs, house, k_walk, cfg.data)


def config_from_args(args) -> TrainConfig:
    """TrainConfig of parsed ``add_arguments`` flags (None: TrainConfig's value); ValueError
    on bad values."""
    d = TrainConfig()
    args = training.with_defaults(
        args, houses=d.houses, first_house=d.first_house, batch=d.batch,
        iterations=d.iterations, minutes=d.minutes, checkpoint_every=d.checkpoint_every,
        eval_houses=d.eval_houses, eval_keyframes=d.eval_keyframes, encoder=d.net.encoder,
        input_size=d.net.input_size, lr=d.optim.lr, dtype=d.optim.compute_dtype)
    try:
        width, height = parse_resolution(args.resolution)
    except UsageError as e:
        raise ValueError(f"--resolution: {e}") from None
    positive = ("houses", "batch", "iterations", "minutes", "checkpoint_every", "lr")
    bad = [f"--{k.replace('_', '-')}" for k in positive if not getattr(args, k) > 0]
    if bad or args.eval_houses < 0 or args.eval_keyframes < 1:
        raise ValueError(f"{', '.join(bad) or '--eval-houses / --eval-keyframes'} must be "
                         f"positive")
    if args.first_house < 0 or args.first_house + args.houses > EVAL_HOUSE_OFFSET:
        raise ValueError(f"training houses {args.first_house} .. "
                         f"{args.first_house + args.houses - 1} must lie in [0, "
                         f"{EVAL_HOUSE_OFFSET}) (from {EVAL_HOUSE_OFFSET} on they are held out)")
    try:
        net = fnet.FrontierNetConfig(encoder=args.encoder, input_size=args.input_size)
    except ValueError as e:
        raise ValueError(f"--encoder / --input-size: {e}") from None
    try:
        optim = dataclasses.replace(d.optim, lr=args.lr, compute_dtype=args.dtype)
    except ValueError as e:
        raise ValueError(f"--dtype: {e}") from None
    return TrainConfig(
        houses=args.houses, first_house=args.first_house, batch=args.batch,
        iterations=args.iterations, minutes=args.minutes, checkpoint_every=args.checkpoint_every,
        eval_houses=args.eval_houses, eval_keyframes=args.eval_keyframes, net=net,
        data=dataclasses.replace(d.data, camera=Camera(width=width, height=height)),
        optim=optim)


if __name__ == "__main__":
    training.main(sys.modules[__name__])
