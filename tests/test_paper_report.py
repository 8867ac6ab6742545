"""`ofjax report` on hand-written run folders (no JAX, no simulation): the paper table's SR and
its Wilson bounds against stats.proportion_ci on the rows, failure counts, sweep charts that
cv2 reads back at their documented size, prompt-study paired differences against
stats.paired_difference, trajectory copies, determinism, and bad DIRs as one-line errors.
Every table (the report's, a run's closing table, a sweep's and a prompt study's) has a CSV
whose numbers are the table's, and every chart an SVG holding its series, points and bars."""
from __future__ import annotations

import csv
import gzip
import json
import os
import re
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from experiments import cli

from experiments.eval import report, sweep

from experiments.studies import paper_report, plots, prompt_study, stats
from experiments.cli import UsageError

CATEGORIES = ("chair", "bed", "plant")
CI = r"(-?\d\.\d{3}) \[(-?\d\.\d{3}), (-?\d\.\d{3})\]"


def make_rows(successes, vlm="semantic", modes=None, **extra) -> list[dict]:
    """One row per 0/1 in ``successes``: SPL 0.5 on a success, failures in ``modes`` cycled."""
    modes = modes or ("max_steps", "stuck", "false_positive", "no_frontiers")
    rows, k = [], 0
    for i, s in enumerate(successes):
        mode = "success" if s else modes[k % len(modes)]
        k += 0 if s else 1
        rows.append(dict(episode_id=str(i), scene_id=f"house-{i % 3}",
                         object_category=CATEGORIES[i % 3], goal_text=CATEGORIES[i % 3],
                         relation="", geodesic_distance=4.0, success=int(s),
                         spl=0.5 * s + 0.01 * i, soft_spl=0.3 + 0.02 * i,
                         distance_to_goal=0.0 if s else 2.0 + 0.1 * i, path_length=6.0,
                         num_steps=100, paper_success=int(s), collisions=0, vlm_queries=3,
                         failure_mode=mode, vlm=vlm, **extra))
    return rows


def write_run(path, rows, split="hm3d-like", sweep=None, pictures=2, torn=False, **run):
    """A run folder as runner.run leaves it (config, results, summary, trajectory PNGs);
    ``run``: more fields of config.json's run section."""
    os.makedirs(os.path.join(path, "trajectories"), exist_ok=True)
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump({"run": {"split": split, "vlm": [rows[0]["vlm"]], **run}, "loop": {},
                   "manager_params": {}}, f)
    report.append_jsonl(os.path.join(path, "results.jsonl"), rows)
    if torn:  # a write cut by a kill: no newline
        with open(os.path.join(path, "results.jsonl"), "a") as f:
            f.write('{"episode_id": "9')
    with open(os.path.join(path, "summary.json"), "w") as f:
        json.dump(report.summarize(rows, 1.0, 1, "cpu", 0), f)
    if sweep is not None:
        with open(os.path.join(path, "sweep.json"), "w") as f:
            json.dump(sweep, f)
    for i in range(pictures):
        fig = plots.Figure(40, 30)
        fig.rect((0, 0), (39, 29), (40 * i,) * 3)
        fig.save(os.path.join(path, "trajectories", f"episode_{i:04d}.png"))


def table_cells(md: str, first: str) -> list[str]:
    """The cells of the first Markdown table row whose first cell is ``first``."""
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] == first:
            return cells
    raise AssertionError(f"no table row {first!r}")


def parse_ci(cell: str) -> tuple[float, float, float]:
    m = re.fullmatch(CI, cell)
    assert m, cell
    return tuple(float(v) for v in m.groups())


def rounded(ci) -> tuple[float, float, float]:
    return tuple(round(v, 3) for v in ci)


HM3D = [1, 0, 1, 1, 0, 0, 1, 0, 1, 1]  # 6 / 10
MP3D = [0, 0, 1, 0, 0, 0, 1, 0]  # 2 / 8


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    # hm3d: split only in config.json (the fallback); mp3d: rows carry split and method
    write_run(root / "hm3d", make_rows(HM3D), split="hm3d-like", torn=True)
    write_run(root / "mp3d", make_rows(MP3D, split="mp3d-like", method="openfrontier"),
              split="hm3d-like")
    grid = {"manager.tau_merge": [1.2, 1.8, 2.4], "manager.k": [1, 2], "loop.fixed": [5]}
    sweep_rows = []
    for a, tau in enumerate(grid["manager.tau_merge"]):
        for b, k in enumerate(grid["manager.k"]):
            pattern = [(i + a + b) % 3 != 0 for i in range(6)]
            sweep_rows += make_rows(pattern, point={"manager.tau_merge": tau, "manager.k": k,
                                                    "loop.fixed": 5})
    write_run(root / "sweep", sweep_rows, sweep={"grid": grid, "timing": {}})
    study = root / "prompts"
    os.makedirs(study)
    with open(study / "prompts.json", "w") as f:
        json.dump({"prompt_sets": ["paper", "rephrased", "no_reasons"]}, f)
    write_run(study / "paper", make_rows([1, 1, 0, 1, 0, 1], vlm="openai",
                                         prompt_set="paper@v1"))
    write_run(study / "rephrased", make_rows([0, 1, 0, 0, 0, 1], vlm="openai",
                                             prompt_set="rephrased@v1"))
    write_run(study / "no_reasons", make_rows([1, 1, 1, 1, 0, 1, 1], vlm="openai",
                                              prompt_set="no_reasons@v1"))
    out = root / "report"
    assert cli.main(["report", str(root), "--out", str(out)]) == 0
    return root, out, (out / "report.md").read_text()


def test_paper_table_sr_and_ci_equal_stats_on_the_rows(runs):
    _, _, md = runs
    header = table_cells(md, "method")
    assert header[1:5] == ["hm3d-like SR", "hm3d-like SPL", "mp3d-like SR", "mp3d-like SPL"]
    cells = table_cells(md, "openfrontier")
    assert parse_ci(cells[1]) == rounded(stats.proportion_ci(HM3D))
    assert parse_ci(cells[3]) == rounded(stats.proportion_ci(MP3D))
    spl = [r["spl"] for r in make_rows(HM3D)]
    assert parse_ci(cells[2]) == rounded(stats.mean_ci(spl))
    # the torn last line of hm3d/results.jsonl is left out: 10 episodes, not 11
    assert "| hm3d | 10 |" in md


def test_failure_counts_per_method_and_split(runs):
    root, out, md = runs
    rows = paper_report.load_runs([str(root / "hm3d")])[0]["rows"]
    counts = paper_report.failure_counts(rows)
    expect = {"success": 6, "max_steps": 1, "stuck": 1, "false_positive": 1, "no_frontiers": 1}
    assert counts == {("openfrontier", "hm3d-like"): expect}
    line = [ln for ln in md.splitlines() if ln.startswith("| openfrontier | hm3d-like | 10 |")]
    assert len(line) == 2  # the detailed table and the failure table
    assert "| 6 (60.0%) | 1 (10.0%) | 1 (10.0%) | 1 (10.0%) | 1 (10.0%) |" in line[1]
    img = cv2.imread(str(out / "failure_modes.png"))
    assert img is not None and img.shape[1] == 2 * plots.CHART_SIZE[0]


def test_sweep_yields_readable_charts_of_the_documented_size(runs):
    _, out, md = runs
    w, h = plots.CHART_SIZE
    for field in ("manager.tau_merge", "manager.k"):
        name = f"sweep_sweep_{field}.png"
        assert f"]({name})" in md
        img = cv2.imread(str(out / name))
        # two panels (SR, SPL) side by side, a one-line legend (2 or 3 lines) under them
        assert img.shape == (h + plots.LEGEND_ROW + 6, 2 * w, 3)
        assert img.min() < 50  # ink: text, frame, lines
    assert "sweep_sweep_loop.fixed.png" not in md  # a one-value field gets no chart
    cells = table_cells(md, "loop.fixed=5, manager.k=1, manager.tau_merge=1.2")
    assert cells[3] == "6"
    # in the method tables a sweep row is named by the fields that vary (loop.fixed does not)
    pattern = [i % 3 != 0 for i in range(6)]  # tau 1.2, k 1
    cells = table_cells(md, "openfrontier [manager.k=1, manager.tau_merge=1.2]")
    assert parse_ci(cells[1]) == rounded(stats.proportion_ci(pattern))


def test_sweep_series_points_equal_stats(runs):
    root, _, _ = runs
    run = paper_report.load_runs([str(root / "sweep")])[0]
    series, ticks = paper_report.sweep_series(run["rows"], "manager.tau_merge",
                                              [1.2, 1.8, 2.4], "success")
    assert ticks is None and [s["label"] for s in series] == [
        "openfrontier | loop.fixed=5, manager.k=1", "openfrontier | loop.fixed=5, manager.k=2"]
    for b, s in enumerate(series):
        assert s["x"] == [1.2, 1.8, 2.4]
        for a in range(3):
            pattern = [(i + a + b) % 3 != 0 for i in range(6)]
            assert (s["y"][a], s["lo"][a], s["hi"][a]) == stats.proportion_ci(pattern)


def test_prompt_study_paired_differences_equal_stats(runs):
    _, out, md = runs
    assert (out / "prompts_prompts.png").exists()
    base = make_rows([1, 1, 0, 1, 0, 1], vlm="openai")
    for name, pattern in (("rephrased@v1", [0, 1, 0, 0, 0, 1]),
                          ("no_reasons@v1", [1, 1, 1, 1, 0, 1, 1])):
        other = make_rows(pattern, vlm="openai")[:6]  # matched on the 6 shared episodes
        for key, label in (("success", "SR"), ("spl", "SPL")):
            d = stats.paired_difference([r[key] for r in base], [r[key] for r in other])
            row = [ln for ln in md.splitlines()
                   if ln.startswith(f"| {name} - paper@v1 | {label} |")]
            cells = [c.strip() for c in row[0].strip("|").split("|")]
            assert cells[2] == str(d["n"]) == "6"
            assert parse_ci(cells[3]) == rounded((d["mean"], d["low"], d["high"]))
            assert cells[4:] == [str(d["wins"]), str(d["losses"]), "computed"]
    # prompts.json's order, not alphabetical
    assert md.index("| paper@v1 | vlm:openai |") < md.index("| rephrased@v1 | vlm:openai |") \
        < md.index("| no_reasons@v1 | vlm:openai |")


def test_detectors_are_variants_with_paired_differences(tmp_path):
    """Runs that differ only in config.json's detector are two variants (never pooled), and
    the second minus the first on their shared episodes equals stats.paired_difference."""
    geo, learned = make_rows(HM3D), make_rows([1, 1, 0, 1, 0, 0, 1, 1, 1, 0, 1])
    write_run(tmp_path / "geometric", geo, frontiers="geometric", controller="map")
    write_run(tmp_path / "learned", learned, frontiers="learned", controller="map")
    out = tmp_path / "report"
    assert cli.main(["report", str(tmp_path / "geometric"), str(tmp_path / "learned"),
                     "--out", str(out)]) == 0
    md = (out / "report.md").read_text()
    sr = stats.proportion_ci([r["success"] for r in learned])
    assert rounded(parse_ci(table_cells(md, "openfrontier [frontiers=learned]")[1])) == \
        rounded(sr)
    assert parse_ci(table_cells(md, "openfrontier")[1])[0] == 0.6
    for key, label in (("success", "SR"), ("spl", "SPL")):
        d = stats.paired_difference([r[key] for r in geo], [r[key] for r in learned[:10]])
        row = [ln for ln in md.splitlines() if ln.startswith(
            f"| hm3d-like | openfrontier [frontiers=learned] - openfrontier | {label} |")]
        cells = [c.strip() for c in row[0].strip("|").split("|")]
        assert cells[3] == str(d["n"]) == "10"
        assert parse_ci(cells[4]) == rounded((d["mean"], d["low"], d["high"]))
        assert cells[5:] == [str(d["wins"]), str(d["losses"])]


def test_one_method_over_several_vlms_is_one_variant_per_vlm(tmp_path):
    """A sweep over run.vlm leaves one method's rows from several backends in one run folder:
    each backend is its own variant (never pooled), with its own SR."""
    point = {"perception.seg_false": 0.0}
    oracle = make_rows([1, 1, 1, 1, 0, 1], vlm="oracle", method="openfrontier", point=point)
    constant = make_rows([1, 0, 0, 1, 0, 0], vlm="constant", method="openfrontier",
                         point=point)
    write_run(tmp_path / "sweep", oracle + constant)
    md = open(paper_report.write_report([str(tmp_path / "sweep")], str(tmp_path / "r"))).read()
    for rows, vlm in ((oracle, "oracle"), (constant, "constant")):
        sr = stats.proportion_ci([r["success"] for r in rows])
        cells = table_cells(md, f"openfrontier [vlm={vlm}] [perception.seg_false=0.0]")
        assert rounded(parse_ci(cells[1])) == rounded(sr)


def test_prompt_differences_recorded_in_prompts_json_are_used(tmp_path):
    study = tmp_path / "study"
    os.makedirs(study)
    given = dict(n=6, mean=-0.25, low=-0.5, high=0.0, wins=0, losses=2)
    with open(study / "prompts.json", "w") as f:
        json.dump({"prompt_sets": [{"name": "paper"}, {"name": "rephrased"}],
                   "paired_differences": {"rephrased": {"success": given}}}, f)
    write_run(study / "a", make_rows([1, 1, 0, 1], vlm="openai", prompt_set="paper@v1"))
    write_run(study / "b", make_rows([1, 0, 0, 1], vlm="openai", prompt_set="rephrased@v1"))
    md = open(paper_report.write_report([str(study)], str(tmp_path / "r"))).read()
    sr = table_cells(md, "rephrased@v1 - paper@v1")
    assert sr[1:] == ["SR", "6", "-0.250 [-0.500, 0.000]", "0", "2", "prompts.json"]
    assert "| SPL | 4 |" in md and md.count("computed") == 1  # SPL is not given: computed


def test_trajectories_are_copied_and_embedded(runs):
    _, out, md = runs
    for name in ("traj_hm3d_episode_0000.png", "traj_prompts_paper_episode_0001.png"):
        assert f"]({name})" in md
        assert cv2.imread(str(out / name)).shape == (30, 40, 3)
    assert "hm3d: episode_0001.png - openfrontier, goal bed, success 0" in md


def test_report_is_deterministic(runs, tmp_path):
    root, out, md = runs
    again = paper_report.write_report([str(root)], str(tmp_path / "again"))
    assert open(again).read() == md
    for name in os.listdir(out):
        assert (tmp_path / "again" / name).read_bytes() == (out / name).read_bytes(), name


def test_bad_dirs_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(UsageError, match="no such folder"):
        paper_report.write_report([str(tmp_path / "missing")], str(tmp_path / "r"))
    os.makedirs(tmp_path / "empty" / "sub")
    assert cli.main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no results.jsonl" in err and "Traceback" not in err
    bad = tmp_path / "bad"
    os.makedirs(bad)
    (bad / "results.jsonl").write_text('{"episode_id": "0"}\n')
    with pytest.raises(UsageError, match="row 1 lacks"):
        paper_report.write_report([str(bad)], str(tmp_path / "r"))
    assert not (tmp_path / "r").exists()  # nothing written before the input is checked


def test_parser_pattern_matches_cli():
    import argparse
    parser = argparse.ArgumentParser()
    paper_report.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["report", "a", "b", "--out", "r"])
    assert (args.dirs, args.out, args.trajectories) == (["a", "b"], "r", 3)


def test_the_report_goes_to_the_first_dirs_report_folder_by_default(tmp_path, capsys):
    for name, successes in (("a", [1, 0, 1]), ("b", [0, 1])):
        write_run(tmp_path / name, make_rows(successes))
    argv = ["report", str(tmp_path / "a"), str(tmp_path / "b")]
    assert cli.main(argv) == 0
    path = tmp_path / "a" / "report" / "report.md"
    assert capsys.readouterr().out.strip() == str(path)
    md = path.read_text()
    assert "| a | 3 |" in md and "| b | 2 |" in md and not (tmp_path / "b" / "report").exists()
    assert cli.main(argv) == 0  # the report folder inside a DIR is not taken for a run
    assert path.read_text() == md


# --- CSV beside every table, SVG beside every chart -------------------------------------------

SHARE = r"(\d+) \((\d+\.\d)%\)"


def read_csv(path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [dict(zip(rows[0], r)) for r in rows[1:]]


def md_tables_before_links(md: str) -> dict[str, list[tuple[list[str], list[list[str]]]]]:
    """{CSV file: the Markdown tables (header, rows) since the previous CSV link}; a table under
    a bold "**label**" line gets the label as a first "method" cell (categories.csv's column)."""
    out, tables, label, table = {}, [], None, None
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if table is None:
                table = (["method"] + cells if label else cells, [])
                tables.append(table)
            elif not cells[0].startswith(":---"):
                table[1].append([label] + cells if label else cells)
            continue
        table = None
        if re.fullmatch(r"\*\*.+\*\*", line):
            label = line[2:-2]
        m = re.fullmatch(r"CSV: \[(.+\.csv)\]\(\1\)", line)
        if m:
            out[m.group(1)], tables, label = tables, [], None
    return out


def check_cell(cell: str, column: str, csv_row: dict) -> None:
    """A Markdown cell equals its CSV columns: an interval to its shown decimals, a share's
    count and percent, anything else as text ("-" an empty CSV cell)."""
    if f"{column} low" in csv_row:
        values = [csv_row[column], csv_row[f"{column} low"], csv_row[f"{column} high"]]
        if cell == "-":
            assert values == ["", "", ""], (column, values)
            return
        m = re.fullmatch(r"(-?\d+\.(\d+)) \[(-?\d+\.\d+), (-?\d+\.\d+)\]", cell)
        assert m, (column, cell)
        digits = len(m.group(2))
        assert [f"{float(v):.{digits}f}" for v in values] == \
            [m.group(1), m.group(3), m.group(4)], (column, cell, values)
    elif f"{column} share" in csv_row:
        m = re.fullmatch(SHARE, cell)
        assert m, (column, cell)
        assert csv_row[column] == m.group(1)
        assert f"{100 * float(csv_row[f'{column} share']):.1f}" == m.group(2)
    else:
        assert csv_row[column] == ("" if cell == "-" else cell), (column, cell, csv_row)


def test_every_report_table_has_a_csv_with_its_numbers(runs):
    _, out, md = runs
    linked = md_tables_before_links(md)
    names = {"runs.csv", "sr_spl.csv", "detailed.csv", "paired_differences.csv",
             "sr_spl_by_house.csv", "paired_by_house.csv", "failure_modes.csv", "categories.csv",
             "sweep_sweep.csv", "prompts_prompts.csv", "prompts_prompts_differences.csv"}
    assert set(linked) == names and names <= set(os.listdir(out))
    compared = 0
    for name, tables in linked.items():
        header, rows = read_csv(out / name)
        md_rows = [(h, r) for h, body in tables for r in body]
        assert len(md_rows) == len(rows), name  # each Markdown row is one CSV row, in order
        for (md_header, cells), csv_row in zip(md_rows, rows):
            assert [c for c in header if c in md_header] == md_header, name
            for column, cell in zip(md_header, cells):
                check_cell(cell, column, csv_row)
                compared += 1
    assert compared > 500
    # the paired-differences table of these runs is a note in report.md, a header-only CSV
    assert read_csv(out / "paired_differences.csv") == (
        ["split", "difference", "metric", "paired episodes", "mean", "mean low", "mean high",
         "wins", "losses"], [])
    # CSV floats at full precision: the SR of hm3d is 6/10, its Wilson bound unrounded
    _, sr = read_csv(out / "sr_spl.csv")
    lo = stats.proportion_ci(HM3D)[1]
    assert float(sr[0]["hm3d-like SR low"]) == lo and round(lo, 3) != lo


def svg(path) -> ET.Element:
    root = ET.parse(path).getroot()  # well-formed XML, or ParseError
    assert root.tag == "{http://www.w3.org/2000/svg}svg"
    return root


def elements(root, tag: str, kind: str) -> list[ET.Element]:
    return [e for e in root.iter(f"{{http://www.w3.org/2000/svg}}{tag}")
            if e.get("class") == kind]


def test_every_chart_has_an_svg_with_its_series(runs):
    _, out, md = runs
    for png in re.findall(r"\]\(([^)]+\.png)\)", md):
        root = svg(out / (png[:-4] + ".svg"))
        assert f"Vector: [{png[:-4]}.svg]" in md or png.startswith("traj_")
        img = cv2.imread(str(out / png))
        assert (int(root.get("width")), int(root.get("height"))) == (img.shape[1], img.shape[0])
    # sweep of tau (3 values) for k = 1, 2: a series per k in each of the SR and SPL panels
    root = svg(out / "sweep_sweep_manager.tau_merge.svg")
    series = elements(root, "g", "series")
    assert [g.get("data-label") for g in series] == 2 * ["openfrontier | loop.fixed=5, "
                                                         "manager.k=1", "openfrontier | "
                                                         "loop.fixed=5, manager.k=2"]
    assert [len(elements(g, "circle", "point")) for g in series] == [3, 3, 3, 3]
    # three prompt sets, one method: a bar per set in each panel
    root = svg(out / "prompts_prompts.svg")
    assert [len(elements(g, "rect", "bar")) for g in elements(root, "g", "series")] == [3, 3]
    # a bar per (method, split), a segment per failure mode it has (hm3d: all five)
    root = svg(out / "failure_modes.svg")
    rows = paper_report.load_runs([str(out.parent)])
    counts = paper_report.failure_counts([r for run in rows for r in run["rows"]])
    bars = elements(root, "g", "series")
    assert len(bars) == len(counts)
    assert [len(elements(g, "rect", "bar")) for g in bars] == \
        [sum(n > 0 for n in c.values()) for c in counts.values()]
    svg(out / "traj_hm3d_episode_0000.svg")  # the run's trajectory SVG is copied beside its PNG
    assert "(Vector: [traj_hm3d_episode_0000.svg](traj_hm3d_episode_0000.svg))" in md


def test_chart_svg_leaves_out_nan_points_and_bars():
    lines = plots.line_chart([dict(label="a", x=[0, 1, 2], y=[0.1, np.nan, 0.3]),
                              dict(label="b", x=[0, 1, 2], y=[0.2, 0.4, 0.5])], "t", "x", "y")
    root = ET.fromstring(lines.svg())
    assert [len(elements(g, "circle", "point")) for g in elements(root, "g", "series")] == [2, 3]
    bars = plots.bar_chart(["p", "q"], [dict(label="m", y=[np.nan, 0.5])], "t", "y")
    assert len(elements(ET.fromstring(bars.svg()), "rect", "bar")) == 1


def parse_closing_table(text: str) -> tuple[list[list[str]], dict[str, str]]:
    """report.table's text: [[name, episodes, SR, SPL, SoftSPL, DTG]] and {mode: episodes}."""
    lines = text.splitlines()
    assert lines[0].split() == ["episodes", "SR", "SPL", "SoftSPL", "DTG"]
    body = [ln.split() for ln in lines[1:] if not ln.startswith(("failure modes", "paper"))]
    modes = next(ln for ln in lines if ln.startswith("failure modes: "))
    return body, dict(m.rsplit(" ", 1) for m in modes[len("failure modes: "):].split(", "))


def test_run_closing_tables_csv_equal_the_printed_tables(tmp_path):
    """runner.run writes report.write_tables(out, {method: summary}) beside what it prints."""
    parts = {"openfrontier": report.summarize(make_rows(HM3D), 1.0, 1, "cpu", 0),
             "nearest_frontier": report.summarize(make_rows(MP3D), 1.0, 1, "cpu", 0)}
    report.write_tables(str(tmp_path), parts)
    _, metrics = read_csv(tmp_path / "metrics.csv")
    _, failures = read_csv(tmp_path / "failure_modes.csv")
    assert [r["method"] for r in failures] == list(parts)
    for label, summary in parts.items():
        body, modes = parse_closing_table(report.table(summary))
        rows = [r for r in metrics if r["method"] == label]
        assert [r["category"] for r in rows] == [b[0] for b in body] == ["all",
                                                                          *sorted(CATEGORIES)]
        for (name, n, sr, spl, soft_spl, dtg), r in zip(body, rows):
            assert r["episodes"] == n
            assert [f"{float(r[k]):.3f}" for k in ("SR", "SPL", "SoftSPL")] == [sr, spl,
                                                                               soft_spl]
            assert f"{float(r['DTG (m)']):.2f}" == dtg
        # and the numbers are the summary's, unrounded
        assert [float(rows[0][k]) for k in ("SR", "SPL", "SoftSPL", "DTG (m)")] == [
            summary[k] for k in ("success_rate", "spl", "soft_spl", "distance_to_goal")]
        (f,) = [r for r in failures if r["method"] == label]
        assert {m: f[m] for m in report.FAILURE_MODES} == modes
    assert float(metrics[0]["SR"]) == 0.6 and metrics[0]["episodes"] == "10"


def test_sweep_timing_csv_equals_the_printed_lines(tmp_path):
    runs = [dict(folder="all", variants=3, episodes=12, side_by_side=dict(loop_seconds=1.25),
                 one_by_one=dict(loop_seconds=2.5, compile_seconds=9.0), speedup=2.0,
                 speedup_with_compile=1.125, identical_results=True),
            dict(folder="width=64", variants=2, episodes=8,
                 side_by_side=dict(loop_seconds=0.5))]
    table = sweep.timing_table(runs)
    table.write_csv(str(tmp_path))
    header, rows = read_csv(tmp_path / "sweep.csv")
    lines = sweep.timing_lines(table)
    pattern = (r"(\S+): (\d+) points x (\d+) episodes in one program: ([\d.]+) s"
               r"(?:; one after another ([\d.]+) s \(([\d.]+)x; ([\d.]+)x with compiles\); "
               r"results (identical|DIFFER))?")
    for line, r in zip(lines, rows, strict=True):
        m = re.fullmatch(pattern, line)
        assert m, line
        folder, points, episodes, side, alone, speedup, with_compile, same = m.groups()
        assert (r["folder"], r["points"], r["episodes per point"]) == (folder, points, episodes)
        assert f"{float(r['side-by-side loop s']):.2f}" == side
        if alone is None:
            assert [r[k] for k in header[4:]] == ["", "", "", ""]
        else:
            assert [f"{float(r[k]):.2f}" for k in header[4:7]] == [alone, speedup, with_compile]
            assert r["identical results"] == {"identical": "true", "DIFFER": "false"}[same]
    assert rows[0]["episodes per point"] == "4"


def test_prompt_study_csv_equals_the_printed_table(tmp_path):
    sets = {"paper@v1": [1, 1, 0, 1, 0, 1], "rephrased@v1": [0, 1, 0, 0, 0, 1]}
    rows = {n: make_rows(p, vlm="openai", method="openfrontier") for n, p in sets.items()}
    summary = {"vlm_service": {"queue": {"queries": 10, "cache_hits": 4}}}
    study = dict(prompt_sets=list(sets),
                 per_set={n: prompt_study.set_metrics(r, summary) for n, r in rows.items()},
                 paired_differences={"rephrased@v1": prompt_study.paired(rows["paper@v1"],
                                                                         rows["rephrased@v1"])})
    prompt_study.study_table(study).write_csv(str(tmp_path))
    _, csv_rows = read_csv(tmp_path / "prompts.csv")
    ci = r"([-+]?\d+\.\d) \[([-+]?\d+\.\d), ([-+]?\d+\.\d)\]"
    lines = prompt_study.format_table(study).splitlines()[1:]
    for line, r in zip(lines, csv_rows, strict=True):
        m = re.fullmatch(rf"(\S+) +{ci} +{ci} +(?:{ci}|-) +(?:{ci}|-) +(\d+)/(\d+)", line)
        assert m, line
        g = m.groups()
        assert g[0] == r["set"] and (g[-2], g[-1]) == (r["cache hits"], r["queries"]) == \
            ("4", "10")
        for k, col in enumerate(("SR", "SPL", "dSR", "dSPL")):
            shown = g[1 + 3 * k: 4 + 3 * k]
            values = [r[col], r[f"{col} low"], r[f"{col} high"]]
            if shown[0] is None:
                assert values == ["", "", ""]
            else:
                fmt = "+.1f" if col.startswith("d") else ".1f"
                assert [f"{100 * float(v):{fmt}}" for v in values] == list(shown), (col, line)
    assert float(csv_rows[1]["dSR"]) == pytest.approx(-1 / 3)


def test_table_cells_of_another_kind_are_refused(tmp_path):
    from experiments.studies.tables import Interval, Table

    with pytest.raises(TypeError, match="Interval cell in a column of plain"):
        Table("t", ["a"], [[Interval(0.5, 0.1, 0.9)]]).write_csv(str(tmp_path))
    with pytest.raises(TypeError, match="str cell in a column of Interval"):
        Table("t", ["a"], [["0.5"]], intervals=("a",)).write_csv(str(tmp_path))


def test_house_clustered_tables_at_step_limits(tmp_path):
    """SR within a step limit counts successes in at most that many steps; the intervals are
    stats' bootstrap over houses on those rows; a run of 350 steps reports no 500 limit."""
    a = make_rows([1, 1, 0, 1, 1, 0, 1, 0, 1], method="openfrontier")
    b = make_rows([1, 0, 0, 1, 0, 0, 1, 0, 0], method="nearest_frontier")
    for i, r in enumerate(a + b):
        r["num_steps"] = (150, 300, 340)[i % 3]
    write_run(str(tmp_path / "run"), a + b, max_steps=350)
    rows = [r for run in paper_report.load_runs([str(tmp_path / "run")]) for r in run["rows"]]
    table = paper_report.house_table(rows)
    got = {(line[0], line[2]): line for line in table.rows}
    assert {limit for _, limit in got} == {200, 350}
    line = got[("openfrontier", 200)]
    ok = [float(r["success"] and r["num_steps"] <= 200) for r in a]
    want = stats.cluster_mean_ci(ok, [r["scene_id"] for r in a])
    assert (line[3], line[4]) == (9, 3)
    assert (line[5].value, line[5].low, line[5].high) == pytest.approx(want)
    diffs = paper_report.house_differences(rows)
    sr = next(line for line in diffs.rows if line[2] == "SR")
    d = stats.cluster_paired_difference([float(r["success"]) for r in a],
                                        [float(r["success"]) for r in b],
                                        [r["scene_id"] for r in a])
    assert sr[1] == "nearest_frontier - openfrontier" and sr[4] == 3
    assert (sr[5].value, sr[5].low, sr[5].high) == pytest.approx((d["mean"], d["low"], d["high"]))


def test_a_gzipped_run_reports_as_its_plain_copy(tmp_path):
    rows = make_rows([1, 0, 1, 1, 0, 0, 1, 0, 1])
    write_run(tmp_path / "plain" / "run", rows, pictures=0)
    write_run(tmp_path / "packed" / "run", rows, pictures=0)
    plain = tmp_path / "packed" / "run" / "results.jsonl"
    with open(plain, "rb") as src, gzip.open(str(plain) + ".gz", "wb") as dst:
        dst.write(src.read())
    plain.unlink()
    assert paper_report.find_run_dirs([str(tmp_path / "packed")]) == [
        str(tmp_path / "packed" / "run")]
    md = {}
    for name in ("plain", "packed"):
        paper_report.write_report([str(tmp_path / name)], str(tmp_path / f"{name}-report"))
        md[name] = (tmp_path / f"{name}-report" / "report.md").read_text()
    assert md["packed"] == md["plain"] and "0.556" in md["plain"]  # SR 5/9
