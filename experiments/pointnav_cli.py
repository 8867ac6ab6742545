"""`ofjax pointnav`: convert habitat's PointNav checkpoint to JAX, and run the policy on arrays.

  ofjax pointnav convert CKPT.pth OUT_DIR [--backbone resnet18]
  ofjax pointnav eval --weights OUT_DIR --inputs IN.npz --out OUT.npz
  ofjax pointnav train --out RUN_DIR [--envs N --iterations K --minutes M ...]

IN.npz holds T steps of N environments: depth (T, N, S, S, 1) float32 in [0, 1] (the policy's
preprocessed input), pointgoal (T, N, 2) float32 (rho m, theta rad, positive left), masks (T, N)
bool or integer (0 at an episode's first step), prev_actions (T, N) integer in [0, A). The
recurrent state starts at zero and is carried over the T steps. OUT.npz gets logits (T, N, A),
values (T, N) and the final hidden state (N, 2 L, H).
"""
from __future__ import annotations

import numpy as np

from experiments import train_flags
from experiments.cli_args import convert_checkpoint, read_npz
from experiments.errors import UsageError


def add_parser(sub) -> None:
    p = sub.add_parser("pointnav", help="habitat's DD-PPO PointNav policy in JAX: convert "
                                        "its weights, evaluate it on arrays")
    psub = p.add_subparsers(dest="pointnav_command", required=True)
    conv = psub.add_parser("convert", help="habitat .pth checkpoint -> an orbax weights folder")
    conv.add_argument("checkpoint", help="habitat checkpoint (.pth) with a 'state_dict'")
    conv.add_argument("out_dir", help="new folder for the params and config.json")
    conv.add_argument("--backbone", default="resnet18",
                      help="resnet18 (VLFM's checkpoint) or resnet50")
    ev = psub.add_parser("eval", help="logits and recurrent state over T steps of an .npz")
    ev.add_argument("--weights", required=True, help="folder written by `pointnav convert`")
    ev.add_argument("--inputs", required=True, help="npz: depth, pointgoal, masks, prev_actions")
    ev.add_argument("--out", required=True, help="npz to write: logits, values, hidden")
    tr = psub.add_parser("train", help="PPO in the procedural houses (resumable; "
                                       "RUN_DIR/weights is a --weights folder)",
                         description="Flags left out take TrainConfig's values "
                                     "(experiments/train/train_pointnav.py).")
    train_flags.add_pointnav_arguments(tr)


def handle(args) -> None:
    if args.pointnav_command == "convert":
        _convert(args)
    elif args.pointnav_command == "train":
        _train(args)
    else:
        _eval(args)


def _train(args) -> None:
    from experiments.train import train_pointnav, training
    training.train_command(train_pointnav, args)


def _convert(args) -> None:
    from policies import pointnav_convert
    from policies.pointnav import PointNavConfig

    convert_checkpoint(args, pointnav_convert, lambda: PointNavConfig(backbone=args.backbone))


def _load_inputs(path: str, cfg) -> dict[str, np.ndarray]:
    """IN.npz's four arrays, checked; ValueError names the first bad one."""
    arrays = read_npz(path)
    missing = [k for k in ("depth", "pointgoal", "masks", "prev_actions") if k not in arrays]
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}")
    depth = arrays["depth"]
    s = cfg.input_size
    if depth.ndim != 5 or depth.shape[2:] != (s, s, 1) or 0 in depth.shape:
        raise ValueError(f"depth must be (T, N, {s}, {s}, 1), got {depth.shape}")
    tn = depth.shape[:2]
    expect = {"depth": (*tn, s, s, 1), "pointgoal": (*tn, 2), "masks": tn, "prev_actions": tn}
    for k, shape in expect.items():
        if arrays[k].shape != shape:
            raise ValueError(f"{k} must be {shape} (T, N from depth), got {arrays[k].shape}")
    for k in ("depth", "pointgoal"):
        if arrays[k].dtype != np.float32:
            raise ValueError(f"{k} must be float32, got {arrays[k].dtype}")
    if not (np.all(depth >= 0.0) and np.all(depth <= 1.0)):
        raise ValueError("depth must lie in [0, 1] (metric depth? normalise it with "
                         "policies.pointnav.preprocess_depth)")
    if not np.all(np.isfinite(arrays["pointgoal"])):
        raise ValueError("pointgoal holds non-finite values")
    masks, prev = arrays["masks"], arrays["prev_actions"]
    if not (masks.dtype == bool or np.issubdtype(masks.dtype, np.integer)):
        raise ValueError(f"masks must be bool or integer, got {masks.dtype}")
    if not np.issubdtype(prev.dtype, np.integer):
        raise ValueError(f"prev_actions must be integer, got {prev.dtype}")
    if prev.min() < 0 or prev.max() >= cfg.num_actions:
        raise ValueError(f"prev_actions must lie in [0, {cfg.num_actions})")
    return {"depth": depth, "pointgoal": arrays["pointgoal"], "masks": masks != 0,
            "prev_actions": prev.astype(np.int32)}


def _eval(args) -> None:
    from policies import pointnav, pointnav_convert

    try:
        params, cfg = pointnav_convert.load_params(args.weights)
        x = _load_inputs(args.inputs, cfg)
    except ValueError as e:
        raise UsageError(str(e)) from None
    n = x["depth"].shape[1]
    logits, values, hidden = pointnav.unroll_jit(
        params, x["depth"], x["pointgoal"], x["prev_actions"], x["masks"],
        pointnav.initial_state(n, cfg), cfg=cfg)
    np.savez(args.out, logits=np.asarray(logits), values=np.asarray(values),
             hidden=np.asarray(hidden))
    print(args.out)
