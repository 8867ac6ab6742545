"""Replays a recorded RGB-D + pose sequence through the ``Navigator`` and writes its decisions.

Recording (.npz): ``rgb`` (T, H, W, 3) uint8, ``depth`` (T, H, W) z-depth m, ``T_wc`` (T, 4, 4)
camera-to-world, ``K`` (3, 3) intrinsics, ``goal`` () str goal text; optional ``labels``
(T, H, W) int target masks. The recorded robot moved on its own, so the decisions are what the
navigator would have commanded at each frame, not what moved it. Output: one JSON object per
frame (.jsonl) or the decisions as arrays (.npz).

  python -m robot.replay REC.npz --out decisions.jsonl --vlm-url http://host:8000/v1 \
      --vlm-model MODEL [--vlm-cache DIR] [--no-wait]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ofjax.serving.cache import AnswerCache
from ofjax.serving.openai_backend import OpenAIBackend, OpenAIConfig
from ofjax.serving.queue import VLMQueue
from robot.navigator import Decision, Navigator, NavigatorConfig

FIELDS = ("rgb", "depth", "T_wc", "K", "goal")


def load_recording(path) -> dict:
    """The recording's arrays (see the module docstring); ValueError if a field is missing or
    the frame counts disagree (per-frame shapes are checked by the navigator)."""
    with np.load(path, allow_pickle=False) as f:
        rec = {k: f[k] for k in f.files}
    missing = [k for k in FIELDS if k not in rec]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)} (a recording has "
                         f"{', '.join(FIELDS)})")
    counts = {k: len(rec[k]) for k in ("rgb", "depth", "T_wc", "labels") if k in rec}
    if len(set(counts.values())) != 1:
        raise ValueError(f"{path}: frame counts differ: {counts}")
    rec["goal"] = str(rec["goal"])
    return rec


def replay(nav: Navigator, rec: dict) -> list[Decision]:
    """The navigator's decision at every frame of ``rec`` (``load_recording``), in order; the
    search starts afresh at the first frame."""
    nav.reset(rec["goal"], rec["T_wc"][0])
    labels = rec.get("labels")
    return [nav.step(rec["rgb"][t], rec["depth"][t], rec["T_wc"][t], rec["K"], rec["goal"],
                     None if labels is None else labels[t]) for t in range(len(rec["rgb"]))]


def write_decisions(decisions: list[Decision], out) -> None:
    """Writes ``decisions`` to ``out``: .jsonl (one object per frame) or .npz (one array per
    field, frames first)."""
    out = Path(out)
    rows = [d.as_dict() for d in decisions]
    if out.suffix == ".jsonl":
        out.write_text("".join(json.dumps(r) + "\n" for r in rows))
    elif out.suffix == ".npz":
        np.savez(out, **{k: np.array([r[k] for r in rows]) for k in rows[0]})
    else:
        raise ValueError(f"{out}: decisions are written as .jsonl or .npz")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robot.replay", description=__doc__.split("\n")[0])
    ap.add_argument("recording", help=".npz recording (rgb, depth, T_wc, K, goal)")
    ap.add_argument("--out", required=True, help="decisions file, .jsonl or .npz")
    ap.add_argument("--vlm-url", required=True, help="OpenAI-compatible server root (…/v1)")
    ap.add_argument("--vlm-model", required=True)
    ap.add_argument("--vlm-cache", default="", help="answer cache folder ('' for none)")
    ap.add_argument("--no-wait", action="store_true",
                    help="go on under the current frontiers while a keyframe's answer is out")
    args = ap.parse_args(argv)
    rec = load_recording(args.recording)
    backend = OpenAIBackend(OpenAIConfig(base_url=args.vlm_url, model=args.vlm_model))
    cache = AnswerCache(args.vlm_cache) if args.vlm_cache else None
    cfg = NavigatorConfig(wait_for_answers=not args.no_wait)
    with VLMQueue(backend, cache=cache) as queue:
        decisions = replay(Navigator(queue, cfg), rec)
    write_decisions(decisions, args.out)
    stops = sum(d.action == 0 for d in decisions)
    print(f"{len(decisions)} frames -> {args.out} ({stops} STOP)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
