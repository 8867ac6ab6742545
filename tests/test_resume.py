"""`ofjax run --resume`: a run killed with SIGKILL in the middle of a batch resumes from its
results.jsonl and ends byte-identical to an uninterrupted run, and the run folder is guarded.

* One uninterrupted run (`ref`) and one that is killed as soon as its first episode's row is on
  disk run side by side. Rows land as episodes end (chunks of 8 steps here), so the kill finds
  part of the first batch written, in the order its episodes ended. A torn half line is then
  appended to the killed run's results.jsonl (what a kill inside the write leaves), and
  `--resume` continues it: the episodes without a row run (streamed through the batch's
  slots) and add their rows.
  Its results.jsonl (put in episode order when the run ends) equals `ref`'s byte for byte; its
  summary.json is that of all rows and says what it took over; both record the environment
  (device, versions, commit).
* Refusals, one `error:` line each and no traceback: `--resume` with another config (naming the
  differing fields), `--resume` of a folder holding no run, and a new run into a folder holding
  one. The resumes share a JAX compilation cache with `ref`, so they do not compile again.
"""
from __future__ import annotations

import json
import time

import pytest
from test_cli import ERROR_LINE, RUN_TIMEOUT_S, Job, _check_ok

# episodes of the first batch end after 18, 36, 47 and 58 steps: the kill lands mid-batch
FLAGS = ["run", "--episodes", "8", "--batch", "4", "--max-steps", "64", "--resolution",
         "48x36", "--plots", "1", "--seed", "0", "--no-progress", "--set", "run.chunk_steps=8"]
EPISODES, BATCH = 8, 4
POLL_S = 0.05


def _rows_on_disk(path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("resume")
    # the session's compilation cache (conftest): the resumes reuse what `ref` compiled
    ref, killed = base / "ref", base / "killed"
    jobs = dict(ref=Job(FLAGS + ["--out", str(ref)], base, "ref"),
                killed=Job(FLAGS + ["--out", str(killed)], base, "killed"))
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while _rows_on_disk(killed / "results.jsonl") < 1:
            assert jobs["killed"].proc.poll() is None, jobs["killed"].err_path.read_text()
            assert time.monotonic() < deadline, "no batch finished in time"
            time.sleep(POLL_S)
        jobs["killed"].kill()  # SIGKILL
        rows_at_kill = _rows_on_disk(killed / "results.jsonl")
        order_at_kill = [json.loads(line)["index"] for line in
                         (killed / "results.jsonl").read_text().splitlines()]
        with open(killed / "results.jsonl", "ab") as f:
            f.write(b'{"episode_id": "torn')
        jobs["resumed"] = Job(FLAGS + ["--out", str(killed), "--resume"], base, "resumed")
        res = dict(ref=jobs["ref"].wait(RUN_TIMEOUT_S))
        # the refusals run beside the resume: they touch neither its folder nor its files
        empty = base / "empty"
        empty.mkdir()
        errors = dict(
            other_config=Job(FLAGS + ["--max-steps", "30", "--seed", "1", "--out", str(ref),
                                      "--resume"], base, "other_config"),  # the last flag wins
            empty=Job(FLAGS + ["--out", str(empty), "--resume"], base, "empty"),
            overwrite=Job(FLAGS + ["--out", str(ref)], base, "overwrite"))
        jobs.update(errors)
        res.update({k: job.wait(RUN_TIMEOUT_S) for k, job in errors.items()})
        res["resumed"] = jobs["resumed"].wait(RUN_TIMEOUT_S)
    finally:
        for job in jobs.values():
            job.kill()
    return dict(ref=ref, killed=killed, rows_at_kill=rows_at_kill, order_at_kill=order_at_kill,
                res=res)


def test_killed_run_resumes_to_identical_results(runs):
    _check_ok(runs["res"]["ref"], "the uninterrupted run")
    _check_ok(runs["res"]["resumed"], "the resumed run")
    assert 1 <= runs["rows_at_kill"] < BATCH, "the kill came after the first batch finished"
    ref = (runs["ref"] / "results.jsonl").read_bytes()
    rows = [json.loads(line) for line in ref.splitlines()]
    assert [r["index"] for r in rows] == list(range(EPISODES))
    # written as they ended: the shortest episodes of the first batch first
    steps = {r["index"]: r["num_steps"] for r in rows}
    ended = sorted(range(BATCH), key=lambda i: (-(-steps[i] // 8), i))
    assert runs["order_at_kill"] == ended[: runs["rows_at_kill"]]
    assert (runs["killed"] / "results.jsonl").read_bytes() == ref
    assert (runs["killed"] / "config.json").read_bytes() == (
        runs["ref"] / "config.json").read_bytes().replace(
            str(runs["ref"]).encode(), str(runs["killed"]).encode())
    assert len(list((runs["killed"] / "trajectories").glob("*.png"))) == 1


def test_summary_is_of_all_rows_and_records_the_environment(runs):
    ref = json.loads((runs["ref"] / "summary.json").read_text())
    resumed = json.loads((runs["killed"] / "summary.json").read_text())
    assert resumed["resumed_episodes"] == runs["rows_at_kill"]
    assert ref["resumed_episodes"] == 0
    for key in ("episodes", "success_rate", "spl", "soft_spl", "failure_modes",
                "per_category", "vlm_queries"):
        assert resumed[key] == ref[key], key
    # only the episodes without a row ran again
    assert sum(b["episodes"] for b in resumed["batches"]) == EPISODES - runs["rows_at_kill"]
    for s in (ref, resumed):
        env = s["environment"]
        assert env["device"] == s["device"] and env["device_count"] >= 1
        assert set(env["versions"]) == {"jax", "jaxlib", "mujoco", "flax", "numpy", "ofjax"}
        assert all(isinstance(v, str) for k, v in env["versions"].items() if k != "ofjax")
        assert env["git_commit"] is None or len(env["git_commit"]) == 40
        assert s["wall_seconds"] > 0


@pytest.mark.parametrize("case, needles", [
    ("other_config", ["run.max_steps", "run.seed", "loop.max_steps"]),
    ("empty", ["holds no run"]),
    ("overwrite", ["already holds a run", "--resume"])])
def test_run_folder_refusals(runs, case, needles):
    res = runs["res"][case]
    assert res.returncode == 2, f"{case}: exit {res.returncode}\n{res.stderr[-2000:]}"
    assert "Traceback" not in res.stderr
    lines = [line for line in res.stderr.splitlines() if ERROR_LINE.match(line)]
    assert len(lines) == 1, res.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert (runs["ref"] / "results.jsonl").read_bytes().count(b"\n") == EPISODES


def test_a_start_that_fails_before_its_first_row_leaves_nothing_in_the_way(
        runs, tmp_path, monkeypatch, capsys):
    """Ctrl-C while the episode loop compiles: the run folder holds no config.json after it, so
    the same command then runs (into a folder it made: gone; into the user's: left as it was).
    In this process, with the progress bar on: it says when it is compiling."""
    from experiments import cli
    from experiments.eval import batches, runner
    def interrupted(*_):
        raise KeyboardInterrupt

    flags = [f for f in FLAGS if f != "--no-progress"]
    new, mine = tmp_path / "new", tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("the user's")
    with monkeypatch.context() as m:
        m.setattr(batches.Batches, "compile", interrupted)
        m.setattr(runner, "compile_ahead", lambda cfg: None)  # the run's own compile is hit
        for out in (new, mine):
            assert cli.main(flags + ["--out", str(out)]) == 130
    assert "compiling the episode loop" in capsys.readouterr().err
    assert not new.exists()
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert cli.main(flags + ["--out", str(new)]) == 0
    err = capsys.readouterr().err
    compiling, counting = err.find("compiling the episode loop"), err.rfind("episodes: 100%")
    assert 0 <= compiling < counting, err[-2000:]
    assert (new / "results.jsonl").read_bytes() == (runs["ref"] / "results.jsonl").read_bytes()


def test_a_run_from_before_a_new_run_field_resumes(tmp_path):
    """A config.json written before a run field existed (here: without run.agent) resumes when
    the field is at its default, and names the field when it is not."""
    import dataclasses

    from experiments.eval import runner
    cfg = runner.RunConfig(out=str(tmp_path))
    resolved = json.loads(json.dumps(dict(run=dataclasses.asdict(cfg)), default=str))
    old = json.loads(json.dumps(resolved))
    del old["run"]["agent"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    runner.check_config(str(tmp_path), resolved)
    resolved["run"]["agent"] = "mine:make"
    with pytest.raises(runner.RunFolderError, match="run.agent"):
        runner.check_config(str(tmp_path), resolved)
