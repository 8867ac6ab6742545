"""Episode videos of a finished run: the agent's RGB view with its set-of-marks beside the
top-down map, re-simulated from the run folder (``ofjax report DIR --out R --videos 0,3``).

A run is a deterministic function of its config (episodes, seed, manager thresholds), so one
episode can be played again from config.json alone: ``prepare`` rebuilds the same inputs, the
row's slice of them is stepped on the host one step at a time (``loop.step``, jitted for ONE
episode) and every step's frame, frontier proposals and manager state are kept for drawing.
The replay is checked against the row of results.jsonl (``matches_results``). Where the single
episode does not reproduce the row (XLA may compile a vmapped batch to other float rounding
than one episode), a device batch of the run's size holding it is stepped vmapped, as the run
stepped one, and the row is taken from it.

The videos are H.264 MP4s that browsers play (``write_video``), encoded by PyAV (the
``video`` extra); opencv-python's wheels carry no H.264 encoder.

External-VLM runs (answers from a server through ``ofjax.serving``) cannot be replayed without
asking the server again: they are refused (ValueError).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from experiments.eval import loop, runner

from experiments.studies import plots
from experiments.eval.batches import Batches
from experiments.eval.report import slug
from ofjax import som
from sims import navgrid
from sims.world import World

VIEW_HEIGHT = 360  # px: the RGB panel is upscaled (nearest) to about this height
CAPTION_HEIGHT = 28  # px: the caption band under the panels
FPS = 6
_PATH_TOL = 1e-4  # m: path_length agreement with results.jsonl


# --- the run's config -----------------------------------------------------------------------

def _tuples(v):
    """JSON lists back to tuples, at any depth (RunConfig's tuple fields, the grid's pairs)."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def run_config(config: dict) -> runner.RunConfig:
    """The RunConfig stored in a run folder's config.json (its "run" object). Fields this code
    does not know are left out; lists become tuples (``vlm``, ``grid`` ((field, value), ...)
    points, ...). ValueError (one line) for a config RunConfig refuses."""
    run = config.get("run") if isinstance(config, dict) else None
    if not isinstance(run, dict):
        raise ValueError("config.json has no \"run\" object")
    names = {f.name for f in dataclasses.fields(runner.RunConfig)}
    return runner.RunConfig(**{k: _tuples(v) for k, v in run.items() if k in names})


def _load(run_dir: str, row: int):
    """(RunConfig, results row dict) of row ``row`` of the run in ``run_dir``; ValueError."""
    cfg_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(cfg_path):
        raise ValueError(f"{run_dir} holds no config.json (not a run folder)")
    try:
        with open(cfg_path) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {cfg_path}: {e}") from None
    try:
        cfg = run_config(config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{cfg_path}: {e}") from None
    if cfg.external:
        raise ValueError(f"{run_dir}: an external-VLM run (--vlm {cfg.vlm[0]}"
                         f"{', --vlm-service' if cfg.vlm_service else ''}): its answers came "
                         f"through ofjax.serving, so its episodes cannot be replayed")
    res_path = os.path.join(run_dir, "results.jsonl")
    try:
        with open(res_path) as f:
            lines = [ln for ln in f.read().split("\n")[:-1] if ln.strip()]  # no torn last line
        rows = [json.loads(ln) for ln in lines]
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {res_path}: {e}") from None
    if not 0 <= row < len(rows):
        raise ValueError(f"{run_dir}: no row {row}; results.jsonl holds rows 0..{len(rows) - 1}")
    return cfg, rows[row]


# --- replay ---------------------------------------------------------------------------------

def _take(tree, i):
    """Row ``i`` of every leaf (a batch of one episode's inputs -> one episode's)."""
    return jax.tree.map(lambda v: np.asarray(v)[i], tree)


def _truth_rows(truth, idx):
    """Rows ``idx`` (an int or an index array) of an EpisodeTruth; the shared mesh kept."""
    return jax.tree.map(lambda v: np.asarray(v)[idx], truth.replace(mesh=None)).replace(
        mesh=truth.mesh)


def _record(s: loop.EpisodeState, obs: loop.Observation) -> dict:
    """What a frame draws of one episode's step: the view (H, W, 3) uint8 RGB, the proposals'
    pixels (K, 2) and validity (K,), keyframe, pose (3,) (m, m, rad)."""
    fr = obs.frontiers
    return dict(rgb=np.asarray(obs.frame.rgb), pix=np.asarray(fr.pix),
                valid=np.asarray(fr.valid), keyframe=bool(obs.keyframe),
                pose=np.asarray(s.pose))


def _manager(s: loop.EpisodeState) -> dict:
    """The manager's map content after a step: frontiers (F', 3), cleared (C', 3) m, target
    (3,) m or None."""
    m = jax.tree.map(np.asarray, s.agent.manager)
    return dict(frontiers=m.pos[m.valid], cleared=m.cleared_pos[m.cleared_valid],
                target=m.target if bool(m.has_target) else None)


def _action(before: loop.EpisodeState, after: loop.EpisodeState) -> str:
    """The action a step took, read off the state change (``loop.act`` does not return it)."""
    if bool(after.metrics.called_stop) and not bool(before.metrics.called_stop):
        return "STOP"
    if int(after.collisions) > int(before.collisions):
        return "forward (blocked)"
    dyaw = float(np.angle(np.exp(1j * (float(after.pose[2]) - float(before.pose[2])))))
    if abs(dyaw) > 1e-3:
        return "turn left" if dyaw > 0 else "turn right"
    moved = float(np.linalg.norm(np.asarray(after.pose[:2]) - np.asarray(before.pose[:2])))
    return "forward" if moved > 1e-4 else "none"


def _inputs(cfg: runner.RunConfig, row: int):
    inp = runner.prepare(cfg)
    lcfg = cfg.loop_config(inp.truth.goal_field.shape[-2:])
    return inp, lcfg, runner.network_weights(cfg)


@functools.lru_cache(maxsize=4)
def _single_fns(lcfg: loop.LoopConfig):
    """Jitted one-episode (reset, step, observe) of ``lcfg``: one compile per process for all
    the videos of runs with these settings. observe is for drawing only; step observes too."""
    return (jax.jit(lambda t, p, k: loop.reset(t, p, k, lcfg)),
            jax.jit(lambda m, t, st, pa: loop.step(m, t, st, pa, lcfg)),
            jax.jit(lambda t, st, pa: loop.observe(t, st, pa, lcfg)))


def replay_single(cfg: runner.RunConfig, row: int, steps: int):
    """Episode ``row`` of ``cfg`` alone: ``steps`` jitted single-episode ``loop.step`` calls.

    Returns (records: steps + 1 dicts (``_record`` of each step's observation, plus
    "manager" and "action" after it; the last is the final view, action "end"), final metrics
    dict (``loop.finalize``), goal mask (O,), view mask (Hg, Wg), grid origin (2,), house)."""
    inp, lcfg, nets = _inputs(cfg, row)
    tr = _truth_rows(inp.truth, row)
    model = World.for_houses(tr.house).batched_model(tr.house)[0]  # one house: unbatched
    params = loop.LoopParams(_take(inp.manager, row), *nets)
    reset_fn, step_fn, obs_fn = _single_fns(lcfg)
    s = reset_fn(tr, jnp.asarray(inp.start[row]), jnp.asarray(inp.keys[row]))
    recs = []
    for _ in range(steps):
        rec = _record(s, obs_fn(tr, s, params))
        new = step_fn(model, tr, s, params)
        recs.append(dict(rec, manager=_manager(new), action=_action(s, new)))
        s = new
    recs.append(dict(_record(s, obs_fn(tr, s, params)), manager=_manager(s), action="end"))
    fin = jax.tree.map(np.asarray, loop.finalize(s, lcfg))
    return recs, fin, tr


def replay_batch(cfg: runner.RunConfig, row: int, steps: int):
    """Episode ``row`` stepped inside a device batch of the run's size, vmapped as
    ``runner.run_batches`` runs one (rows lo:lo + bsz, the last batch padded; an episode's row
    does not depend on its neighbours, so a streamed run's row comes out too), one jitted
    vmapped ``loop.step`` per step (the run scanned chunks of them); the row is taken from it.
    Returns what ``replay_single`` does."""
    inp, lcfg, nets = _inputs(cfg, row)
    n = inp.start.shape[0]
    bsz = runner.batch_size(cfg, n)
    lo = row // bsz * bsz
    j = row - lo
    batches = Batches(inp.truth, inp.start, inp.keys, inp.manager, lcfg, bsz, nets)
    _, model, tr, s, params = batches.inputs(lo)
    axes = batches.axes
    step_fn = jax.jit(jax.vmap(lambda m, t, st, pa: loop.step(m, t, st, pa, lcfg),
                               in_axes=(axes, loop.TRUTH_AXES, 0, loop.params_axes(0))))
    obs_fn = jax.jit(jax.vmap(lambda t, st, pa: loop.observe(t, st, pa, lcfg),
                              in_axes=(loop.TRUTH_AXES, 0, loop.params_axes(0))))
    recs = []
    for _ in range(steps):
        rec = _record(_take(s, j), _take(obs_fn(tr, s, params), j))
        new = step_fn(model, tr, s, params)
        recs.append(dict(rec, manager=_manager(_take(new, j)),
                         action=_action(_take(s, j), _take(new, j))))
        s = new
    recs.append(dict(_record(_take(s, j), _take(obs_fn(tr, s, params), j)),
                     manager=_manager(_take(s, j)), action="end"))
    fin = jax.tree.map(np.asarray, loop.finalize(_take(s, j), lcfg))
    return recs, fin, _truth_rows(inp.truth, row)


def _matches(fin: dict, result: dict) -> bool:
    """Whether a replay's final metrics are results.jsonl's row: num_steps, success, and
    path_length to ``_PATH_TOL`` m."""
    return (int(fin["num_steps"]) == int(result["num_steps"])
            and int(fin["success"] > 0.5) == int(result["success"])
            and abs(float(fin["path_length"]) - float(result["path_length"])) <= _PATH_TOL)


# --- drawing --------------------------------------------------------------------------------

def view_panel(rgb, pix, valid, keyframe: bool, height: int = VIEW_HEIGHT) -> np.ndarray:
    """The agent's view for a frame: ``rgb`` (H, W, 3) uint8 RGB upscaled by a whole factor
    (nearest, about ``height`` px high) with the set-of-marks letters of the valid proposals
    (``pix`` (K, 2) [u, v] px of the H x W frame, ``valid`` (K,)) on keyframes, drawn by
    ``ofjax.som.draw_marks`` as the VLM sees them. Returns (f H, f W, 3) uint8 BGR."""
    rgb = np.asarray(rgb, np.uint8)
    f = max(1, int(round(height / rgb.shape[0])))
    big = np.ascontiguousarray(np.repeat(np.repeat(rgb, f, 0), f, 1))
    if keyframe and np.asarray(valid).any():
        # marks at the centre of the proposal's pixel in the upscaled image
        big, _ = som.draw_marks(big, (np.asarray(pix, np.float64) + 0.5) * f, valid)
    return cv2.cvtColor(big, cv2.COLOR_RGB2BGR)


def compose_frame(view: np.ndarray, top: np.ndarray, caption: str) -> np.ndarray:
    """The view (BGR) left, the top-down map (BGR) right, on white, the caption under both.
    Width and height are made even (H.264 in yuv420p needs them so). Returns (h, w, 3) uint8."""
    h = max(view.shape[0], top.shape[0])
    w = view.shape[1] + 8 + top.shape[1]
    h, w = h + CAPTION_HEIGHT + (h + CAPTION_HEIGHT) % 2, w + w % 2
    out = np.full((h, w, 3), 255, np.uint8)
    out[: view.shape[0], : view.shape[1]] = view
    out[: top.shape[0], view.shape[1] + 8: view.shape[1] + 8 + top.shape[1]] = top
    cv2.putText(out, caption, (8, h - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    return out


def draw_frames(recs: list[dict], tr, result: dict) -> list[np.ndarray]:
    """One BGR frame per record: the view with its marks, the map of the poses so far."""
    house = jax.tree.map(np.asarray, tr.house)
    goal_mask, view_mask = np.asarray(tr.goal_mask), np.asarray(tr.goal_field) == 0.0
    origin = np.asarray(tr.grid_origin)
    poses = np.stack([r["pose"] for r in recs])
    title = (f"episode {result.get('episode_id', '?')}  {result.get('scene_id', '')}  "
             f"vlm: {result.get('vlm', '?')}")
    frames, views = [], None
    for t, r in enumerate(recs):
        views = view_panel(r["rgb"], r["pix"], r["valid"], r["keyframe"])
        m = r["manager"]
        top = plots.draw_episode(house, poses[: t + 1], goal_mask, view_mask, origin,
                                 navgrid.NavGridConfig.resolution, frontiers=m["frontiers"],
                                 cleared=m["cleared"], target=m["target"], title=title).img
        key = f"keyframe ({int(np.count_nonzero(r['valid']))} marks)" if r["keyframe"] else ""
        caption = "   ".join(x for x in (f"step {t}/{len(recs) - 1}",
                                         f"goal: {result.get('goal_text', '?')}",
                                         f"action: {r['action']}", key) if x)
        frames.append(compose_frame(views, top, caption))
    return frames


def video_encoder():
    """PyAV, the H.264 encoder (the ``video`` extra: its wheels bundle FFmpeg with libx264,
    which opencv-python's do not). ValueError (one line) naming the extra where it is missing."""
    try:
        import av
    except ImportError:
        raise ValueError("episode videos need PyAV for H.264: pip install 'ofjax[video]' "
                         "(or pip install av)") from None
    return av


def write_video(frames: list[np.ndarray], out_path: str, fps: int = FPS) -> None:
    """Writes BGR ``frames`` ((H, W, 3) uint8, all one size, H and W even) as an MP4 that
    browsers play: H.264 (libx264) in yuv420p at ``fps`` frames/s, the index (moov) before the
    frames ("faststart": playback starts before the download ends). ValueError (one line)
    without PyAV or for an odd frame size (4:2:0 chroma halves both)."""
    av = video_encoder()
    h, w = frames[0].shape[:2]
    if h % 2 or w % 2:
        raise ValueError(f"H.264 in yuv420p needs an even frame size, got {w}x{h}")
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    with av.open(out_path, "w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = out.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for f in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f),
                                                             format="bgr24")))
        out.mux(stream.encode())  # the frames the encoder still holds


def episode_video(run_dir: str, row: int, out_path: str, fps: int = FPS) -> dict:
    """Re-simulates row ``row`` of results.jsonl in ``run_dir`` and writes its video.

    Each frame (one per step, plus the final view): the RGB view upscaled with the keyframe's
    set-of-marks, the top-down map of the poses so far with the manager's frontiers, cleared
    set and target after that step, and a caption (step, goal, action, keyframe).

    Returns {"path", "frames", "size": (width, height) px, "steps", "matches_results",
    "replay": "single" | "batch"}: ``matches_results`` says the replay ends
    with the row's num_steps, success and path_length (to 1e-4 m); "batch" where the single
    episode did not and the row's vmapped device batch was replayed instead. ValueError (one
    line) for a folder without config.json, a row not in results.jsonl, an external-VLM run
    or without PyAV (``write_video``).
    """
    video_encoder()  # before the (slow) replay
    cfg, result = _load(run_dir, int(row))
    steps = int(result["num_steps"])
    recs, fin, tr = replay_single(cfg, int(row), steps)
    replay = "single"
    if not _matches(fin, result):
        recs, fin, tr = replay_batch(cfg, int(row), steps)
        replay = "batch"
    frames = draw_frames(recs, tr, result)
    write_video(frames, out_path, fps)
    h, w = frames[0].shape[:2]
    return dict(path=out_path, frames=len(frames), size=(w, h), steps=steps,
                matches_results=_matches(fin, result), replay=replay)


# --- the report's videos --------------------------------------------------------------------

def parse_rows(text: str) -> list[int]:
    """ "0,3" -> [0, 3]; ValueError (one line) for anything but non-negative integers."""
    try:
        rows = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        rows = None
    if not rows or any(r < 0 for r in rows):
        raise ValueError(f"bad --videos {text!r}: expected row indices, e.g. 0,3")
    return list(dict.fromkeys(rows))


def check_rows(runs: list[dict], rows: list[int]) -> None:
    """ValueError (one line) unless every run holds every row of ``rows`` and PyAV is there."""
    video_encoder()
    for run in runs:
        bad = [r for r in rows if r >= len(run["rows"])]
        if bad:
            raise ValueError(f"{run['path']}: no row {bad[0]}; results.jsonl holds rows "
                             f"0..{len(run['rows']) - 1}")


def report_videos(runs: list[dict], out_dir: str, rows: list[int]) -> list[str]:
    """Writes ``out_dir``/video_<run>_episode_XXXX.mp4 for rows ``rows`` of every run
    (``paper_report.load_runs``' dicts); returns report.md's lines linking them. ValueError
    (one line) as ``episode_video``."""
    check_rows(runs, rows)  # every row before the first (slow) replay
    md = ["## 7. Episode videos", "",
          "Re-simulated from each run's config.json: the agent's view with the set-of-marks "
          "letters of keyframes (left) beside the top-down map so far (right).", ""]
    for run in runs:
        for r in rows:
            name = f"video_{slug(run['label'])}_episode_{r:04d}.mp4"
            v = episode_video(run["path"], r, os.path.join(out_dir, name))
            res = run["rows"][r]
            check = "matches results.jsonl" if v["matches_results"] else \
                "DOES NOT match results.jsonl"
            md += [f"- [{run['label']} row {r}]({name}): goal {res.get('goal_text', '?')}, "
                   f"success {res['success']}, {v['steps']} steps, {v['frames']} frames "
                   f"({check})"]
    return md + [""]
