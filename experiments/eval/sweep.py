"""`ofjax sweep CONFIG --grid FIELD=v1,v2 ...`: a grid of config values on the same episodes.

Manager thresholds (``manager.*``), the simulated perception's quality (``perception.*``), the
method (``run.method``) and the simulated VLM (``run.vlm``) are traced inputs of the episode
loop: all of their grid points run side by side in ONE compiled program over (point x
episode) (``runner.RunConfig.grid``). Any other ``run.*`` field changes shapes or static
settings, so each of its values gets its own run folder and its own compile. With ``compare``
every traced point also runs alone, one after another, in the same process: the speed-up of
the side-by-side program is measured, not assumed, and the one-by-one
results are checked against the side-by-side ones.

The sweep folder holds one run folder per structural value (``all`` when there is none), each
an ordinary run (results.jsonl rows carry their grid point), and sweep.json: the grid, the run
folders and the timing; sweep.csv the timing table the sweep prints.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import os
import time

from experiments.eval import configs, report, runner

from experiments.studies import tables
TRACED_RUN = ("run.method", "run.vlm")  # run fields that are per-episode inputs of the loop
# row fields compared between the one-by-one and the side-by-side runs
COMPARED = ("episode_id", "scene_id", "method", "vlm", "point", "success", "spl", "soft_spl",
            "distance_to_goal", "num_steps", "path_length", "failure_mode")


def traced(key: str) -> bool:
    return key.startswith(("manager.", "perception.")) or key in TRACED_RUN


def parse_grid(texts: list[str]) -> list[tuple[str, tuple]]:
    """``["manager.tau_merge=1,1.8", ...]`` -> [(key, typed values), ...]; ValueError on a bad
    field, value, an empty or a repeated field."""
    fields = []
    for text in texts:
        key, raw = configs.parse_override(text)
        if key in dict(fields):
            raise ValueError(f"--grid {key} given twice")
        values = [v.strip() for v in raw.split(",") if v.strip()]
        if not values:
            raise ValueError(f"--grid {key}: no values")
        typed = [configs.coerce(key, v) for v in values]
        if key in TRACED_RUN:  # a one-name tuple per value: the point takes the name
            typed = [t[0] for t in typed]
        fields.append((key, tuple(typed)))
    if not fields:
        raise ValueError("a sweep needs at least one --grid FIELD=V1,V2,...")
    return fields


def grid_points(fields: list[tuple[str, tuple]], listed: bool = False) -> list[dict]:
    """Every combination of the fields' values (cartesian), or with ``listed`` the i-th value
    of every field together (all fields need as many values)."""
    keys = [k for k, _ in fields]
    if listed:
        sizes = {len(v) for _, v in fields}
        if len(sizes) != 1:
            raise ValueError("--listed: every --grid field needs as many values")
        rows = zip(*[v for _, v in fields])
    else:
        rows = itertools.product(*[v for _, v in fields])
    return [dict(zip(keys, r)) for r in rows]


def _loop_point(point: dict) -> tuple:
    """A grid point's traced part as RunConfig.grid wants it: manager and perception fields by
    their bare names (no field name is in both), and "method" / "vlm"."""
    return tuple((k.split(".", 1)[1], v) for k, v in point.items() if traced(k))


def _folder_name(fixed: dict) -> str:
    return ",".join(f"{k.split('.', 1)[1]}={v}" for k, v in fixed.items()) or "all"


def groups(exp: configs.Experiment, points: list[dict], out: str, progress: bool):
    """[(folder name, fixed values, RunConfig)]: one run per combination of structural values,
    holding every traced point of that combination."""
    by_fixed: dict[tuple, list] = {}
    for p in points:
        fixed = tuple((k, v) for k, v in p.items() if not traced(k))
        by_fixed.setdefault(fixed, []).append(_loop_point(p))
    out_groups = []
    for fixed, loop_points in by_fixed.items():
        kwargs = {**exp.run_kwargs(), **{k.split(".", 1)[1]: v for k, v in fixed}}
        name = _folder_name(dict(fixed))
        cfg = runner.RunConfig(**kwargs,
                               grid=tuple(p for p in loop_points if p), tags=fixed,
                               out=os.path.join(out, name), progress=progress)
        out_groups.append((name, dict(fixed), cfg))
    return out_groups


def one_by_one(cfg: runner.RunConfig) -> dict:
    """Each variant of ``cfg`` alone, one after another (its own program: the batch holds only
    its episodes). Returns {"loop_seconds", "compile_seconds", "rows"}."""
    loop_s = compile_s = 0.0
    rows = []
    for v in cfg.variants():
        one = dataclasses.replace(cfg, method=(v.method,), vlm=(v.vlm,),
                                  grid=(v.point,) if v.point else (), plots=0)
        inp = runner.prepare(one)

        def on_rows(eps, _slots, fin, poses, _state, inp=inp):
            rows.extend(runner.records(fin, poses, [inp.meta[i] for i in eps]))

        timing, c, _, _ = runner.run_batches(inp.truth, inp.start, inp.keys, inp.manager, one,
                                             False, on_rows)
        loop_s += sum(b["loop_seconds"] for b in timing)
        compile_s += c
    return dict(loop_seconds=loop_s, compile_seconds=compile_s, rows=rows)


def _key(row: dict) -> str:
    return json.dumps({k: row.get(k) for k in COMPARED}, sort_keys=True)


def sweep(exp: configs.Experiment, fields: list[tuple[str, tuple]], out: str,
          listed: bool = False, compare: bool = True, progress: bool = True,
          resume: bool = False) -> dict:
    """Runs the grid and writes the sweep folder ``out``; returns sweep.json's content."""
    index = os.path.join(out, "sweep.json")
    if os.path.exists(index) and not resume:
        raise runner.RunFolderError(f"{out} already holds a sweep; pass --resume to continue "
                                    f"it or choose another --out")
    points = grid_points(fields, listed)
    plan = groups(exp, points, out, progress)
    runs = []
    for name, fixed, cfg in plan:
        if cfg.external and compare:
            raise ValueError("--compare runs every point again; with an external VLM use "
                             "--no-compare")
        t0 = time.perf_counter()
        summary = runner.run(cfg, resume=resume and os.path.exists(
            os.path.join(cfg.out, "config.json")))
        entry = dict(folder=name, fixed=fixed, variants=len(cfg.variants()),
                     episodes=summary["episodes_total"], wall_seconds=time.perf_counter() - t0,
                     side_by_side=dict(loop_seconds=summary["loop_seconds"],
                                       compile_seconds=summary["compile_seconds"]))
        if compare and summary["resumed_episodes"] == 0:  # a resumed run's time is partial
            seq = one_by_one(cfg)
            ours = report.read_jsonl(os.path.join(cfg.out, "results.jsonl"))
            mine = sorted(map(_key, ours))
            theirs = sorted(map(_key, seq.pop("rows")))
            entry["one_by_one"] = seq
            entry["speedup"] = seq["loop_seconds"] / summary["loop_seconds"]
            entry["speedup_with_compile"] = (
                (seq["loop_seconds"] + seq["compile_seconds"])
                / (summary["loop_seconds"] + summary["compile_seconds"]))
            entry["identical_results"] = mine == theirs
            entry["differing_rows"] = sum(a != b for a, b in zip(mine, theirs))
        runs.append(entry)
    result = dict(grid={k: list(v) for k, v in fields}, listed=listed, points=len(points),
                  config=dataclasses.asdict(exp), runs=runs)
    os.makedirs(out, exist_ok=True)
    with open(index + ".tmp", "w") as f:
        json.dump(result, f, indent=1, sort_keys=True, default=str)
    os.replace(index + ".tmp", index)
    timing = timing_table(runs)
    timing.write_csv(out)
    print("\n".join(timing_lines(timing)))
    print(f"sweep folder: {out}")
    return result


def timing_table(runs: list[dict]) -> tables.Table:
    """sweep.csv: per run folder (sweep.json's "runs"), its grid points, episodes per point,
    the side-by-side program's loop seconds and, where each point also ran alone, their loop
    seconds, the speed-ups (without and with compile time) and whether the results were
    identical (None where the points did not run alone)."""
    return tables.Table(
        "sweep", ["folder", "points", "episodes per point", "side-by-side loop s",
                  "one-by-one loop s", "speedup", "speedup with compiles", "identical results"],
        [[r["folder"], r["variants"], r["episodes"] // r["variants"],
          r["side_by_side"]["loop_seconds"], r.get("one_by_one", {}).get("loop_seconds"),
          r.get("speedup"), r.get("speedup_with_compile"), r.get("identical_results")]
         for r in runs])


def timing_lines(table: tables.Table) -> list[str]:
    """``timing_table`` as the lines the sweep prints, one per run folder."""
    lines = []
    for folder, points, episodes, side, alone, speedup, with_compile, same in table.rows:
        line = f"{folder}: {points} points x {episodes} episodes in one program: {side:.2f} s"
        if speedup is not None:
            line += (f"; one after another {alone:.2f} s ({speedup:.2f}x; {with_compile:.2f}x "
                     f"with compiles); results {'identical' if same else 'DIFFER'}")
        lines.append(line)
    return lines
