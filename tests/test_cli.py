"""The `ofjax` console entry end to end, always through the installed console script.

* `ofjax run`: the compiled episode loop runs exactly twice in this file (two identical tiny
  runs into two folders, module-scoped fixture): exit status, results.jsonl rows (exact types,
  ranges, habitat metric formulas), summary.json against the rows, config.json, the trajectory
  picture and its SVG, the progress bar and the closing table with its CSVs, and byte-identical
  results.jsonl for the same seed and config.
* Bad input (unknown category, bad resolution, bad --vlm, unknown flag, negative --episodes, a
  pose without yaw): non-zero exit, one `error:` line naming the bad value, no traceback, no
  output folder (they fail before any compilation).
* `ofjax world export` / `ofjax world render`: files, dtypes, shapes and keys; scene.xml loads in
  plain MuJoCo; the rendered depth agrees with `mujoco.mj_ray` on the exported scene.xml (same
  house for the same seed), and rendered instance ids are world.json's objects, hit inside their
  boxes.
"""
from __future__ import annotations

import collections
import csv
import dataclasses
import gzip
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

RUN_FLAGS = ["run", "--episodes", "2", "--max-steps", "24", "--resolution", "48x36",
             "--plots", "1", "--seed", "0"]
RUN_EPISODES, RUN_MAX_STEPS, RUN_W, RUN_H = 2, 24, 48, 36
FAILURE_MODES = {"success", "max_steps", "false_positive", "stuck", "no_frontiers"}
ROW_TYPES = {"episode_id": str, "scene_id": str, "object_category": str, "success": int,
             "spl": float, "soft_spl": float, "distance_to_goal": float,
             "geodesic_distance": float, "path_length": float, "num_steps": int,
             "failure_mode": str, "vlm_queries": int, "planner_sweeps": int}
SUMMARY_KEYS = {"success_rate", "spl", "soft_spl", "distance_to_goal", "per_category",
                "failure_modes", "episodes", "wall_seconds", "agent_steps_per_second", "device"}
FORWARD_STEP = 0.25  # m, MOVE_FORWARD (docs/DESIGN.md)
WORLD_SEED = 3
RENDER_W, RENDER_H, HFOV_DEG, CAMERA_Z, MAX_DEPTH = 64, 48, 79.0, 0.88, 5.0
ERROR_LINE = re.compile(r"^ofjax(?: [\w-]+)*: error: \S")

RUN_TIMEOUT_S = 1800  # one tiny run compiles in ~50 s on a 2-core CI machine; generous
WORLD_TIMEOUT_S = 900
ERROR_TIMEOUT_S = 300


def _console_script() -> list[str]:
    exe = Path(sys.executable).with_name("ofjax")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("ofjax")
    if found is None:
        pytest.fail("the `ofjax` console script is not installed (pip install -e .)")
    return [found]


# Several processes may run at once: never let one of them take the whole accelerator.
ENV = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")


@dataclasses.dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


class Job:
    """One `ofjax ...` process in the background; stdout / stderr go to files (no pipe limits)."""

    def __init__(self, args: list[str], log_dir: Path, name: str):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.args = args
        self.out_path, self.err_path = log_dir / f"{name}.stdout", log_dir / f"{name}.stderr"
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(_console_script() + args, stdout=out, stderr=err,
                                         stdin=subprocess.DEVNULL, env=ENV, cwd=log_dir)
        self._result = None

    def wait(self, timeout: float) -> Result:
        if self._result is None:
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
                pytest.fail(f"`ofjax {' '.join(self.args)}` ran over {timeout} s:\n"
                            f"{self.err_path.read_text()[-3000:]}")
            self._result = Result(self.proc.returncode, self.out_path.read_text(),
                                  self.err_path.read_text())
        return self._result

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _check_ok(res: Result, what: str):
    assert res.returncode == 0, f"{what} exited {res.returncode}:\n{res.stderr[-4000:]}"
    assert "Traceback" not in res.stderr, res.stderr[-4000:]


# ---------------------------------------------------------------------------------------------
# the two real runs, one after the other: episode generation peaks at several GB of host memory
# per process, so they are not run side by side


@dataclasses.dataclass
class RunOutput:
    dirs: dict
    results: dict
    rows: list
    summary: dict
    config: dict


@pytest.fixture(scope="module")
def run_out(tmp_path_factory) -> RunOutput:
    base = tmp_path_factory.mktemp("cli_runs")
    dirs = {name: base / f"run_{name}" for name in "ab"}
    # Both at once: each is mostly one-threaded compilation, and CI has two cores.
    jobs = {name: Job(RUN_FLAGS + ["--out", str(d)], base / "logs", f"run_{name}")
            for name, d in dirs.items()}
    try:
        results = {name: job.wait(RUN_TIMEOUT_S) for name, job in jobs.items()}
    finally:
        for job in jobs.values():
            job.kill()
    for name, result in results.items():
        _check_ok(result, f"ofjax {' '.join(RUN_FLAGS)} (run {name})")
    a = dirs["a"]
    rows = [json.loads(line) for line in (a / "results.jsonl").read_text().splitlines()]
    return RunOutput(dirs=dirs, results=results, rows=rows,
                     summary=json.loads((a / "summary.json").read_text()),
                     config=json.loads((a / "config.json").read_text()))


# ---------------------------------------------------------------------------------------------
# bad input: cheap, all launched at once

ERROR_CASES = {
    "unknown_category": (["run", "--categories", "dragon"], "dragon"),
    "resolution_no_height": (["run", "--resolution", "12x"], "12x"),
    "resolution_zero": (["run", "--resolution", "0x0"], "0x0"),
    "unknown_vlm": (["run", "--vlm", "gpt"], "gpt"),
    "unknown_vlm_in_list": (["run", "--vlm", "oracle,gpt"], "gpt"),
    "unknown_split": (["run", "--split", "nope-like"], "nope-like"),
    "category_not_in_split": (["run", "--split", "hm3d-like", "--categories", "towel"], "towel"),
    "unknown_flag": (["run", "--frobnicate", "3"], "--frobnicate"),
    "negative_episodes": (["run", "--episodes", "-3"], "-3"),
    "pose_without_yaw": (["world", "render", "--seed", "0", "--pose", "1,2"], "1,2"),
    "hf_model_not_a_folder": (["run", "--vlm", "hf", "--vlm-model", "/no/such/model"],
                              "/no/such/model"),
    "vlm_server_closed": (["run", "--vlm", "openai", "--vlm-url", "http://127.0.0.1:9/v1",
                           "--vlm-model", "m"], "127.0.0.1:9"),
    "sweep_unknown_grid_field": (["sweep", "hm3d-like", "--grid", "no_such_field=1,2"],
                                 "no_such_field"),
    "scenes_dir_without_episodes": (["run", "--scenes-dir", "/tmp"], "--episodes-file"),
    "scenes_dir_no_episode_file": (["run", "--scenes-dir", "/tmp", "--episodes-file",
                                    "/no/such/val.json.gz"], "/no/such/val.json.gz"),
}


@pytest.fixture(scope="module")
def error_results(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli_errors")
    jobs = {name: (Job(args + ["--out", str(base / name / "out")], base / name, "log"),
                   base / name / "out")
            for name, (args, _) in ERROR_CASES.items()}
    try:
        return {name: (job.wait(ERROR_TIMEOUT_S), out) for name, (job, out) in jobs.items()}
    finally:
        for job, _ in jobs.values():
            job.kill()


@pytest.mark.parametrize("case", sorted(ERROR_CASES))
def test_bad_input_is_one_clear_error(error_results, case):
    res, out = error_results[case]
    bad_value = ERROR_CASES[case][1]
    assert res.returncode != 0, f"{case}: exit 0\n{res.stdout}"
    both = res.stdout + res.stderr
    assert "Traceback" not in both, f"{case}: traceback\n{both}"
    errors = [line for line in res.stderr.splitlines() if ERROR_LINE.match(line)]
    assert len(errors) == 1, f"{case}: want one 'ofjax...: error:' line, stderr:\n{res.stderr}"
    assert bad_value in errors[0], f"{case}: error line does not name {bad_value!r}: {errors[0]}"
    assert not out.exists(), f"{case}: created its output folder before failing"


def test_a_folder_that_cannot_be_written_is_one_line(capsys):
    """An OSError from the user's file system (here: an --out under /proc) is a one-line error
    naming the path, exit status 1, no traceback."""
    from experiments import cli
    assert cli.main(["world", "export", "--seed", "0", "--out", "/proc/no/such/dir"]) == 1
    err = capsys.readouterr().err
    assert ERROR_LINE.match(err) and "/proc/no" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------------
# world export and render


def _room_pose(world: dict, grid) -> tuple[float, float, float]:
    """A camera pose inside a room: the navigable cell nearest the centre of the first room that
    holds an object, facing the largest object of that room."""
    nav, res, origin = grid["navigable"], float(grid["resolution"]), grid["origin"]
    ii, jj = np.nonzero(nav)
    cx, cy = origin[0] + (jj + 0.5) * res, origin[1] + (ii + 0.5) * res
    for room in sorted(world["rooms"], key=lambda r: r["id"]):
        objs = [o for o in world["objects"] if o["room_id"] == room["id"]]
        x0, y0, x1, y1 = room["rect"]
        inside = (cx > x0) & (cx < x1) & (cy > y0) & (cy < y1)
        if not objs or not inside.any():
            continue
        centre = ((x0 + x1) / 2, (y0 + y1) / 2)
        k = np.flatnonzero(inside)[np.argmin(np.hypot(cx[inside] - centre[0],
                                                       cy[inside] - centre[1]))]
        big = max(objs, key=lambda o: (o["aabb_max"][0] - o["aabb_min"][0])
                  * (o["aabb_max"][1] - o["aabb_min"][1]))
        tx = (big["aabb_min"][0] + big["aabb_max"][0]) / 2
        ty = (big["aabb_min"][1] + big["aabb_max"][1]) / 2
        return float(cx[k]), float(cy[k]), float(math.atan2(ty - cy[k], tx - cx[k]))
    pytest.fail("no room with an object and a navigable cell in world.json / navgrid.npz")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli_world")
    out = base / "export"
    export = Job(["world", "export", "--seed", str(WORLD_SEED), "--out", str(out)], base,
                 "export").wait(WORLD_TIMEOUT_S)
    _check_ok(export, "ofjax world export")
    world_json = json.loads((out / "world.json").read_text())
    grid = np.load(out / "navgrid.npz")
    pose = _room_pose(world_json, grid)
    render_dir = base / "render"
    render = Job(["world", "render", "--seed", str(WORLD_SEED), "--pose",
                  ",".join(f"{v:.6f}" for v in pose), "--resolution", f"{RENDER_W}x{RENDER_H}",
                  "--out", str(render_dir)], base, "render").wait(WORLD_TIMEOUT_S)
    _check_ok(render, "ofjax world render")
    return dict(out=out, export=export, world=world_json, grid=grid, pose=pose,
                render_dir=render_dir, render=render)


def test_export_writes_the_documented_files(world):
    out = world["out"]
    for name in ("scene.xml", "world.json", "navgrid.npz"):
        assert (out / name).is_file(), name
        assert name in world["export"].stdout
    assert list(out.glob("*.json.gz")), "no episodes .json.gz"


def test_scene_xml_loads_in_plain_mujoco(world):
    model = mujoco.MjModel.from_xml_string((world["out"] / "scene.xml").read_text())
    assert model.ngeom >= world["world"]["box_count"] > 0
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "agent") >= 0
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data)  # it also simulates


def test_world_json(world):
    w = world["world"]
    assert {"rooms", "objects", "bounds", "box_count"} <= w.keys()
    bx0, by0, bx1, by1 = w["bounds"]
    assert bx0 < bx1 and by0 < by1
    room_ids = {r["id"] for r in w["rooms"]}
    assert len(room_ids) == len(w["rooms"]) > 0
    for r in w["rooms"]:
        x0, y0, x1, y1 = r["rect"]
        assert isinstance(r["type"], str) and x0 < x1 and y0 < y1
        assert bx0 - 1e-6 <= x0 and x1 <= bx1 + 1e-6 and by0 - 1e-6 <= y0 and y1 <= by1 + 1e-6
    ids = [o["instance_id"] for o in w["objects"]]
    assert len(ids) == len(set(ids)) > 0 and all(type(i) is int and i > 0 for i in ids)
    for o in w["objects"]:
        assert isinstance(o["category"], str) and o["room_id"] in room_ids
        assert np.all(np.array(o["aabb_min"]) < np.array(o["aabb_max"]))


def test_navgrid_npz(world):
    grid, w = world["grid"], world["world"]
    assert set(grid.files) == {"navigable", "resolution", "origin"}
    nav = grid["navigable"]
    assert nav.dtype == bool and nav.ndim == 2 and nav.any()
    res = float(grid["resolution"])
    assert grid["resolution"].shape == () and 0.0 < res <= 1.0
    assert grid["origin"].shape == (2,) and np.issubdtype(grid["origin"].dtype, np.floating)
    ii, jj = np.nonzero(nav)  # navigable cell centres lie inside the house
    x = grid["origin"][0] + (jj + 0.5) * res
    y = grid["origin"][1] + (ii + 0.5) * res
    bx0, by0, bx1, by1 = w["bounds"]
    assert x.min() > bx0 and x.max() < bx1 and y.min() > by0 and y.max() < by1


def test_episodes_json_gz(world):
    (path,) = world["out"].glob("*.json.gz")
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    assert data["episodes"], "no episodes"
    grid = world["grid"]
    nav, res, origin = grid["navigable"], float(grid["resolution"]), grid["origin"]
    ids = {o["instance_id"] for o in world["world"]["objects"]}
    for e in data["episodes"]:
        assert isinstance(e["episode_id"], str) and isinstance(e["object_category"], str)
        hx, hy, hz = e["start_position"]  # habitat (x, y, z) = MuJoCo (x, z, -y)
        x, y, z = hx, -hz, hy
        assert z == 0.0 and nav[int((y - origin[1]) / res), int((x - origin[0]) / res)]
        assert len(e["start_rotation"]) == 4 and e["info"]["geodesic_distance"] > 0
    for goals in data["goals_by_category"].values():
        assert {g["object_id"] for g in goals} <= ids


@pytest.fixture(scope="module")
def frame(world):
    d = world["render_dir"]
    assert all((d / n).is_file() for n in ("depth.npy", "rgb.png", "semantic.npy"))
    return np.load(d / "depth.npy"), cv2.imread(str(d / "rgb.png")), np.load(d / "semantic.npy")


def test_render_files(world, frame):
    depth, rgb, sem = frame
    assert depth.dtype == np.float32 and depth.shape == (RENDER_H, RENDER_W)
    assert np.issubdtype(sem.dtype, np.integer) and sem.shape == (RENDER_H, RENDER_W)
    assert rgb is not None and rgb.shape == (RENDER_H, RENDER_W, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 1.0
    assert np.isfinite(depth).all() and depth.min() >= 0.0 and depth.max() <= MAX_DEPTH + 1e-4
    assert (depth > 0).mean() > 0.5, "inside a room most pixels hit a surface within 5 m"
    ids = {o["instance_id"] for o in world["world"]["objects"]}
    present = set(np.unique(sem).tolist())
    assert present <= ids | {0}, f"ids {sorted(present - ids - {0})} are not in world.json"
    assert present - {0}, "facing the room's largest object, some object pixels are expected"
    assert np.all(depth[sem > 0] > 0)


def _mj_ray_depth(scene_xml: str, pose, width: int, height: int):
    """Independent z-depth and hit points of every pixel via plain mujoco.mj_ray on scene.xml:
    camera at (X, Y, 0.88), yaw about +z, OpenCV camera frame, K of docs/DESIGN.md."""
    model = mujoco.MjModel.from_xml_string(scene_xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    agent = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "agent")
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # columns: right, down, fwd
    f = width / (2.0 * math.tan(math.radians(HFOV_DEG) / 2.0))
    eye = np.array([x, y, CAMERA_Z])
    depth = np.zeros((height, width))
    points = np.full((height, width, 3), np.nan)
    geom = np.zeros(1, np.int32)
    for v in range(height):
        for u in range(width):
            ray = np.array([(u + 0.5 - width / 2) / f, (v + 0.5 - height / 2) / f, 1.0])
            n = np.linalg.norm(ray)
            dist = mujoco.mj_ray(model, data, eye, rot @ (ray / n), None, 1, agent, geom)
            if dist >= 0 and dist / n <= MAX_DEPTH:
                depth[v, u] = dist / n
                points[v, u] = eye + dist * (rot @ (ray / n))
    return depth, points


def test_render_agrees_with_mj_ray_on_the_exported_scene(world, frame):
    depth, _, sem = frame
    ref, points = _mj_ray_depth((world["out"] / "scene.xml").read_text(), world["pose"],
                                RENDER_W, RENDER_H)
    close = np.abs(ref - depth) < 0.01
    # edge-grazing rays and the 5 m cut may flip a few pixels; the same house matches everywhere
    assert close.mean() >= 0.99, (f"{(~close).sum()} of {close.size} pixels differ from mj_ray "
                                  f"by >= 1 cm (max {np.abs(ref - depth).max():.3f} m)")
    for v, u in [(RENDER_H // 2, RENDER_W // 2), (RENDER_H - 1, 0), (RENDER_H * 3 // 4,
                                                                      RENDER_W // 3)]:
        assert abs(ref[v, u] - depth[v, u]) < 0.01, (v, u, ref[v, u], depth[v, u])
    boxes = {o["instance_id"]: (np.array(o["aabb_min"]), np.array(o["aabb_max"]))
             for o in world["world"]["objects"]}
    inside = [bool(np.all(points[v, u] >= boxes[k][0] - 0.02)
                   and np.all(points[v, u] <= boxes[k][1] + 0.02))
              for v, u in zip(*np.nonzero((sem > 0) & close)) for k in [int(sem[v, u])]]
    assert inside and np.mean(inside) >= 0.99, "object pixels must hit inside that object's box"


# ---------------------------------------------------------------------------------------------
# `ofjax run`


def test_run_writes_the_run_folder(run_out):
    for d in run_out.dirs.values():
        for name in ("results.jsonl", "summary.json", "config.json"):
            assert (d / name).is_file(), name
        assert (d / "trajectories").is_dir()


def test_results_rows(run_out):
    rows = run_out.rows
    assert len(rows) == RUN_EPISODES
    assert len({r["episode_id"] for r in rows}) == len(rows)
    for r in rows:
        for key, typ in ROW_TYPES.items():
            assert key in r, f"missing {key}: {r}"
            assert type(r[key]) is typ, f"{key}={r[key]!r} is {type(r[key]).__name__}, not {typ}"
        assert r["failure_mode"] in FAILURE_MODES
        assert r["success"] in (0, 1) and (r["success"] == 1) == (r["failure_mode"] == "success")
        assert 0.0 <= r["spl"] <= r["success"]
        assert 0.0 <= r["soft_spl"] <= 1.0
        for key in ("distance_to_goal", "geodesic_distance", "path_length"):
            assert math.isfinite(r[key]) and r[key] >= 0.0, (key, r[key])
        assert r["geodesic_distance"] > 0.0
        assert 0 < r["num_steps"] <= RUN_MAX_STEPS and r["vlm_queries"] >= 0
        # the map controller relaxes at least its first field; at most max_iters per step
        assert 0 < r["planner_sweeps"] <= 48 * r["num_steps"]
        assert r["path_length"] <= FORWARD_STEP * r["num_steps"] + 1e-4
        # habitat's definitions
        d0, p, dtg = r["geodesic_distance"], r["path_length"], r["distance_to_goal"]
        assert r["spl"] == pytest.approx(r["success"] * d0 / max(d0, p), abs=1e-3)
        assert r["soft_spl"] == pytest.approx(max(0.0, 1.0 - dtg / d0) * d0 / max(d0, p),
                                              abs=1e-3)


def test_summary_agrees_with_rows(run_out):
    rows, s = run_out.rows, run_out.summary
    assert SUMMARY_KEYS <= s.keys(), f"missing {sorted(SUMMARY_KEYS - s.keys())}"
    assert s["episodes"] == len(rows)

    def mean(key, rs):
        return float(np.mean([r[key] for r in rs]))

    assert s["success_rate"] == pytest.approx(mean("success", rows), abs=1e-9)
    assert s["planner_sweeps_per_step"] == pytest.approx(
        sum(r["planner_sweeps"] for r in rows) / sum(r["num_steps"] for r in rows))
    for key in ("spl", "soft_spl", "distance_to_goal"):
        assert s[key] == pytest.approx(mean(key, rows), abs=1e-6), key
    by_cat = collections.defaultdict(list)
    for r in rows:
        by_cat[r["object_category"]].append(r)
    assert set(s["per_category"]) == set(by_cat)
    for cat, rs in by_cat.items():
        c = s["per_category"][cat]
        assert c["episodes"] == len(rs)
        assert c["success_rate"] == pytest.approx(mean("success", rs), abs=1e-9)
        for key in ("spl", "soft_spl", "distance_to_goal"):
            assert c[key] == pytest.approx(mean(key, rs), abs=1e-6), (cat, key)
    counts = collections.Counter(r["failure_mode"] for r in rows)
    assert set(s["failure_modes"]) == FAILURE_MODES
    assert s["failure_modes"] == {m: counts.get(m, 0) for m in FAILURE_MODES}
    assert s["wall_seconds"] > 0 and math.isfinite(s["agent_steps_per_second"])
    assert s["agent_steps_per_second"] > 0
    assert isinstance(s["device"], str) and s["device"]
    if "agent_steps" in s:
        assert s["agent_steps"] == sum(r["num_steps"] for r in rows)
    if "vlm_queries" in s:
        assert s["vlm_queries"] == sum(r["vlm_queries"] for r in rows)
    if "batches" in s:  # the top-level summary of a run (not a per-VLM part)
        assert sum(b["episodes"] for b in s["batches"]) == s["episodes_total"] == len(rows)
        assert sum(b["agent_steps"] for b in s["batches"]) == s["agent_steps"]
        plan = s["program_memory"]  # XLA's memory plan of the compiled chunk (CPU gives one)
        total = plan["argument_bytes"] + plan["output_bytes"] + plan["temp_bytes"]
        assert total > 0 and plan["per_episode_bytes"] == pytest.approx(
            total / s["batches"][0]["slots"])


def _values(tree, key):
    """Every value stored under ``key`` anywhere in a nested JSON object."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            if k == key:
                yield v
            yield from _values(v, key)
    elif isinstance(tree, list):
        for v in tree:
            yield from _values(v, key)


def test_config_json_is_the_resolved_config(run_out):
    cfg = run_out.config
    assert RUN_W in list(_values(cfg, "width")) and RUN_H in list(_values(cfg, "height"))
    assert ["oracle"] in list(_values(cfg, "vlm"))
    assert RUN_MAX_STEPS in list(_values(cfg, "max_steps"))
    assert RUN_EPISODES in list(_values(cfg, "episodes"))
    assert 0 in list(_values(cfg, "seed"))


def test_trajectory_picture(run_out):
    pngs = sorted((run_out.dirs["a"] / "trajectories").glob("*.png"))
    assert len(pngs) == 1, pngs  # --plots 1
    img = cv2.imread(str(pngs[0]))
    assert img is not None and img.ndim == 3 and min(img.shape[:2]) >= 64
    assert img.std() > 5.0
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 8, "a near-blank picture"


def test_closing_table_csv_and_trajectory_svg(run_out):
    """metrics.csv and failure_modes.csv hold the printed closing table's numbers; the
    trajectory picture has its SVG beside it, with the path drawn."""
    d, lines = run_out.dirs["a"], run_out.results["a"].stdout.splitlines()
    with open(d / "metrics.csv", newline="") as f:
        metrics = list(csv.DictReader(f))
    header = next(k for k, ln in enumerate(lines) if "SoftSPL" in ln)
    assert {r["method"] for r in metrics} == {lines[header - 1]}  # the label above the table
    assert [r["category"] for r in metrics] == ["all"] + sorted(
        {r["object_category"] for r in run_out.rows})
    for r in metrics:
        shown = next(ln.split() for ln in lines[header:] if ln.split()[:1] == [r["category"]])
        assert shown[1:] == [r["episodes"]] + [f"{float(r[k]):.3f}" for k in
                                               ("SR", "SPL", "SoftSPL")] + [
            f"{float(r['DTG (m)']):.2f}"]
    assert float(metrics[0]["SR"]) == run_out.summary["success_rate"]
    with open(d / "failure_modes.csv", newline="") as f:
        (modes,) = list(csv.DictReader(f))
    assert {m: int(modes[m]) for m in FAILURE_MODES} == run_out.summary["failure_modes"]
    (svg,) = (d / "trajectories").glob("*.svg")
    assert (d / "trajectories" / (svg.stem + ".png")).is_file()
    root = ET.parse(svg).getroot()
    assert [e.get("class") for e in root.iter("{http://www.w3.org/2000/svg}polyline")].count(
        "path") == 1


def test_progress_bar_and_closing_table(run_out):
    res = run_out.results["a"]
    assert re.search(r"100%\|", res.stderr), f"no progress bar on stderr:\n{res.stderr[-2000:]}"
    lines = res.stdout.splitlines()
    header = next((ln for ln in lines if "SoftSPL" in ln), None)
    assert header is not None, res.stdout
    assert all(col in header.split() for col in ("SR", "SPL", "SoftSPL", "DTG")), header
    assert any(ln.split()[:1] == ["all"] for ln in lines), res.stdout
    for cat in {r["object_category"] for r in run_out.rows}:
        assert any(ln.split()[:1] == [cat] for ln in lines), f"no row for {cat}:\n{res.stdout}"
    modes = next((ln for ln in lines if "failure modes" in ln), None)
    assert modes is not None and all(m in modes for m in FAILURE_MODES), res.stdout
    assert lines[-1] == f"run folder: {run_out.dirs['a']}", res.stdout


def test_same_seed_same_results(run_out):
    a, b = (run_out.dirs[n] / "results.jsonl" for n in ("a", "b"))
    assert a.read_bytes() == b.read_bytes()


def test_default_run_folders_are_new_and_resume_needs_one(tmp_path, capsys, monkeypatch):
    from experiments import cli, cli_args
    monkeypatch.chdir(tmp_path)
    first = cli_args.new_run_dir()
    os.makedirs(first)
    second = cli_args.new_run_dir()
    assert first.startswith(os.path.join("runs", "run-")) and second != first
    assert not os.path.exists(second)
    assert cli.main(["run", "--resume"]) == 2
    assert "--resume needs the --out" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# --help: every command's, from the parser alone (no JAX, no simulator), and quick

REPO = Path(__file__).resolve().parents[1]
HEAVY_MODULES = ("jax", "flax", "mujoco", "experiments.eval.runner")
HELP_SECONDS = 2.0  # measured ~0.6 s wall on the 2-core CI machine; headroom for a busy one
# Every command's --help in one process: (command, exit code, output) as JSON, and which heavy
# modules the process loaded. The commands are read from the parser, so new ones are covered.
HELP_PROBE = """
import argparse, contextlib, io, json, sys
from experiments import cli
def commands(parser, prefix=()):
    yield prefix
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from commands(sub, prefix + (name,))

helps = []
for cmd in commands(cli.build_parser()):
    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
        try:
            code = cli.main([*cmd, "--help"])
        except SystemExit as e:
            code = e.code
    helps.append((" ".join(cmd), code, text.getvalue()))
print(json.dumps(dict(helps=helps, loaded=[m for m in sys.argv[1:] if m in sys.modules])))
"""


def test_every_help_works_without_jax_or_import_noise():
    res = subprocess.run([sys.executable, "-c", HELP_PROBE, *HEAVY_MODULES], cwd=REPO, env=ENV,
                         capture_output=True, text=True, timeout=ERROR_TIMEOUT_S)
    assert res.returncode == 0, res.stderr[-3000:]
    probe = json.loads(res.stdout)
    assert probe["loaded"] == [], f"--help loaded {probe['loaded']}"
    names = {cmd for cmd, _, _ in probe["helps"]}
    assert {"", "run", "sweep", "world stats", "bench sim", "pointnav train", "frontiernet train",
            "report", "prompts"} <= names, names
    for cmd, code, text in probe["helps"]:
        assert code == 0, f"`ofjax {cmd} --help` exited {code}:\n{text[-2000:]}"
        assert text.startswith(f"usage: ofjax {cmd}".rstrip()), text[:300]
        assert "warp" not in text.lower() and "Traceback" not in text, text[-2000:]
    assert not res.stderr, res.stderr[-2000:]


@pytest.mark.parametrize("given, want", [
    ("", "--xla_gpu_autotune_level=0"),
    ("--xla_force_host_platform_device_count=2",
     "--xla_force_host_platform_device_count=2 --xla_gpu_autotune_level=0"),
    ("--xla_gpu_autotune_level=4", "--xla_gpu_autotune_level=4"),  # the user's choice stays
])
def test_the_cli_compiles_without_autotuning_unless_told(monkeypatch, given, want):
    from experiments import cli
    monkeypatch.setenv("XLA_FLAGS", given)
    cli.without_autotuning()
    assert os.environ["XLA_FLAGS"] == want


def test_top_level_help_is_quick_and_quiet():
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "experiments.cli", "--help"], cwd=REPO, env=ENV,
                         capture_output=True, text=True, timeout=ERROR_TIMEOUT_S)
    seconds = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr[-3000:]
    assert "usage: ofjax" in res.stdout and "warp" not in (res.stdout + res.stderr).lower()
    assert not res.stderr, res.stderr
    print(f"`python -m experiments.cli --help`: {seconds:.2f} s")
    assert seconds < HELP_SECONDS, f"--help took {seconds:.2f} s"


# ---------------------------------------------------------------------------------------------
# what the flags mean (the parser and the config layering only: nothing runs)

def test_a_split_file_with_subsets_means_its_default_one():
    from experiments import cli
    from sims import splits

    parse = cli.build_parser().parse_args
    assert parse(["run", "--split", "ovon-like"]).split == "ovon-like:val_unseen"
    assert parse(["run", "--split", "ovon-like:val_seen"]).split == "ovon-like:val_seen"
    assert parse(["world", "stats", "--split", "ovon-like"]).split == "ovon-like:val_unseen"
    assert parse(["run"]).split == "hm3d-like"
    assert splits.load_split("ovon-like").name == splits.canonical_name("ovon-like")
    with pytest.raises(ValueError, match="has no subsets"):
        splits.canonical_name("hm3d-like:val_unseen")


# ---------------------------------------------------------------------------------------------
# a missing optional dependency: one line naming the extra to install (pyproject's)

MISSING_PROBE = """
import contextlib, io, json, sys
sys.modules.update({name: None for name in sys.argv[1].split(",")})  # as if not installed
from experiments import cli
out = []
for argv in json.loads(sys.argv[2]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(argv)
    out.append((code, err.getvalue()))
print(json.dumps(out))
"""


def test_a_missing_optional_dependency_names_its_extra(tmp_path):
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    ckpt = tmp_path / "ckpt.pth"
    ckpt.write_bytes(b"")
    commands = {  # argv -> (the extra, the modules the message names)
        ("pointnav", "convert", str(ckpt), str(tmp_path / "p")): ("convert", ["torch"]),
        ("frontiernet", "convert", str(ckpt), str(tmp_path / "f")): ("convert", ["torch"]),
        ("run", "--vlm", "hf", "--vlm-model", str(tmp_path / "model"), "--episodes", "1",
         "--out", str(tmp_path / "run")): ("hf", ["torch", "transformers"]),
    }
    res = subprocess.run([sys.executable, "-c", MISSING_PROBE, "torch,transformers",
                          json.dumps([list(a) for a in commands])], cwd=REPO, env=ENV,
                         capture_output=True, text=True, timeout=ERROR_TIMEOUT_S)
    assert res.returncode == 0, res.stderr[-3000:]
    for (argv, (extra, modules)), (code, err) in zip(commands.items(), json.loads(res.stdout)):
        assert extra in extras, f"pyproject.toml has no [{extra}] extra"
        assert code == 2 and err.count("\n") == 1, (argv, code, err)
        assert err.startswith("ofjax: error: ") and "Traceback" not in err, err
        assert f"pip install 'ofjax[{extra}]'" in err and all(m in err for m in modules), err
    assert not (tmp_path / "run").exists() and not (tmp_path / "p").exists()
