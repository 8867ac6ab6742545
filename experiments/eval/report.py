"""Per-episode records, the run summary and the closing table (host side, plain Python)."""
from __future__ import annotations

import collections
import json
import os

import numpy as np

from experiments.studies.tables import Table

# The label suffix of the twins of a --context-twins run (the episodes told only the goal's
# category): their own tables and report variants, never pooled with the benchmark's episodes.
TOLD_CATEGORY = " [told the category]"

FAILURE_MODES = ("success", "max_steps", "false_positive", "stuck", "no_frontiers")
STUCK_WINDOW = 100  # steps: a timed-out agent that moved less than STUCK_RADIUS in them is stuck
STUCK_RADIUS = 1.0  # m


def failure_mode(success: bool, called_stop: bool, has_target: bool, no_frontiers: bool,
                 poses: np.ndarray) -> str:
    """Why an episode ended, one of FAILURE_MODES.

    - success: habitat success.
    - no_frontiers: the manager ran out of frontiers after its emergency rotations.
    - false_positive: STOP at a target the VLM confirmed, but not a goal view point.
    - stuck: the step limit came while the agent had moved < 1 m in its last 100 steps.
    - max_steps: the step limit came otherwise.
    """
    if success:
        return "success"
    if no_frontiers:
        return "no_frontiers"
    if called_stop:
        return "false_positive" if has_target else "no_frontiers"
    window = poses[-STUCK_WINDOW - 1:, :2]
    if len(window) > STUCK_WINDOW and np.linalg.norm(window[-1] - window[0]) < STUCK_RADIUS:
        return "stuck"
    return "max_steps"


def summarize(records: list[dict], wall_seconds: float, agent_steps: int, device: str,
              excluded: int) -> dict:
    """The run's summary.json content."""
    def mean(key, rows):
        return float(np.mean([r[key] for r in rows])) if rows else float("nan")

    by_cat = collections.defaultdict(list)
    for r in records:
        by_cat[r["object_category"]].append(r)
    modes = collections.Counter(r["failure_mode"] for r in records)
    return {
        "episodes": len(records),
        "excluded_infeasible": excluded,
        "success_rate": mean("success", records),
        "spl": mean("spl", records),
        "soft_spl": mean("soft_spl", records),
        "distance_to_goal": mean("distance_to_goal", records),
        "paper_success_rate": mean("paper_success", records),
        "per_category": {c: {"episodes": len(rows), "success_rate": mean("success", rows),
                             "spl": mean("spl", rows), "soft_spl": mean("soft_spl", rows),
                             "distance_to_goal": mean("distance_to_goal", rows)}
                         for c, rows in sorted(by_cat.items())},
        "failure_modes": {m: modes.get(m, 0) for m in FAILURE_MODES},
        "vlm_queries": int(sum(r["vlm_queries"] for r in records)),
        # the map controller's cost: its distance-field sweeps per agent step
        "planner_sweeps_per_step": (sum(r.get("planner_sweeps", 0) for r in records)
                                    / max(sum(r["num_steps"] for r in records), 1)),
        "wall_seconds": wall_seconds,
        "agent_steps": agent_steps,
        "agent_steps_per_second": agent_steps / wall_seconds if wall_seconds > 0 else 0.0,
        "device": device,
    }


def metric_rows(summary: dict) -> list[list]:
    """The closing table's rows: [name ("all", then each category), episodes, SR, SPL,
    SoftSPL, DTG (m)]."""
    groups = [("all", summary)] + list(summary["per_category"].items())
    return [[name, s["episodes"], s["success_rate"], s["spl"], s["soft_spl"],
             s["distance_to_goal"]] for name, s in groups]


def table(summary: dict) -> str:
    """The closing table: overall, per category, failure modes."""
    lines = [f"{'':14s} {'episodes':>8s} {'SR':>6s} {'SPL':>6s} {'SoftSPL':>7s} {'DTG':>6s}"]
    for name, n, sr, spl, soft_spl, dtg in metric_rows(summary):
        lines.append(f"{name:14s} {n:8d} {sr:6.3f} {spl:6.3f} {soft_spl:7.3f} {dtg:6.2f}")
    lines.append("failure modes: " + ", ".join(f"{m} {n}" for m, n in
                                               summary["failure_modes"].items()))
    lines.append(f"paper-variant SR {summary['paper_success_rate']:.3f}; "
                 f"{summary['excluded_infeasible']} infeasible episodes excluded; "
                 f"{summary['agent_steps_per_second']:.0f} agent-steps/s on "
                 f"{summary['device']} ({summary['wall_seconds']:.1f} s)")
    return "\n".join(lines)


def write_tables(out_dir: str, parts: dict[str, dict]) -> None:
    """The closing tables of every method (``parts``: {method label: its summary}) as CSV in
    the run folder: metrics.csv (method, category ("all" first), episodes, SR, SPL, SoftSPL,
    DTG in m) and failure_modes.csv (method, episodes of each of FAILURE_MODES)."""
    Table("metrics", ["method", "category", "episodes", "SR", "SPL", "SoftSPL", "DTG (m)"],
          [[label, *row] for label, s in parts.items() for row in metric_rows(s)]
          ).write_csv(out_dir)
    Table("failure_modes", ["method", *FAILURE_MODES],
          [[label, *(s["failure_modes"][m] for m in FAILURE_MODES)] for label, s in parts.items()]
          ).write_csv(out_dir)


def append_jsonl(path, records: list[dict]):
    """Appends one line per record and forces them to disk before returning, so that a killed
    run keeps every episode it reported (a write torn by the kill is cut back on resume)."""
    with open(path, "a") as f:
        f.write("".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
        f.flush()
        os.fsync(f.fileno())


def cut_torn(path) -> list[bytes]:
    """Resuming: cuts a last line torn by a kill off the file in place (the rows kept are never
    rewritten, so a kill now loses nothing); returns the whole lines, [] for a missing file."""
    if not os.path.exists(path):
        return []
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")[:-1]  # the last piece is empty or a line torn by a kill
    os.truncate(path, sum(len(line) + 1 for line in lines))
    return lines


def row_indices(lines: list[bytes]) -> list[int]:
    """The run-level episode index of each results.jsonl line."""
    return [json.loads(line)["index"] for line in lines]


def write_in_order(path, lines: list[bytes], total: int) -> None:
    """Writes results.jsonl in episode order from its ``total`` rows in any order (each row
    names its ``index``), replacing ``path`` whole (a kill leaves the old file or the new).
    RuntimeError unless the rows are episodes 0..total-1, each once."""
    order = row_indices(lines)
    if sorted(order) != list(range(total)):
        missing = sorted(set(range(total)) - set(order))
        raise RuntimeError(f"{path}: rows of episodes 0..{total - 1} expected; "
                           f"{len(order)} rows, missing {missing[:8]}")
    ranked = sorted(zip(order, lines))
    with open(path + ".tmp", "wb") as f:
        f.write(b"".join(line + b"\n" for _, line in ranked))
        f.flush()
        os.fsync(f.fileno())
    os.replace(path + ".tmp", path)


def read_jsonl(path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f]


def slug(text: str) -> str:
    """``text`` as a file-name part: letters, digits, '-', '_' and '.'; others become '_'."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text).strip("_") or "run"
