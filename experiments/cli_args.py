"""The command line's shared pieces: flag parsers, the run flags that `run`, `sweep` and
`prompts` share, the config an invocation asks for, and checkpoint conversion. A module of its
own so that the subcommands' modules use them without importing the `ofjax` command (which
imports them)."""
from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import time

from experiments.eval import configs
from experiments.errors import UsageError
from sims import splits


def read_npz(path: str) -> dict:
    """Every array of an .npz file ({name: array}); ValueError (one line) when it cannot be
    read as one."""
    import zipfile

    import numpy as np

    try:
        f = np.load(path)
        if not isinstance(f, np.lib.npyio.NpzFile):
            raise ValueError("not an .npz archive")
        with f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"cannot read {path}: {e}") from None


def convert_checkpoint(args, converter, make_config) -> None:
    """`ofjax ... convert CKPT OUT_DIR`: ``converter`` is a module with load_checkpoint,
    torch_to_flax and save_params; ``make_config()`` builds the network's config."""
    try:
        cfg = make_config()
        state_dict = converter.load_checkpoint(args.checkpoint)
        converter.save_params(converter.torch_to_flax(state_dict, cfg), cfg, args.out_dir)
    except (ImportError, OSError, ValueError) as e:
        raise UsageError(str(e)) from None
    print(args.out_dir)


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"bad resolution {text!r}: expected WxH, e.g. 160x120") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise UsageError(f"bad resolution {text!r}: width and height must be in [16, 4096]")
    return w, h


def parse_pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"bad pose {text!r}: expected X,Y,YAW (m, m, rad)") from None
    return x, y, yaw


def _episode_count(text: str):
    """A positive count, or "benchmark" (resolved against --split by ``episode_count``)."""
    return text if text == "benchmark" else _positive(text)


def episode_count(value, split: str) -> int:
    """--episodes as a number: "benchmark" is the split's validation size."""
    return splits.load_split(split).default_episodes if value == "benchmark" else value


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _split_name(text: str) -> str:
    """--split: a split as ``splits.canonical_name`` names it (a bare "ovon-like" is its
    default subset)."""
    try:
        return splits.canonical_name(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_split_flag(p: argparse.ArgumentParser, help: str = "") -> None:
    """--split (default hm3d-like), listing the splits and what a bare subset file name means."""
    names = splits.available()
    bare = [f"{stem} = {splits.canonical_name(stem)}"
            for stem in dict.fromkeys(n.partition(":")[0] for n in names if ":" in n)]
    p.add_argument("--split", default="hm3d-like", type=_split_name, metavar="SPLIT",
                   help=f"{help}benchmark-like split (sims/splits/*.json): {', '.join(names)}"
                        + (f"; a bare name is its default subset ({', '.join(bare)})"
                           if bare else ""))


def add_run_flags(p: argparse.ArgumentParser) -> None:
    """The flags of `ofjax run` that `sweep` and `prompts` take too (RUN_FLAGS_SHARED): there
    they override the config file's run.* fields, as they do beside `run --config`."""
    p.add_argument("--episodes", type=_episode_count, default=16,
                   help="a count, or 'benchmark': the split's validation size (hm3d-like "
                        "2,000, mp3d-like 2,195)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", default="160x120", help="WxH of the RGB-D sensor")
    p.add_argument("--max-steps", type=_positive, default=500)


def new_run_dir(root: str = "runs", kind: str = "run") -> str:
    """A run folder that does not exist yet, named by the local time: a repeated ``ofjax run``
    never meets the previous run's folder."""
    base = os.path.join(root, time.strftime(f"{kind}-%Y%m%d-%H%M%S"))
    out, k = base, 1
    while os.path.exists(out):
        k += 1
        out = f"{base}-{k}"
    return out


def given_flags(parser: argparse.ArgumentParser, argv: list[str]) -> set[str]:
    """The dests of the options ``argv`` (a subcommand's own arguments) names explicitly: a
    flag equal to its default still overrides a config file's value."""
    probe = copy.deepcopy(parser)
    for action in probe._actions:
        action.default = argparse.SUPPRESS
    return set(vars(probe.parse_args(argv)))


def _flag_fields(args, dest: str) -> dict:
    """The RunConfig fields the `run` flag ``dest`` sets: its own name, or where the names
    differ or one flag sets several, those."""
    value = getattr(args, dest)
    if dest == "resolution":
        width, height = parse_resolution(value)
        return dict(width=width, height=height)
    if dest == "no_progress":
        return dict(progress=not value)
    if dest == "categories":
        return dict(categories=tuple(c for c in value.split(",") if c))
    return {dest: value}


RUN_FLAGS_SHARED = ("episodes", "seed", "resolution", "max_steps")  # add_run_flags'
RUN_FLAGS = RUN_FLAGS_SHARED + (
    "vlm", "method", "split", "goal_context", "context_twins", "batch", "plots", "no_progress", "categories",
    "scene", "scenes_dir", "semantics", "episodes_file", "vlm_url", "vlm_model", "vlm_mode", "prompt_set",
    "vlm_concurrency", "vlm_cache", "vlm_timeout", "vlm_history", "vlm_service", "controller",
    "weights", "pointnav_sample", "frontiers", "frontier_weights", "vlm_extra_body",
    "vlm_max_failure_share", "vlm_cache_gb", "agent")


def experiment(args, flags: tuple[str, ...], given: set[str]) -> configs.Experiment:
    """The config of a `run`, `sweep` or `prompts` invocation: the config file's
    (``args.config``, if any), then the ``flags`` (all of them without a config file, those in
    ``given``, see ``given_flags``, with one), then --set; "benchmark" episodes resolved
    against the split."""
    exp = configs.load(args.config) if args.config else configs.Experiment({}, {})
    run = dict(exp.run)
    for dest in flags:
        if dest in given or not args.config:
            run.update(_flag_fields(args, dest))
    exp = dataclasses.replace(exp, run=run).with_overrides(
        dict(configs.parse_override(o) for o in args.set))
    if "episodes" in exp.run:
        exp = dataclasses.replace(exp, run=dict(exp.run, episodes=episode_count(
            exp.run["episodes"], exp.run.get("split", "hm3d-like"))))
    return exp


def run_config_kwargs(args, given: set[str]) -> dict:
    """RunConfig keyword arguments of an `ofjax run` invocation (``experiment``)."""
    return experiment(args, RUN_FLAGS, given).run_kwargs()
