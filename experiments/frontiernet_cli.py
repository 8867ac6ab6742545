"""`ofjax frontiernet`: convert FrontierNet's torch checkpoint to JAX, and run it on arrays.

  ofjax frontiernet convert CKPT.pth OUT_DIR [--encoder resnet34]
  ofjax frontiernet eval --weights OUT_DIR --inputs IN.npz --out OUT.npz [--batch B]
  ofjax frontiernet train --out RUN_DIR [--houses N --batch B --iterations K --minutes M ...]

IN.npz holds rgbd (N, S, S, 4) float32 in [0, 1], frames already preprocessed
(``ofjax.frontiernet.preprocess``: RGB / 255, depth min-max per image, S = 320 for the
original). OUT.npz gets df (N, S, S) float32, the raw distance-head output y (the distance to
the nearest frontier is 10 exp(-y) m), and logits (N, S, S, 11) float32 of the gain classes.
``train`` trains it on simulator ground truth (``experiments.train.train_frontiernet``); RUN_DIR/weights
is an OUT_DIR for ``eval``.
"""
from __future__ import annotations

import numpy as np

from experiments import train_flags
from experiments.cli_args import convert_checkpoint, read_npz
from experiments.errors import UsageError


def add_parser(sub) -> None:
    p = sub.add_parser("frontiernet", help="FrontierNet (learned visual frontiers) in JAX: "
                                           "convert its weights, evaluate it on arrays")
    fsub = p.add_subparsers(dest="frontiernet_command", required=True)
    conv = fsub.add_parser("convert", help="FrontierNet .pth -> an orbax weights folder")
    conv.add_argument("checkpoint", help="a torch state dict (.pth), or a dict holding one "
                                         "under 'state_dict' or 'model'")
    conv.add_argument("out_dir", help="new folder for the variables and config.json")
    conv.add_argument("--encoder", default="resnet34", help="resnet34 (the original) or "
                                                            "resnet18")
    ev = fsub.add_parser("eval", help="distance field and gain logits of preprocessed frames")
    ev.add_argument("--weights", required=True, help="folder written by `frontiernet convert`")
    ev.add_argument("--inputs", required=True, help="npz with rgbd (N, S, S, 4) float32")
    ev.add_argument("--out", required=True, help="npz to write: df, logits")
    ev.add_argument("--batch", type=int, default=16, help="frames per network call")
    tr = fsub.add_parser("train", help="train on simulator ground truth (resumable; "
                                       "RUN_DIR/weights is a --weights folder)",
                         description="Flags left out take TrainConfig's values "
                                     "(experiments/train/train_frontiernet.py).")
    train_flags.add_frontiernet_arguments(tr)


def handle(args) -> None:
    if args.frontiernet_command == "convert":
        _convert(args)
    elif args.frontiernet_command == "train":
        _train(args)
    else:
        _eval(args)


def _train(args) -> None:
    from experiments.train import train_frontiernet, training
    training.train_command(train_frontiernet, args)


def _convert(args) -> None:
    from ofjax import frontiernet_convert
    from ofjax.frontiernet import FrontierNetConfig

    convert_checkpoint(args, frontiernet_convert, lambda: FrontierNetConfig(encoder=args.encoder))


def _load_rgbd(path: str, size: int) -> np.ndarray:
    """IN.npz's rgbd, checked; ValueError says what is wrong."""
    arrays = read_npz(path)
    if "rgbd" not in arrays:
        raise ValueError(f"{path} lacks rgbd")
    rgbd = arrays["rgbd"]
    if rgbd.ndim != 4 or rgbd.shape[1:] != (size, size, 4) or rgbd.shape[0] == 0:
        raise ValueError(f"rgbd must be (N, {size}, {size}, 4), got {rgbd.shape}")
    if rgbd.dtype != np.float32:
        raise ValueError(f"rgbd must be float32, got {rgbd.dtype}")
    if not (np.all(rgbd >= 0.0) and np.all(rgbd <= 1.0)):
        raise ValueError("rgbd must lie in [0, 1] (raw frames? preprocess them with "
                         "ofjax.frontiernet.preprocess)")
    return rgbd


def _eval(args) -> None:
    from ofjax import frontiernet, frontiernet_convert

    if args.batch < 1:
        raise UsageError(f"--batch must be positive, got {args.batch}")
    try:
        variables, cfg = frontiernet_convert.load_params(args.weights)
        rgbd = _load_rgbd(args.inputs, cfg.input_size)
    except ValueError as e:
        raise UsageError(str(e)) from None
    n, b = rgbd.shape[0], min(args.batch, rgbd.shape[0])
    # The last chunk is padded to the batch size, so every call has one shape: one compile.
    padded = np.concatenate([rgbd, np.zeros((-n % b,) + rgbd.shape[1:], np.float32)])
    dfs, logits = [], []
    for i in range(0, len(padded), b):
        df, lg = frontiernet.predict_jit(variables, padded[i:i + b], cfg=cfg)
        dfs.append(np.asarray(df))
        logits.append(np.asarray(lg))
    np.savez(args.out, df=np.concatenate(dfs)[:n], logits=np.concatenate(logits)[:n])
    print(args.out)
