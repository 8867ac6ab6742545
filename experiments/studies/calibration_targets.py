"""The benchmark's calibration targets and the paper's claims, read from the calibration runs.

    python -m experiments.studies.calibration_targets docs/runs/calibration

reads ``DIR/<split>/`` (every method and reference agent side by side on the same episodes,
``scripts/calibration_runs.sh``), ``DIR/vlm_quality/`` (openfrontier over the VLM quality
q) and ``DIR/context/`` (goals with relations and their category-only twins), and writes
``DIR/targets.{md,csv}`` and ``DIR/claims.{md,csv}``: each target with the measured figure,
its 95% interval from a bootstrap over houses (episodes of one house are not independent) and
whether it holds; each claim of the paper with the figure measured here.
Differences between methods are paired on the same episodes.
"""
from __future__ import annotations

import argparse
import collections
import os

import numpy as np

from experiments.eval import report

from experiments.studies import paper_report, stats
from experiments.studies.tables import Interval, Table

SPLITS = ("hm3d-like", "mp3d-like", "ovon-like")
QUALITY = "perception.vlm_quality"
# (method, "<=" or ">=", bound): the SR targets on hm3d-like
SR_TARGETS = (("random_actions", "<=", 0.05), ("gt_path", ">=", 0.98),
              ("nearest_frontier", "<=", 0.55), ("exploration_only", "<=", 0.60),
              ("openfrontier", ">=", 0.70), ("oracle_vlm", ">=", 0.93))
GAP_MEAN, GAP_LOW, QUALITY_RISE = 0.20, 0.15, 0.25


def load(run_dir: str) -> list[dict]:
    """The rows of one run folder (results.jsonl or its .gz)."""
    return paper_report.read_rows(paper_report.results_path(run_dir))


def by_method(rows: list[dict]) -> dict[str, dict[tuple, dict]]:
    """{method: {(episode_id, scene_id): row}}."""
    out = collections.defaultdict(dict)
    for r in rows:
        out[r["method"]][(str(r["episode_id"]), str(r["scene_id"]))] = r
    return out


def success_rate(rows) -> Interval:
    """SR with its house-clustered interval."""
    rows = list(rows)
    return Interval(*stats.cluster_mean_ci([float(r["success"]) for r in rows],
                                           [str(r["scene_id"]) for r in rows]))


def paired(a: dict[tuple, dict], b: dict[tuple, dict], key: str = "success") -> dict:
    """b - a of metric ``key`` on the episodes both ran, clustered by house."""
    shared = sorted(set(a) & set(b))
    return stats.cluster_paired_difference([float(a[k][key]) for k in shared],
                                           [float(b[k][key]) for k in shared],
                                           [k[1] for k in shared])


def failure_shares(rows: list[dict]) -> dict[str, float]:
    """Each failure mode's share of the failures (report.FAILURE_MODES, success left out)."""
    failed = [r["failure_mode"] for r in rows if not r["success"]]
    return {m: failed.count(m) / max(len(failed), 1) for m in report.FAILURE_MODES[1:]}


def quality_curve(rows: list[dict]) -> list[tuple[float, Interval]]:
    """(q, openfrontier's SR) per sweep point, q rising."""
    groups = collections.defaultdict(list)
    for r in rows:
        groups[float(r["point"][QUALITY])].append(r)
    return [(q, success_rate(groups[q])) for q in sorted(groups)]


def _holds(value: float, op: str, bound: float) -> bool:
    return value <= bound if op == "<=" else value >= bound


def targets(hm3d: list[dict], quality: list[dict] | None) -> Table:
    """The hm3d-like targets: SR bounds per method, openfrontier's gap over nearest_frontier,
    SR's rise with q, and openfrontier's leading failure modes."""
    methods = by_method(hm3d)
    body = []
    for m, op, bound in SR_TARGETS:
        if m in methods:
            sr = success_rate(methods[m].values())
            body.append([f"{m} SR", sr, f"{op} {bound:.2f}", _holds(sr.value, op, bound)])
    if {"openfrontier", "nearest_frontier"} <= set(methods):
        d = paired(methods["nearest_frontier"], methods["openfrontier"])
        gap = Interval(d["mean"], d["low"], d["high"])
        body.append(["openfrontier - nearest_frontier SR (paired)", gap,
                     f">= {GAP_MEAN:.2f}, low >= {GAP_LOW:.2f}",
                     d["mean"] >= GAP_MEAN and d["low"] >= GAP_LOW])
    if quality:
        curve = quality_curve(quality)
        srs = [sr.value for _, sr in curve]
        rise = srs[-1] - srs[0]
        steady = all(b >= a for a, b in zip(srs, srs[1:]))
        text = ", ".join(f"q={q:g}: {sr.value:.3f}" for q, sr in curve)
        body.append([f"SR rise from q={curve[0][0]:g} to q={curve[-1][0]:g} ({text})",
                     Interval(rise, np.nan, np.nan), f">= {QUALITY_RISE:.2f}, no drop",
                     rise >= QUALITY_RISE and steady])
    if "openfrontier" in methods:
        shares = failure_shares(list(methods["openfrontier"].values()))
        lead = sorted(shares, key=shares.get, reverse=True)[:2]
        text = ", ".join(f"{m} {shares[m]:.2f}" for m in sorted(shares, key=shares.get,
                                                                   reverse=True))
        body.append([f"openfrontier's failures led by ({text})", None,
                     "false_positive and max_steps", set(lead) == {"false_positive",
                                                                   "max_steps"}])
    return Table("targets", ["target", "measured (95% CI over houses)", "goal", "holds"], body,
                 intervals=("measured (95% CI over houses)",))


def told(rows: list[dict], method: str, how: str) -> dict[tuple, dict]:
    """``method``'s rows of a --context-twins run told the goal (``how`` "goal") or only its
    category ("category"), by (episode_id, scene_id): an original and its twin share a key."""
    return {(str(r["episode_id"]), str(r["scene_id"])): r for r in rows
            if r["method"] == method and r.get("told") == how}


def claims(splits: dict[str, list[dict]], quality: list[dict] | None,
           context: list[dict] | None = None) -> Table:
    """The paper's claims against the figures measured here, per split where the runs exist;
    ``context``: a --context-twins run's rows (hm3d-like)."""
    body = []
    for split, rows in splits.items():
        methods = by_method(rows)
        if {"openfrontier", "exploration_only"} <= set(methods):
            d = paired(methods["exploration_only"], methods["openfrontier"])
            body.append(["VLM-weighted frontiers beat exploration only", split,
                         "openfrontier - exploration_only SR, paired",
                         Interval(d["mean"], d["low"], d["high"])])
        if "openfrontier" in methods:
            shares = failure_shares(list(methods["openfrontier"].values()))
            body.append(["failures led by false positives and the step limit", split,
                         "openfrontier: false_positive share of failures",
                         Interval(shares["false_positive"], np.nan, np.nan)])
            body.append(["failures led by false positives and the step limit", split,
                         "openfrontier: max_steps share of failures",
                         Interval(shares["max_steps"], np.nan, np.nan)])
    if quality:
        points = collections.defaultdict(dict)
        for r in quality:
            points[float(r["point"][QUALITY])][(str(r["episode_id"]), str(r["scene_id"]))] = r
        qs = sorted(points)
        if len(qs) >= 2:
            d = paired(points[qs[-2]], points[qs[-1]])
            body.append(["SR moves little across VLMs (<= 3 points over four backbones)",
                         "hm3d-like", f"SR at q={qs[-1]:g} minus q={qs[-2]:g}, paired",
                         Interval(d["mean"], d["low"], d["high"])])
    for method in sorted({r["method"] for r in context or []}):
        d = paired(told(context, method, "category"), told(context, method, "goal"))
        body.append(["context goals change the route", "hm3d-like",
                     f"{method}: SR told the goal with its relation minus told only its "
                     f"category (same episodes and instances, paired, n={d['n']})",
                     Interval(d["mean"], d["low"], d["high"])])
    methods = {r["method"] for r in context or []}
    if {"openfrontier", "exploration_only"} <= methods:
        # What the frontier scores add to the context's gain, beyond verification's (which
        # exploration_only, whose scores are constant, has too): a difference of the paired
        # differences on the episodes all four runs share.
        runs = [told(context, m, how) for m in ("exploration_only", "openfrontier")
                for how in ("category", "goal")]
        shared = sorted(set.intersection(*(set(r) for r in runs)))
        gain = [[float(g[k]["success"]) - float(c[k]["success"]) for k in shared]
                for c, g in (runs[:2], runs[2:])]
        d = stats.cluster_paired_difference(*gain, [k[1] for k in shared])
        body.append(["context goals change the route", "hm3d-like",
                     "the frontier scores' share: openfrontier's gain from the relation minus "
                     f"exploration_only's (paired, n={d['n']})",
                     Interval(d["mean"], d["low"], d["high"])])
    return Table("claims", ["claim", "split", "figure", "measured (95% CI over houses)"], body,
                 intervals=("measured (95% CI over houses)",))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="the calibration folder (docs/runs/calibration)")
    args = ap.parse_args(argv)
    splits = {s: load(os.path.join(args.dir, s)) for s in SPLITS
              if os.path.isdir(os.path.join(args.dir, s))}
    qdirs = paper_report.find_run_dirs([os.path.join(args.dir, "vlm_quality")]) if os.path.isdir(
        os.path.join(args.dir, "vlm_quality")) else []
    quality = [r for d in qdirs for r in load(d)] or None
    context = (load(os.path.join(args.dir, "context"))
               if os.path.isdir(os.path.join(args.dir, "context")) else None)
    for table in ([targets(splits["hm3d-like"], quality)] if "hm3d-like" in splits else []) + [
            claims(splits, quality, context)]:
        table.write_csv(args.dir)
        md = table.markdown()
        with open(os.path.join(args.dir, f"{table.name}.md"), "w") as f:
            f.write(md + "\n")
        print(md, "\n")


if __name__ == "__main__":
    main()
