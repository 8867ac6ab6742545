"""Network weights in and out: torch checkpoints read safely, params trees kept with orbax.

Shared by the ports of torch networks on both sides of the import graph (``policies`` and
``ofjax`` may not import each other, docs/DESIGN.md), so it imports neither.

* ``read_torch_file(path)``: whatever a .pth holds, unpickled without running code.
* ``tensors_to_numpy(state_dict, path)``: {name: tensor} -> {name: float32 np.ndarray}.
* ``check_state_dict(state_dict, expected, what)``: every key and shape against a layout.
* ``save_params(tree, cfg, out_dir)`` / ``load_params(out_dir, config_type, abstract, what)``:
  a params tree (orbax, ``out_dir``/params) and the static config dataclass that shapes it
  (``out_dir``/config.json); loading needs no torch.

torch is imported only when a .pth is read (``pip install 'ofjax[convert]'``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import pickle
from typing import Any, Callable

import jax
import numpy as np
import orbax.checkpoint as ocp


class _Inert:
    """Stands in for every non-tensor object of a checkpoint (a training config, say)."""

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass


def _torch():
    try:
        import torch
    except ImportError:
        raise ImportError("reading a .pth checkpoint needs torch: "
                          "pip install 'ofjax[convert]'") from None
    return torch


def read_torch_file(path: str) -> Any:
    """The object stored in a torch file (a state dict, or a dict holding one and more).

    Loaded with torch's weights_only unpickler, so the file cannot run code. Checkpoints often
    hold objects that unpickler refuses (an omegaconf config, a custom class): every class or
    function the file names outside torch's allow-list is replaced by an inert placeholder, so
    nothing in it is imported or called and its contents are not read. Globals from modules
    torch blocks outright (os, sys, subprocess, ...) still fail.

    Raises ImportError without torch, ValueError when the file is not a readable checkpoint.
    """
    torch = _torch()
    try:
        names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        with torch.serialization.safe_globals([(_Inert, n) for n in names]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines() or [type(e).__name__]
        raise ValueError(f"cannot read {path} as a torch checkpoint: {first[-1]}") from None


def tensors_to_numpy(state_dict: dict, path: str) -> dict[str, np.ndarray]:
    """{name: tensor} -> {name: float32 array}, keys exactly as stored (no prefix stripped).

    ``path`` only names the file in the ValueError raised for a non-tensor entry.
    """
    torch = _torch()
    out = {}
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{path}: state_dict entry {key!r} is not a tensor")
        out[key] = value.detach().to(torch.float32).numpy()
    return out


def check_state_dict(state_dict: dict, expected: dict[str, tuple[int, ...]], what: str,
                     optional: str | None = None) -> None:
    """ValueError naming every unknown key, missing key and wrong shape at once (one line).

    Args:
      expected: key -> torch shape.  what: the network, for the message.
      optional: a last key part (e.g. "num_batches_tracked") whose keys may be missing.
    """
    unknown = sorted(set(state_dict) - set(expected))
    missing = sorted(k for k in set(expected) - set(state_dict)
                     if optional is None or not k.endswith("." + optional))
    wrong = [f"{k} {tuple(np.shape(state_dict[k]))} (expected {expected[k]})"
             for k in expected if k in state_dict and np.shape(state_dict[k]) != expected[k]]
    problems = [f"{label}: {', '.join(items)}" for label, items in
                (("unknown keys", unknown), ("missing keys", missing), ("wrong shapes", wrong))
                if items]
    if problems:
        raise ValueError(f"state dict does not fit {what}: " + "; ".join(problems))


def save_params(tree, cfg, out_dir: str, dtype=None) -> None:
    """Writes ``out_dir``/params (orbax) and ``out_dir``/config.json (the dataclass ``cfg``);
    out_dir/params must not exist yet.

    ``dtype`` (e.g. np.float16) stores the floating leaves in that type: half the bytes for
    weights shipped in the repository; ``load_params`` casts them back to the network's dtype.
    """
    out_dir = os.path.abspath(out_dir)
    target = os.path.join(out_dir, "params")
    if os.path.exists(target):
        raise ValueError(f"{out_dir} already holds a checkpoint")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(dataclasses.asdict(cfg), f, indent=1)
    ckptr = ocp.StandardCheckpointer()
    def stored(x):
        x = np.asarray(x)
        return x.astype(dtype) if dtype is not None and np.issubdtype(x.dtype, np.floating) else x

    ckptr.save(target, jax.tree.map(stored, tree))
    ckptr.wait_until_finished()


def _frozen(value):
    """JSON lists back to tuples, so a config with tuple fields stays hashable (jit-static)."""
    return tuple(_frozen(v) for v in value) if isinstance(value, list) else value


def load_params(out_dir: str, config_type: type, abstract: Callable, what: str):
    """(tree, cfg) from a ``save_params`` directory.

    Args:
      config_type: the config dataclass; config.json's fields are its constructor's arguments.
      abstract: cfg -> the tree's ShapeDtypeStruct leaves; the stored tree must match them.
      what: the network's name, for the error when the folder holds no config.json.
    """
    out_dir = os.path.abspath(out_dir)
    config_path = os.path.join(out_dir, "config.json")
    if not os.path.isfile(config_path):
        raise ValueError(f"{out_dir} holds no {what} weights (no config.json)")
    try:
        with open(config_path) as f:
            cfg = config_type(**{k: _frozen(v) for k, v in json.load(f).items()})
    except (AttributeError, TypeError, ValueError) as e:  # not a dict, wrong fields, bad JSON
        raise ValueError(f"bad {config_path}: {e}") from None
    tree = ocp.StandardCheckpointer().restore(os.path.join(out_dir, "params"), abstract(cfg))
    return tree, cfg
