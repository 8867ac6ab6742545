"""`ofjax prompts`: the same episodes under several prompt sets, compared episode by episode.

  ofjax prompts CONFIG --prompt-sets paper,no_reasons[,...] [--set SECTION.FIELD=VALUE ...]
                [--episodes N --seed S --resolution WxH --max-steps T] [--out DIR]
                [--no-progress]

CONFIG is a config name (experiments/eval/configs) or a TOML file, with the run flags given (as
`ofjax run --config` takes them), then --set overrides applied.
Each prompt set gets a run folder OUT/<set>/ (an ordinary `ofjax run` folder) whose RunConfig
equals the others' but for ``prompt_set``. OUT/prompts.json holds, per set, SR (Wilson 95%
interval) and SPL (bootstrap 95% interval) and the VLM queue's queries, cache hits and backend
calls, and per set after the first the paired differences against the first set on the same
episodes (matched by episode_id, scene_id, vlm, method); OUT/prompts.csv the table the study
prints (in fractions, as prompts.json).

Prompt sets only reach a VLM that is asked through ``ofjax.serving``: a real one (run.vlm
openai or hf) or a simulated one with run.vlm_service=true. The simulated VLM answers from
ground truth whatever the prompt, so under it every set gives the same episodes bit for bit;
it exercises the study, not the prompts.

The answer cache. Every set's run uses the same cache folder: run.vlm_cache where the config
sets it (a non-empty path), else OUT/vlm_cache ("" and the unset default both mean the
study's own folder: a study's cache hits then count only its own and its reruns' answers, not
those of unrelated runs in ~/.cache/ofjax/vlm, and a study cannot run uncached). The cache key
(``ofjax.serving.cache.cache_key``) is the request alone (prompt, schema, images), so a query
identical under two sets (paper and paper_history without history images render the same
prompts; sets that share a presence question share those) is asked once for the whole study,
and a rerun of a study against the same cache folder replays every answer without calling the
model.
The simulated service keeps no cache at all (``runner.make_queue``: replayed answers would
replay noise), so its cache hits are 0.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time

from experiments.eval import configs

from experiments.studies import stats
from experiments.cli_args import (RUN_FLAGS_SHARED, add_run_flags, episode_count, experiment,
                                  given_flags)
from experiments.errors import UsageError
from experiments.studies.tables import Interval, Table

STUDY_FILE = "prompts.json"
CACHE_DIR = "vlm_cache"
MATCH_KEYS = ("episode_id", "scene_id", "vlm", "method")


def add_parser(sub) -> None:
    from ofjax.prompts import available_prompt_sets

    p = sub.add_parser("prompts", help="the same episodes under several prompt sets: SR/SPL "
                                       "with 95%% intervals and paired differences")
    p.set_defaults(parser=p)  # which flags were given: see cli.given_flags
    p.add_argument("config", help="a config file (TOML), or a name from experiments/eval/configs: "
                                  f"{', '.join(configs.available())}")
    p.add_argument("--prompt-sets", required=True, metavar="A,B[,...]",
                   help="comma-separated prompt sets (ofjax/prompt_sets: "
                        f"{', '.join(available_prompt_sets())}), at least two; the first is "
                        "the baseline of the paired differences")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field, after the flags: run.episodes=100, "
                        "run.vlm_service=true (repeatable)")
    add_run_flags(p)
    p.add_argument("--out", default=None,
                   help="the study folder (default: a new runs/prompts-YYYYMMDD-HHMMSS); one "
                        "that already holds a study is refused")
    p.add_argument("--no-progress", action="store_true")


def handle(args) -> None:
    try:
        exp = experiment(args, RUN_FLAGS_SHARED, given_flags(args.parser, args.argv[1:]))
    except ValueError as e:
        raise UsageError(str(e)) from None
    names = [n.strip() for n in args.prompt_sets.split(",") if n.strip()]
    prompt_study(exp, names, args.out or new_study_dir(), not args.no_progress)


def new_study_dir(root: str = "runs") -> str:
    """A study folder that does not exist yet, named by the local time."""
    base = os.path.join(root, time.strftime("prompts-%Y%m%d-%H%M%S"))
    out, k = base, 1
    while os.path.exists(out):
        k += 1
        out = f"{base}-{k}"
    return out


def _check_sets(names: list[str]) -> None:
    from ofjax.prompts import available_prompt_sets

    known = available_prompt_sets()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"unknown prompt set {unknown[0]!r}; available: {', '.join(known)}")
    if len(names) < 2:
        raise UsageError(f"a prompt study compares at least two prompt sets, got "
                         f"{len(names)}; available: {', '.join(known)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UsageError(f"prompt set {twice[0]!r} is listed twice")


def study_configs(exp: configs.Experiment, names: list[str], out: str) -> list:
    """One RunConfig per prompt set (run folder OUT/<set>, the shared cache folder), checked:
    UsageError (one line) for a config that fails RunConfig's checks, a VLM that is not asked
    through the service, or an OUT that already holds a study or a run."""
    from experiments.eval import runner
    _check_sets(names)
    kwargs = exp.run_kwargs()
    if "episodes" in kwargs:
        try:
            kwargs["episodes"] = episode_count(kwargs["episodes"],
                                               kwargs.get("split", "hm3d-like"))
        except ValueError as e:
            raise UsageError(str(e)) from None
    kwargs["vlm_cache"] = kwargs.get("vlm_cache") or os.path.join(out, CACHE_DIR)
    try:
        cfgs = [runner.RunConfig(**dict(kwargs, prompt_set=n, out=os.path.join(out, n)))
                for n in names]
    except (TypeError, ValueError) as e:
        raise UsageError(str(e)) from None
    if not cfgs[0].external:
        raise UsageError(f"prompt sets only matter when the VLM is asked through the service; "
                         f"run.vlm {','.join(cfgs[0].vlm)} is simulated inside the loop: add "
                         f"--set run.vlm_service=true, or pick a real VLM (--set run.vlm=openai "
                         f"with run.vlm_url and run.vlm_model, or run.vlm=hf)")
    if os.path.exists(os.path.join(out, STUDY_FILE)):
        raise UsageError(f"{out} already holds a prompt study ({STUDY_FILE}); choose another "
                         f"--out")
    for cfg in cfgs:
        try:
            runner.check_out(cfg.out, resume=False)
        except runner.RunFolderError as e:
            raise UsageError(str(e)) from None
    return cfgs


def _rows(run_dir: str) -> list[dict]:
    from experiments.eval import report
    return report.read_jsonl(os.path.join(run_dir, "results.jsonl"))


def _key(row: dict) -> tuple:
    return tuple(row[k] for k in MATCH_KEYS)


def paired(base: list[dict], other: list[dict]) -> dict:
    """{"success", "spl"}: ``stats.paired_difference`` (other - base) over the episodes of
    ``base`` matched in ``other`` by (episode_id, scene_id, vlm, method), in ``base``'s order.
    ValueError where a key repeats or the two runs hold other episodes."""
    index = {_key(r): r for r in other}
    if len(index) != len(other) or len({_key(r) for r in base}) != len(base):
        raise ValueError("a run holds two rows of one (episode_id, scene_id, vlm, method)")
    if set(index) != {_key(r) for r in base}:
        raise ValueError("the prompt sets' runs hold different episodes")
    b = [index[_key(r)] for r in base]
    return {m: stats.paired_difference([float(r[m]) for r in base], [float(r[m]) for r in b])
            for m in ("success", "spl")}


def set_metrics(rows: list[dict], summary: dict) -> dict:
    """One set's entry of prompts.json' per_set: episodes, SR and SPL with their intervals,
    and the queue's queries, cache hits and backend calls."""
    queue = summary.get("vlm_service", {}).get("queue", {})
    return dict(episodes=len(rows),
                success_rate=list(stats.proportion_ci([r["success"] for r in rows])),
                spl=list(stats.mean_ci([r["spl"] for r in rows])),
                queries=queue.get("queries", 0), cache_hits=queue.get("cache_hits", 0),
                calls=queue.get("calls", 0))


def _ci(v, scale: float = 100.0, sign: bool = False) -> str:
    mean, lo, hi = (x * scale for x in v)
    if math.isnan(mean):
        return "-"
    f = "+.1f" if sign else ".1f"
    return f"{mean:{f}} [{lo:{f}}, {hi:{f}}]"


def study_table(study: dict) -> Table:
    """prompts.csv: per set SR and SPL with 95% intervals, the paired differences against the
    first set (None for the first), all as fractions as in prompts.json, and the cache hits
    out of the queries."""
    rows = []
    for name in study["prompt_sets"]:
        s = study["per_set"][name]
        d = study["paired_differences"].get(name)
        dsr, dspl = ((None, None) if d is None else
                     tuple(Interval(d[m]["mean"], d[m]["low"], d[m]["high"])
                           for m in ("success", "spl")))
        rows.append([name, Interval(*s["success_rate"]), Interval(*s["spl"]), dsr, dspl,
                     s["cache_hits"], s["queries"]])
    return Table("prompts", ["set", "SR", "SPL", "dSR", "dSPL", "cache hits", "queries"], rows,
                 intervals=("SR", "SPL", "dSR", "dSPL"))


def format_table(study: dict) -> str:
    """The closing table (``study_table``): per set SR and SPL (percent) with 95% intervals,
    the paired differences against the first set (percentage points) and the cache hits."""
    head = (f"{'set':14s} {'SR [95% CI]':>20s} {'SPL [95% CI]':>20s} "
            f"{'dSR vs ' + study['prompt_sets'][0]:>22s} {'dSPL':>22s} {'cache hits':>14s}")
    lines = [head]
    for name, sr, spl, dsr, dspl, hits, queries in study_table(study).rows:
        dsr, dspl = (("-", "-") if dsr is None else
                     tuple(_ci((d.value, d.low, d.high), sign=True) for d in (dsr, dspl)))
        lines.append(f"{name:14s} {_ci((sr.value, sr.low, sr.high)):>20s} "
                     f"{_ci((spl.value, spl.low, spl.high)):>20s} {dsr:>22s} {dspl:>22s} "
                     f"{f'{hits}/{queries}':>14s}")
    return "\n".join(lines)


def prompt_study(exp: configs.Experiment, prompt_sets: list[str], out: str,
                 progress: bool) -> dict:
    """Runs ``exp`` once per prompt set into OUT/<set>/ (same episodes, same cache folder: see
    the module docstring), writes OUT/prompts.json and prints the comparison table. Returns
    the prompts.json content. Bad input (UsageError, one line) is refused before any run."""
    from experiments.eval import runner
    cfgs = study_configs(exp, list(prompt_sets), out)
    cfgs = [dataclasses.replace(c, progress=progress) for c in cfgs]
    try:  # a bad scene, annotation or episode file: fail before compiling, load it once
        inputs = runner.scene_inputs(cfgs[0]) if cfgs[0].scene else None
    except ValueError as e:
        raise UsageError(str(e)) from None
    os.makedirs(out, exist_ok=True)
    summaries = {}
    for cfg in cfgs:
        print(f"prompt set {cfg.prompt_set}: {cfg.out}")
        summaries[cfg.prompt_set] = runner.run(cfg, inputs)
    rows = {c.prompt_set: _rows(c.out) for c in cfgs}
    first = cfgs[0].prompt_set
    study = dict(
        prompt_sets=[c.prompt_set for c in cfgs],
        config=json.loads(json.dumps(dataclasses.asdict(cfgs[0]), default=str)),
        vlm_cache=None if cfgs[0].vlm_service else cfgs[0].vlm_cache,
        per_set={n: set_metrics(rows[n], summaries[n]) for n in rows},
        paired_differences={n: paired(rows[first], rows[n]) for n in rows if n != first})
    tmp = os.path.join(out, STUDY_FILE + ".tmp")
    with open(tmp, "w") as f:
        json.dump(study, f, indent=1)
    os.replace(tmp, os.path.join(out, STUDY_FILE))
    study_table(study).write_csv(out)
    print(format_table(study))
    cache = study["vlm_cache"] or "none (the simulated service keeps no cache)"
    print(f"answer cache: {cache}")
    print(f"prompt study: {out}")
    return study
