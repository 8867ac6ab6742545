"""`ofjax report DIR... [--out REPORT_DIR]`: a Markdown report (PNG/SVG charts, CSV tables)
over finished run folders.

  ofjax report runs/hm3d runs/mp3d runs/sweep-tau runs/prompts --out report/
  ofjax report runs/hm3d          # writes runs/hm3d/report/

Each DIR is a run folder (config.json, results.jsonl, summary.json, trajectories/*.png) or a
folder holding run folders at any depth. Two kinds of folder are recognised on top:

* a sweep: a run folder with sweep.json {"grid": {field: [values...]}, ...}, whose rows carry
  "point" (the overridden fields of their grid point, e.g. {"manager.tau_merge": 1.8});
* a prompt study: a folder with prompts.json {"prompt_sets": [name or {"name"|"id": ...}],
  optionally "paired_differences": {set: {"success"|"spl": stats.paired_difference dict}}}
  (each set against the first), whose run folders below it are one per prompt set.

REPORT_DIR/report.md then holds: (1) SR and SPL per method and split with 95% intervals, a
detailed table with SoftSPL and DTG, and paired differences between variants on the same
episodes (a variant: method, agent setup such as ``frontiers=learned``, prompt set, point),
then the same with intervals from a bootstrap over houses, SR and SPL also at step limits of
200 and 350 read from the same rows;
(2) the failure decomposition (report.FAILURE_MODES) as a table and failure_modes.png; (3)
SR/SPL per object category; (4) sweep charts, metric against each grid field; (5)
prompt-study charts and paired differences against the first set; (6) a few copied top-down
trajectory pictures per run. Intervals come from experiments/studies/stats.py: Wilson for SR, a
percentile bootstrap over episodes (fixed seed) for the means, so the report is the
same every time for the same folders. Every table is also written as a CSV beside report.md
(experiments/studies/tables.py: an interval's value, low and high in three columns, at full
precision) and every picture as an SVG beside its PNG (experiments/studies/plots.py).
"""
from __future__ import annotations

import collections
import dataclasses
import gzip
import json
import os
import shutil

import numpy as np

from experiments.eval import report

from experiments.studies import stats
from experiments.errors import UsageError
from experiments.studies.tables import Interval, Share, Table

# experiments.studies.plots (OpenCV) and experiments.eval.runner (JAX, the simulator) are imported where they
# are used: the `ofjax` command builds its parser (``add_parser``) without them.

# Metrics of a results row: (row key, column name, unit). SR is a proportion (Wilson interval);
# the rest are per-episode means (bootstrap).
METRICS = (("success", "SR", ""), ("spl", "SPL", ""), ("soft_spl", "SoftSPL", ""),
           ("distance_to_goal", "DTG", "m"))
REQUIRED_FIELDS = ("episode_id", "scene_id", "object_category", "success", "spl", "soft_spl",
                   "distance_to_goal", "failure_mode", "vlm")
TRAJECTORIES_PER_RUN = 3
# Step limits SR and SPL are also read at, from the same rows: an episode succeeds within L
# steps when it succeeded with num_steps <= L (the agent does not know the limit).
STEP_LIMITS = (200, 350, 500)
# Segment colours of the failure chart (BGR): success green, the failures warm to grey.
FAILURE_COLOURS = ((115, 158, 0), (0, 94, 213), (167, 121, 204), (0, 159, 230), (120, 120, 120))


# --- command line ---------------------------------------------------------------------------

def add_parser(sub) -> None:
    p = sub.add_parser("report", help="Markdown + PNG report over run, sweep and prompt-study "
                                      "folders: SR/SPL with 95%% intervals, failure modes, "
                                      "per-category results, sweep and prompt charts")
    p.add_argument("dirs", nargs="+", metavar="DIR",
                   help="a run folder, or a folder holding run folders (searched recursively)")
    p.add_argument("--out", default=None, help="report folder: report.md and its PNGs "
                                               "(default: the first DIR's report/)")
    p.add_argument("--trajectories", type=int, default=TRAJECTORIES_PER_RUN,
                   help="trajectory pictures copied per run")
    p.add_argument("--videos", metavar="ROWS",
                   help="episode videos (view with set-of-marks beside the top-down map) of "
                        "these results.jsonl rows of every run, e.g. 0,3: re-simulated, so "
                        "slow (experiments/studies/episode_video.py)")


def handle(args) -> None:
    out = args.out or os.path.join(args.dirs[0], "report")
    rows = None
    if args.videos is not None:
        from experiments.studies import episode_video  # late: loads JAX and the simulator
        try:
            rows = episode_video.parse_rows(args.videos)
            episode_video.check_rows(load_runs(args.dirs), rows)  # before report.md is written
        except ValueError as e:
            raise UsageError(str(e)) from None
    path = write_report(args.dirs, out, trajectories=args.trajectories)
    if rows is not None:
        try:
            md = episode_video.report_videos(load_runs(args.dirs), out, rows)
        except ValueError as e:
            raise UsageError(str(e)) from None
        with open(path, "a") as f:
            f.write("\n" + "\n".join(md))
    print(path)


# --- loading --------------------------------------------------------------------------------

RESULTS = ("results.jsonl", "results.jsonl.gz")  # a run's rows, plain or as committed


def results_path(run_dir: str) -> str:
    """The run folder's results file: results.jsonl, else results.jsonl.gz."""
    plain = os.path.join(run_dir, RESULTS[0])
    return plain if os.path.exists(plain) else os.path.join(run_dir, RESULTS[1])


def find_run_dirs(dirs: list[str]) -> list[str]:
    """The run folders (holding results.jsonl or results.jsonl.gz) in or under ``dirs``,
    sorted, each once.

    UsageError for a DIR that does not exist or holds no results file at any depth."""
    found = []
    for d in dirs:
        if not os.path.isdir(d):
            raise UsageError(f"{d}: no such folder")
        here = sorted(os.path.normpath(root) for root, subdirs, files in os.walk(d)
                      if any(name in files for name in RESULTS))
        if not here:
            raise UsageError(f"{d} holds no results.jsonl (not a run folder, nor a folder of runs)")
        found += here
    return sorted(set(found), key=lambda p: os.path.realpath(p))


def _read_json(path: str, default=None):
    if not os.path.exists(path):
        return default
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise UsageError(f"cannot read {path}: {e}") from None


def read_rows(path: str) -> list[dict]:
    """results.jsonl's rows (or a gzipped copy's, by the .gz name). A last line without its
    newline is a write torn by a kill (or one still being written) and is left out; any other
    bad line is a UsageError."""
    try:
        with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
            lines = f.read().split("\n")
    except OSError as e:
        raise UsageError(f"cannot read {path}: {e}") from None
    rows = []
    for k, line in enumerate(lines[:-1]):  # lines[-1] follows the last newline: "" or torn
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except ValueError:
            raise UsageError(f"{path}:{k + 1}: not a JSON row") from None
    for k, r in enumerate(rows):
        missing = [f for f in REQUIRED_FIELDS if f not in r]
        if missing:
            raise UsageError(f"{path}: row {k + 1} lacks {', '.join(missing)}")
    return rows


def method_of(row: dict) -> str:
    """The row's method: its "method", else "openfrontier" for the semantic VLM (the paper's
    method) and "vlm:NAME" (plus "/MODEL" where the row names one) for any other."""
    if row.get("method"):
        return str(row["method"])
    if row["vlm"] == "semantic":
        return "openfrontier"
    return f"vlm:{row['vlm']}" + (f"/{row['vlm_model']}" if row.get("vlm_model") else "")


def point_text(point: dict) -> str:
    """{"manager.tau_merge": 1.8, ...} as "manager.tau_merge=1.8, ..." (fields sorted)."""
    return ", ".join(f"{k}={point[k]}" for k in sorted(point))


# Run fields that change the agent itself without showing in its rows: a run that sets one
# away from its default is another variant (never pooled with the default's rows).
SETUP_FIELDS = ("frontiers", "controller", "network_dtype", "pointnav_sample")


def setup_text(run_cfg: dict) -> str:
    """The run config's SETUP_FIELDS that differ from RunConfig's defaults, as
    "frontiers=learned, controller=pointnav" ("" for the default agent)."""
    from experiments.eval import runner
    default = runner.RunConfig()
    return ", ".join(f"{k}={run_cfg[k]}" for k in SETUP_FIELDS
                     if k in run_cfg and run_cfg[k] != getattr(default, k))


def normalize_row(row: dict, config: dict, run: str) -> dict:
    """The row with split, method and point filled in from their fallbacks, its run's agent
    "setup" (``setup_text``), a "variant" label (method, setup, prompt set, grid point: what
    tells apart rows that must not be pooled) and "run" (the run folder's label)."""
    run_cfg = config.get("run", {}) if isinstance(config, dict) else {}
    out = dict(row)
    out["split"] = str(row.get("split") or run_cfg.get("split") or "unknown")
    out["method"] = method_of(row)
    out["setup"] = setup_text(run_cfg)
    out["point"] = dict(row.get("point") or {})
    out["max_steps"] = int(run_cfg.get("max_steps", STEP_LIMITS[-1]))
    out["variant"] = variant_label(out, out["point"])
    out["run"] = run
    return out


def variant_label(row: dict, point: dict, vlm: bool = False) -> str:
    """What tells apart rows that must not be pooled: method, setup, prompt set, whether the
    agent was told only the goal's category (``--context-twins``), grid point, and the row's VLM
    backend where ``vlm`` (a run that asks one method's rows of several)."""
    label = row["method"]
    if vlm:
        label += f" [vlm={row.get('vlm')}]"
    if row.get("setup"):
        label += f" [{row['setup']}]"
    if row.get("prompt_set"):
        label += f" [prompts {row['prompt_set']}]"
    if row.get("told") == "category":  # a --context-twins run's twin of an episode
        label += report.TOLD_CATEGORY
    return label + (f" [{point_text(point)}]" if point else "")


def _label_varying_fields(rows: list[dict]) -> None:
    """Relabels a sweep's rows by the point fields that vary across the run: a field held at
    one value everywhere names no difference (a run of one point keeps its whole point). A
    method whose rows in the run come from several VLM backends (a sweep over run.vlm) gets its
    backend in the label."""
    values = collections.defaultdict(set)
    vlms = collections.defaultdict(set)
    for r in rows:
        for k, v in r["point"].items():
            values[k].add(json.dumps(v, sort_keys=True))
        vlms[r["method"]].add(r.get("vlm"))
    varying = {k for k, vs in values.items() if len(vs) > 1}
    several = {m for m, vs in vlms.items() if len(vs) > 1}
    if varying or several:
        for r in rows:
            point = {k: v for k, v in r["point"].items() if k in varying} if varying \
                else r["point"]
            r["variant"] = variant_label(r, point, vlm=r["method"] in several)


def load_runs(dirs: list[str]) -> list[dict]:
    """Every run folder under ``dirs`` as {"path", "label", "config", "rows", "sweep"}: rows
    normalised (``normalize_row``), sweep the folder's sweep.json or None. ``label`` is the path
    relative to the folders' common parent (the folder name for a single run)."""
    paths = find_run_dirs(dirs)
    common = os.path.commonpath([os.path.abspath(p) for p in paths])
    if len(paths) == 1:
        common = os.path.dirname(common)
    runs = []
    for p in paths:
        label = os.path.relpath(os.path.abspath(p), common)
        config = _read_json(os.path.join(p, "config.json"), {})
        rows = [normalize_row(r, config, label) for r in read_rows(results_path(p))]
        if not rows:
            raise UsageError(f"{results_path(p)} holds no rows")
        _label_varying_fields(rows)
        runs.append(dict(path=p, label=label, config=config, rows=rows,
                         sweep=_read_json(os.path.join(p, "sweep.json"))))
    return runs


def find_prompt_studies(dirs: list[str], runs: list[dict]) -> list[dict]:
    """Prompt-study folders (holding prompts.json) in, under or above nothing but ``dirs``:
    [{"path", "label", "config": prompts.json, "rows": the rows of the runs below it}]."""
    studies, seen = [], set()
    for d in dirs:
        for root, subdirs, files in sorted(os.walk(d)):
            real = os.path.realpath(root)
            if "prompts.json" not in files or real in seen:
                continue
            seen.add(real)
            below = [r for r in runs
                     if os.path.realpath(r["path"]).startswith(real + os.sep)
                     or os.path.realpath(r["path"]) == real]
            studies.append(dict(path=root, label=os.path.basename(os.path.abspath(root)),
                                config=_read_json(os.path.join(root, "prompts.json")),
                                rows=[x for r in below for x in r["rows"]]))
    return sorted(studies, key=lambda s: os.path.realpath(s["path"]))


# --- numbers ----------------------------------------------------------------------------------

def group_rows(rows: list[dict], *keys: str) -> dict[tuple, list[dict]]:
    """Rows by the values of ``keys``, in sorted key order."""
    groups = collections.defaultdict(list)
    for r in rows:
        groups[tuple(r[k] for k in keys)].append(r)
    return dict(sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))))


def metric_ci(rows: list[dict], key: str) -> tuple[float, float, float]:
    """(value, low, high) of metric ``key`` over ``rows``: Wilson for "success", else the
    bootstrap mean interval (seed 0: deterministic)."""
    values = [float(r[key]) for r in rows]
    return stats.proportion_ci(values) if key == "success" else stats.mean_ci(values)


def interval(rows: list[dict], key: str, digits: int = 3) -> Interval:
    """``metric_ci`` as a table cell shown with ``digits`` decimals."""
    return Interval(*metric_ci(rows, key), digits=digits)


def difference(d: dict) -> Interval:
    """A stats.paired_difference dict's mean and interval as a table cell."""
    return Interval(d["mean"], d["low"], d["high"])


def paper_table(rows: list[dict]) -> Table:
    """SR and SPL (95% CI) per variant (rows) and split (columns), as in the paper's table."""
    splits = sorted({r["split"] for r in rows})
    cells = group_rows(rows, "variant", "split")
    body = []
    for variant in sorted({r["variant"] for r in rows}):
        line = [variant]
        for s in splits:
            g = cells.get((variant, s), [])
            line += [interval(g, "success") if g else None, interval(g, "spl") if g else None]
        body.append(line)
    header = ["method"] + [f"{s} {m}" for s in splits for m in ("SR", "SPL")]
    return Table("sr_spl", header, body, intervals=tuple(header[1:]))


def detailed_table(rows: list[dict]) -> Table:
    """Episodes, SR, SPL, SoftSPL and DTG (m), each with its 95% CI, per variant and split."""
    body = []
    for (variant, split), g in group_rows(rows, "variant", "split").items():
        body.append([variant, split, len(g)] + [interval(g, k, 2 if u else 3)
                                                for k, _, u in METRICS])
    header = ["method", "split", "episodes"] + [f"{n} ({u})" if u else n for _, n, u in METRICS]
    return Table("detailed", header, body, intervals=tuple(header[3:]))


def within(rows: list[dict], limit: int) -> list[dict]:
    """The rows as they read under a step limit of ``limit``: success and SPL kept where the
    episode took at most ``limit`` steps, 0 where it took more."""
    out = []
    for r in rows:
        ok = int(r.get("num_steps", 0)) <= limit
        out.append(dict(r, success=bool(r["success"]) and ok,
                        spl=float(r["spl"]) if ok else 0.0))
    return out


def house_table(rows: list[dict]) -> Table:
    """SR and SPL per variant, split and step limit (``STEP_LIMITS`` up to the run's own), each
    with a 95% interval from a bootstrap over houses (scene_id): what holds for new houses."""
    body = []
    for (variant, split), g in group_rows(rows, "variant", "split").items():
        houses = [str(r["scene_id"]) for r in g]
        for limit in [L for L in STEP_LIMITS if L <= min(r["max_steps"] for r in g)]:
            cut = within(g, limit)
            body.append([variant, split, limit, len(g), len(set(houses))] + [
                Interval(*stats.cluster_mean_ci([float(r[k]) for r in cut], houses))
                for k in ("success", "spl")])
    return Table("sr_spl_by_house", ["method", "split", "step limit", "episodes", "houses",
                                     "SR", "SPL"], body, intervals=("SR", "SPL"))


def house_differences(rows: list[dict]) -> Table:
    """``variant_differences``' pairs with intervals from a bootstrap over houses (scene_id)."""
    body = [[split, name, label, d["n"], d["clusters"], difference(d), d["wins"], d["losses"]]
            for split, name, label, d in _variant_pairs(rows, lambda r: str(r["scene_id"]))]
    return Table("paired_by_house", ["split", "difference", "metric", "paired episodes",
                                     "houses", "mean", "wins", "losses"], body,
                 intervals=("mean",))


def failure_counts(rows: list[dict]) -> dict[tuple, dict[str, int]]:
    """{(variant, split): {mode: episodes}} over report.FAILURE_MODES (every mode present)."""
    return {k: {m: sum(r["failure_mode"] == m for r in g) for m in report.FAILURE_MODES}
            for k, g in group_rows(rows, "variant", "split").items()}


def failure_table(counts: dict[tuple, dict[str, int]]) -> Table:
    """Per variant and split: each failure mode's episodes and share ("3 (30.0%)")."""
    body = []
    for (variant, split), c in counts.items():
        n = sum(c.values())
        body.append([variant, split, n] + [Share(c[m], n) for m in report.FAILURE_MODES])
    return Table("failure_modes", ["method", "split", "episodes", *report.FAILURE_MODES], body,
                 shares=report.FAILURE_MODES)


def failure_chart(counts: dict[tuple, dict[str, int]]) -> plots.Figure:
    """failure_modes.png: one stacked bar of mode shares per variant and split."""
    from experiments.studies import plots
    labels = [f"{v} | {s}" for v, s in counts]
    shares = [[c[m] / max(1, sum(c.values())) for m in report.FAILURE_MODES]
              for c in counts.values()]
    return plots.stacked_bar_chart(labels, list(report.FAILURE_MODES), shares,
                                   "Episode outcomes by failure mode (shares of episodes)",
                                   colours=list(FAILURE_COLOURS))


def category_table(rows: list[dict]) -> Table:
    """SR and SPL (95% CI) per variant, object category and split."""
    body = [[variant, cat, split, len(c), interval(c, "success"), interval(c, "spl")]
            for (variant,), g in group_rows(rows, "variant").items()
            for (cat, split), c in group_rows(g, "object_category", "split").items()]
    return Table("categories", ["method", "category", "split", "episodes", "SR", "SPL"], body,
                 intervals=("SR", "SPL"))


def category_markdown(table: Table) -> str:
    """``category_table`` as report.md shows it: a table per variant (its first column)."""
    parts = []
    for variant in dict.fromkeys(row[0] for row in table.rows):
        sub = dataclasses.replace(table, header=table.header[1:],
                                  rows=[r[1:] for r in table.rows if r[0] == variant])
        parts.append(f"**{variant}**\n\n" + sub.markdown())
    return "\n\n".join(parts)


# --- sweeps -----------------------------------------------------------------------------------

def sweep_grid(run: dict) -> dict[str, list]:
    """The sweep's grid {field: [values...]}: sweep.json's, else gathered from the rows'
    points (sorted values)."""
    grid = (run.get("sweep") or {}).get("grid")
    if grid:
        return {k: list(v) for k, v in grid.items()}
    values = collections.defaultdict(set)
    for r in run["rows"]:
        for k, v in r["point"].items():
            values[k].add(json.dumps(v))
    return {k: sorted((json.loads(v) for v in vs), key=_sort_key) for k, vs in values.items()}


def _sort_key(v):
    return (0, float(v), "") if _is_number(v) else (1, 0.0, str(v))


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def sweep_series(rows: list[dict], field: str, values: list, key: str) -> tuple[list, list]:
    """The lines of metric ``key`` against grid ``field``: one per method, split (where
    several) and values of the other point fields. Returns (series for plots.line_chart,
    xticks or None): numeric values sit at their value, others at their index in ``values``."""
    numeric = all(_is_number(v) for v in values)
    order = sorted(values, key=_sort_key) if numeric else list(values)
    pos = {json.dumps(v): float(v) if numeric else float(i) for i, v in enumerate(order)}
    rows = [r for r in rows if field in r["point"] and json.dumps(r["point"][field]) in pos]
    several_splits = len({r["split"] for r in rows}) > 1
    lines = collections.defaultdict(list)
    for r in rows:
        rest = {k: v for k, v in r["point"].items() if k != field}
        name = r["method"] + (f" | {r['split']}" if several_splits else "")
        name += f" | {point_text(rest)}" if rest else ""
        lines[name].append(r)
    series = []
    for name in sorted(lines):
        by_x = collections.defaultdict(list)
        for r in lines[name]:
            by_x[pos[json.dumps(r["point"][field])]].append(r)
        xs = sorted(by_x)
        cis = [metric_ci(by_x[x], key) for x in xs]
        series.append(dict(label=name, x=xs, y=[c[0] for c in cis], lo=[c[1] for c in cis],
                           hi=[c[2] for c in cis]))
    ticks = None if numeric else [(float(i), str(v)) for i, v in enumerate(order)]
    return series, ticks


def sweep_chart(rows: list[dict], field: str, values: list) -> plots.Figure:
    """SR and SPL (95% CI whiskers) against ``field``, side by side, legend below."""
    from experiments.studies import plots
    panels, labels = [], []
    for key, name, _ in METRICS[:2]:
        series, ticks = sweep_series(rows, field, values, key)
        panels.append(plots.line_chart(series, f"{name} vs {field}", field, f"{name} (95% CI)",
                                       xticks=ticks, ylim=_unit_ylim(series)))
        labels = [s["label"] for s in series]
    chart = plots.side_by_side(panels)
    return plots.stacked([chart, plots.legend_band(labels, chart.width)])


def _unit_ylim(series: list[dict]) -> tuple[float, float]:
    """A y range inside [0, 1] (SR and SPL are) holding every value and interval bound."""
    vals = [v for s in series for k in ("y", "lo", "hi") for v in s[k] if np.isfinite(v)]
    lo, hi = (min(vals), max(vals)) if vals else (0.0, 1.0)
    margin = max(0.02, 0.08 * (hi - lo))
    return max(0.0, lo - margin), min(1.0, hi + margin)


def sweep_point_table(rows: list[dict], name: str) -> Table:
    """Per grid point (and method, split): episodes, SR and SPL with 95% CI; CSV ``name``."""
    groups = collections.defaultdict(list)
    for r in rows:
        groups[(point_text(r["point"]), r["method"], r["split"])].append(r)
    body = [[p or "(defaults)", m, s, len(g), interval(g, "success"), interval(g, "spl")]
            for (p, m, s), g in sorted(groups.items())]
    return Table(name, ["point", "method", "split", "episodes", "SR", "SPL"], body,
                 intervals=("SR", "SPL"))


# --- prompt studies ---------------------------------------------------------------------------

def prompt_set_names(study: dict) -> list[str]:
    """The study's prompt-set ids in prompts.json's order (then any others its rows carry),
    each as its rows spell it: "paper" in prompts.json is "paper@v1" in rows recorded so."""
    listed = []
    for s in (study["config"] or {}).get("prompt_sets", []):
        listed.append(str(s.get("id") or s.get("name")) if isinstance(s, dict) else str(s))
    carried = sorted({r["prompt_set"] for r in study["rows"] if r.get("prompt_set")})
    names = []
    for name in listed:
        match = [c for c in carried if c == name or c.split("@")[0] == name.split("@")[0]]
        names += [m for m in match if m not in names] or [name]
    return names + [c for c in carried if c not in names]


def _set_rows(rows: list[dict], name: str) -> list[dict]:
    return [r for r in rows if r.get("prompt_set") == name]


def _episode_key(r: dict) -> tuple:
    return (str(r["episode_id"]), str(r["scene_id"]), r["vlm"], r["method"])


def against_first(groups: dict[str, list[dict]], key: str, episode_key,
                  cluster=None) -> dict[str, dict]:
    """{name: stats.paired_difference(first group, group)} of metric ``key`` for every group
    after the first (in ``groups``' order), on the episodes both ran, matched by
    ``episode_key(row)``; groups that share none are left out. With ``cluster(row)`` (a
    house label) the intervals are stats.cluster_paired_difference's, over those clusters."""
    by = {n: {episode_key(r): r for r in g} for n, g in groups.items()}
    first, *rest = by
    out = {}
    for name in rest:
        shared = sorted(set(by[first]) & set(by[name]))
        if not shared:
            continue
        a = [float(by[first][k][key]) for k in shared]
        b = [float(by[name][k][key]) for k in shared]
        out[name] = (stats.paired_difference(a, b) if cluster is None else
                     stats.cluster_paired_difference(a, b, [cluster(by[first][k])
                                                            for k in shared]))
    return out


def paired_differences(rows: list[dict], names: list[str], key: str) -> dict[str, dict]:
    """{set: stats.paired_difference(first set, set)} of metric ``key`` for every set after the
    first, on the episodes both ran (matched by episode_id, scene_id, vlm, method)."""
    return against_first({n: _set_rows(rows, n) for n in names}, key, _episode_key)


def _variant_pairs(rows: list[dict], cluster=None):
    """(split, "variant - first", metric label, paired difference) for SR and SPL of every
    variant after its split's first, on the episodes both ran (matched by episode_id and
    scene_id), sweep points and prompt sets left out; ``cluster`` as in ``against_first``."""
    plain = [r for r in rows if not r["point"] and not r.get("prompt_set")]
    for (split,), g in group_rows(plain, "split").items():
        variants = list(dict.fromkeys(r["variant"] for r in g))
        groups = {v: [r for r in g if r["variant"] == v] for v in variants}
        for key, label, _ in METRICS[:2]:
            for name, d in against_first(groups, key, lambda r: (str(r["episode_id"]),
                                                                  str(r["scene_id"])),
                                         cluster).items():
                yield split, f"{name} - {variants[0]}", label, d


def variant_differences(rows: list[dict]) -> Table:
    """Per split, every variant minus the split's first (run folders in path order), SR
    and SPL paired over the episodes both ran (matched by episode_id and scene_id): what a
    detector, controller or method changes on the same episodes. Sweep points and prompt sets
    are left to their own sections."""
    body = [[split, name, label, d["n"], difference(d), d["wins"], d["losses"]]
            for split, name, label, d in _variant_pairs(rows)]
    return Table("paired_differences", ["split", "difference", "metric", "paired episodes",
                                        "mean", "wins", "losses"], body, intervals=("mean",))


def given_differences(study: dict, names: list[str], key: str) -> dict[str, dict]:
    """The paired differences prompts.json records for metric ``key`` ("success" also found
    as "sr"), by set; {} where it records none."""
    given = (study["config"] or {}).get("paired_differences") or {}
    out = {}
    for name in names[1:]:
        entry = given.get(name) or given.get(name.split("@")[0]) or {}
        d = entry.get(key) or (entry.get("sr") if key == "success" else None)
        if d:
            out[name] = d
    return out


def prompt_chart(study: dict, names: list[str]) -> plots.Figure:
    """SR and SPL (95% CI) per prompt set, one bar per method within a set."""
    from experiments.studies import plots
    methods = sorted({r["method"] for r in study["rows"]})
    panels = []
    for key, label, _ in METRICS[:2]:
        series = []
        for m in methods:
            cis = [metric_ci([r for r in _set_rows(study["rows"], n) if r["method"] == m], key)
                   for n in names]
            series.append(dict(label=m, y=[c[0] for c in cis], lo=[c[1] for c in cis],
                               hi=[c[2] for c in cis]))
        panels.append(plots.bar_chart(names, series, f"{label} per prompt set",
                                      f"{label} (95% CI)", xlabel="prompt set",
                                      ylim=(0.0, 1.0)))
    chart = plots.side_by_side(panels)
    return plots.stacked([chart, plots.legend_band(methods, chart.width)])


def prompt_tables(study: dict, names: list[str], name: str) -> tuple[Table, Table]:
    """Per-set SR/SPL with CIs (CSV ``name``), then each set minus the first (paired, per
    episode; CSV ``name``_differences)."""
    body = [[n, m, len(g), interval(g, "success"), interval(g, "spl")]
            for n in names
            for (m,), g in group_rows(_set_rows(study["rows"], n), "method").items()]
    diff_body = []
    for key, label, _ in METRICS[:2]:
        given = given_differences(study, names, key)
        diffs = given or paired_differences(study["rows"], names, key)
        source = "prompts.json" if given else "computed"
        for set_name, d in diffs.items():
            diff_body.append([f"{set_name} - {names[0]}", label, d["n"], difference(d),
                              d["wins"], d["losses"], source])
    return (Table(name, ["prompt set", "method", "episodes", "SR", "SPL"], body,
                  intervals=("SR", "SPL")),
            Table(f"{name}_differences", ["difference", "metric", "paired episodes", "mean",
                                          "wins", "losses", "source"], diff_body,
                  intervals=("mean",)))


# --- trajectories -----------------------------------------------------------------------------

def copy_trajectories(run: dict, out_dir: str, count: int) -> list[tuple[str, str, bool]]:
    """Copies the run's first ``count`` trajectories/*.png (by name), and the SVG beside each
    where there is one, into ``out_dir``; returns [(copied PNG's name, caption, SVG copied)],
    the caption from the row of the same index when present (episode_XXXX.png is row XXXX of
    results.jsonl)."""
    src = os.path.join(run["path"], "trajectories")
    names = sorted(f for f in os.listdir(src) if f.endswith(".png"))[:max(0, count)] \
        if os.path.isdir(src) else []
    out = []
    for name in names:
        dest = f"traj_{report.slug(run['label'])}_{name}"
        shutil.copyfile(os.path.join(src, name), os.path.join(out_dir, dest))
        svg = os.path.join(src, name[:-len(".png")] + ".svg")
        if os.path.isfile(svg):
            shutil.copyfile(svg, os.path.join(out_dir, dest[:-len(".png")] + ".svg"))
        caption = f"{run['label']}: {name}"
        index = name[len("episode_"):-len(".png")]
        if name.startswith("episode_") and index.isdigit() and int(index) < len(run["rows"]):
            r = run["rows"][int(index)]
            caption += (f" - {r['variant']}, goal {r.get('goal_text', r['object_category'])}, "
                        f"success {r['success']}, SPL {float(r['spl']):.2f} "
                        f"({r['failure_mode']})")
        out.append((dest, caption, os.path.isfile(svg)))
    return out


# --- the report -------------------------------------------------------------------------------

def _image(out_dir: str, name: str, fig: plots.Figure, alt: str) -> str:
    """Writes ``fig`` as ``name`` (PNG) and its SVG; returns report.md's lines for them."""
    fig.save(os.path.join(out_dir, name))
    return f"![{alt}]({name})\n\n{_svg_link(name)}"


def _svg_link(png: str) -> str:
    svg = png[:-len(".png")] + ".svg"
    return f"Vector: [{svg}]({svg})"


def _table(out_dir: str, table: Table, text: str | None = None) -> str:
    """Writes ``table`` as ``out_dir``/NAME.csv; returns report.md's lines: ``text`` (default
    the table in Markdown) and a link to the CSV."""
    table.write_csv(out_dir)
    text = table.markdown() if text is None else text
    return f"{text}\n\nCSV: [{table.name}.csv]({table.name}.csv)"


def write_report(dirs: list[str], out_dir: str, trajectories: int = TRAJECTORIES_PER_RUN) -> str:
    """Reads the runs under ``dirs`` and writes ``out_dir``/report.md with its PNGs beside it,
    each with its SVG, and every table of it as a CSV (``_table``). Returns report.md's path;
    UsageError for bad input."""
    runs = load_runs(dirs)
    studies = find_prompt_studies(dirs, runs)
    rows = [r for run in runs for r in run["rows"]]
    os.makedirs(out_dir, exist_ok=True)
    md = ["# OpenFrontier evaluation report", "",
          f"{len(rows)} episodes from {len(runs)} run folders. Intervals are 95%: Wilson's "
          f"score interval for SR, a percentile bootstrap over episodes "
          f"({stats.RESAMPLES:,} resamples, seed 0) for SPL, SoftSPL and DTG. A method label "
          "carries its agent setup (detector, controller, ... where not the default), prompt "
          "set and sweep point where the runs have them.", "",
          _table(out_dir, Table("runs", ["run folder", "episodes", "methods", "splits"],
                                [[run["label"], len(run["rows"]),
                                  ", ".join(sorted({r["method"] for r in run["rows"]})),
                                  ", ".join(sorted({r["split"] for r in run["rows"]}))]
                                 for run in runs])), "",
          "## 1. Success rate and SPL", "", _table(out_dir, paper_table(rows)), "",
          "### Detailed", "", _table(out_dir, detailed_table(rows)), ""]
    paired = variant_differences(rows)
    md += ["### Paired, on the same episodes", "",
           _table(out_dir, paired, None if paired.rows else
                  "_No two variants of a split share episodes._"), ""]
    by_house = house_differences(rows)
    md += ["### Clustered by house, at several step limits", "",
           "Episodes of one house are not independent: these intervals resample houses "
           f"(scene_id; {stats.RESAMPLES:,} resamples, seed 0), each the mean over all the "
           "episodes of the houses drawn. SR and SPL at a step limit L are read from the same "
           "rows: an episode counts as a success within L when it succeeded in at most L "
           "steps.", "", _table(out_dir, house_table(rows)), "",
           _table(out_dir, by_house, None if by_house.rows else
                  "_No two variants of a split share episodes._"), ""]
    counts = failure_counts(rows)
    md += ["## 2. Failure modes", "",
           "success: habitat success; max_steps: the step limit came; false_positive: STOP at "
           "a confirmed target that is no goal view point; stuck: the step limit came after "
           "moving < 1 m in 100 steps; no_frontiers: the manager ran out of frontiers.", "",
           _table(out_dir, failure_table(counts)), "",
           _image(out_dir, "failure_modes.png", failure_chart(counts), "failure modes"), "",
           "## 3. Per object category", ""]
    categories = category_table(rows)
    md += [_table(out_dir, categories, category_markdown(categories)), ""]
    md += ["## 4. Sweeps", ""]
    sweeps = [run for run in runs if run["sweep"] is not None
              or len({point_text(r["point"]) for r in run["rows"]}) > 1]
    for run in sweeps:
        grid = sweep_grid(run)
        md += [f"### {run['label']}", "",
               "Grid: " + "; ".join(f"{k} in {v}" for k, v in grid.items()), ""]
        for field, values in grid.items():
            if len(values) > 1:
                name = f"sweep_{report.slug(run['label'])}_{report.slug(field)}.png"
                md += [_image(out_dir, name, sweep_chart(run["rows"], field, values),
                              f"{field} sweep"), ""]
        table = sweep_point_table(run["rows"], f"sweep_{report.slug(run['label'])}")
        md += [_table(out_dir, table), ""]
    if not sweeps:
        md += ["_No sweep folders._", ""]
    md += ["## 5. Prompt study", ""]
    for study in studies:
        names = prompt_set_names(study)
        md += [f"### {study['label']}", ""]
        if not names or not study["rows"]:
            md += ["_No runs below prompts.json._", ""]
            continue
        per_set, diffs = prompt_tables(study, names, f"prompts_{report.slug(study['label'])}")
        md += [_image(out_dir, f"{per_set.name}.png", prompt_chart(study, names),
                      "prompt sets"), "", _table(out_dir, per_set), "",
               _table(out_dir, diffs, None if diffs.rows else
                      f"_No episodes shared with the first set ({names[0]}): no paired "
                      "differences._"), ""]
    if not studies:
        md += ["_No prompt-study folders._", ""]
    md += ["## 6. Trajectories", ""]
    for run in runs:
        for name, caption, svg in copy_trajectories(run, out_dir, trajectories):
            md += [f"![{caption}]({name})", "", f"_{caption}_" + (
                f" ({_svg_link(name)})" if svg else ""), ""]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(md))
    return path

