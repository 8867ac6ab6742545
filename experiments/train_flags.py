"""The training commands' flags (`ofjax frontiernet train`, `ofjax pointnav train` and the
training modules' ``python -m`` entries), in a module without JAX: the `ofjax` parser shows
them under --help without loading the trainers, and the trainers read them without importing
the command.
"""
from __future__ import annotations


def add_frontiernet_arguments(p) -> None:
    """The training flags (`ofjax frontiernet train` and ``python -m
    experiments.train.train_frontiernet``). Those left out are None: ``train_frontiernet.
    config_from_args`` takes TrainConfig's values (here, without JAX, they are not known)."""
    p.add_argument("--out", required=True, help="run folder (resumed if it holds checkpoints)")
    p.add_argument("--houses", type=int, help="training houses")
    p.add_argument("--first-house", type=int,
                   help="index of the first training house (held-out houses are refused)")
    p.add_argument("--batch", type=int, help="keyframes per iteration")
    p.add_argument("--iterations", type=int,
                   help="optimiser steps in total, across resumed runs")
    p.add_argument("--minutes", type=float, help="this run's time budget")
    p.add_argument("--checkpoint-every", type=int)
    p.add_argument("--eval-houses", type=int,
                   help="held-out houses scored when training is complete (0: none)")
    p.add_argument("--eval-keyframes", type=int)
    p.add_argument("--encoder", help="resnet34 (the original) or resnet18")
    p.add_argument("--input-size", type=int,
                   help="side of the network's square input (a multiple of 32)")
    p.add_argument("--resolution", default="160x120", help="WxH of the RGB-D sensor")
    p.add_argument("--lr", type=float, help="peak AdamW learning rate")
    p.add_argument("--dtype", help="computation dtype: float32, or bfloat16 (mixed precision, "
                                   "float32 weights)")
    p.add_argument("--no-progress", action="store_true")


def add_pointnav_arguments(p) -> None:
    """The training flags (`ofjax pointnav train` and ``python -m experiments.train.train_pointnav``).
    Those left out are None: ``train_pointnav.config_from_args`` takes TrainConfig's values
    (here, without JAX, they are not known)."""
    p.add_argument("--out", required=True, help="run folder (resumed if it holds checkpoints)")
    p.add_argument("--envs", type=int, help="environments = training houses")
    p.add_argument("--iterations", type=int,
                   help="collect + update rounds in total, across resumed runs (0: no "
                   "training, e.g. to score --init's weights on the held-out houses)")
    p.add_argument("--minutes", type=float, help="this run's time budget")
    p.add_argument("--eval-houses", type=int,
                   help="held-out houses scored when training is complete")
    p.add_argument("--init", help="weights folder to start from when RUN_DIR has no checkpoint "
                                  "yet")
    p.add_argument("--rollout-steps", type=int)
    p.add_argument("--resolution", default="160x120", help="WxH of the depth sensor")
    p.add_argument("--input-size", type=int,
                   help="side of the network's square depth input (at most the sensor's)")
    p.add_argument("--backbone", help="resnet18 or resnet50")
    p.add_argument("--no-progress", action="store_true")
