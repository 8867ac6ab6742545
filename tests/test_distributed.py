"""`ofjax run` over several devices and several processes gives the one-device run's rows.

Every run is a fresh `python -m experiments.cli run` process on CPU (JAX reads the device count
and the process group when it starts). One single-process, one-device run is the reference:

* (a) with two forced host devices the batch's slots are sharded over both (3 slots padded to
  4, the 13 episodes streamed through them); results.jsonl equals the reference's byte for byte
  and the summary says 2 devices;
* (b) two processes of one device each, started at once and meeting at a coordinator on a free
  port, form one run (the episodes of batches 0, 2 and 4 on process 0, of batches 1 and 3 on process 1);
  process 0's merged results.jsonl equals the reference's byte for byte, no part file is left,
  and summary.json equals the reference's but for timings and the environment;
* (c) a second two-process run is killed (SIGKILL, both processes) as soon as process 0's first
  batch is in its part file, a torn half line is appended to that file, and the two processes
  are started again with --resume: the merged results.jsonl equals the reference's byte for
  byte and the summary says which episodes the first invocation had done. Resuming the
  finished two-process run with one process is refused (config.json records the count);
* (d) bad combinations of --num-processes / --process-id / --coordinator exit 2 with one
  `ofjax: error:` line, before any JAX work.

The reference and (a) run side by side, then the processes of (b) beside those of (c).
"""
from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# 13 episodes in batches of 3: process 0 runs batches 0, 2 and 4 (7 episodes), process 1
# batches 1 and 3 (6). After process 0's first rows are written it still has two chunks to
# run, which outlasts the poll that kills it (one chunk left could finish inside a poll).
EPISODES, FIRST_BATCH, P0_EPISODES, P1_EPISODES = 13, 3, 7, 6
FLAGS = ["run", "--episodes", str(EPISODES), "--batch", str(FIRST_BATCH), "--max-steps", "24",
         "--resolution", "64x48", "--plots", "0", "--seed", "0", "--no-progress"]
TIMEOUT_S = 900
ERROR_LINE = re.compile(r"^ofjax: error: \S")
# fields of summary.json that are timings (or the machine), free to differ between the runs
TIMING = {"wall_seconds", "agent_steps_per_second", "loop_seconds", "compile_seconds",
          "phase_seconds", "compiled_ahead", "batches", "environment", "program_memory"}
POLL_S = 0.05


def _env(devices: int = 1) -> dict:
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", JAX_PLATFORMS="cpu")
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    if devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


class Job:
    """One `python -m experiments.cli ...` in the background, its output in files."""

    def __init__(self, args: list[str], log_dir: Path, name: str, env: dict):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.args, self.err_path = args, log_dir / f"{name}.stderr"
        with open(log_dir / f"{name}.stdout", "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-m", "experiments.cli", *args],
                                         stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                         env=env, cwd=ROOT)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def wait(self) -> tuple[int, str]:
        try:
            self.proc.wait(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            pytest.fail(f"`{' '.join(self.args)}` ran over {TIMEOUT_S} s")
        return self.proc.returncode, self.err_path.read_text()


def _ok(res: tuple[int, str], what: str) -> None:
    code, err = res
    assert code == 0, f"{what} exited {code}:\n{err[-4000:]}"
    assert "Traceback" not in err, err[-4000:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("distributed")
    # the session's compilation cache (conftest): the processes reuse ref's program
    first = dict(ref=Job(FLAGS + ["--out", str(base / "ref")], base, "ref", _env(1)),
                 two_devices=Job(FLAGS + ["--out", str(base / "two_devices")], base,
                                 "two_devices", _env(2)))
    res = {k: job.wait() for k, job in first.items()}
    procs = _group("two_processes", base, [])
    killed = _group("killed", base, [])
    part = base / "killed" / "results.p0.jsonl"
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while _rows(part) < FIRST_BATCH:
            assert all(job.proc.poll() is None for job in killed), [
                job.err_path.read_text()[-2000:] for job in killed]
            assert time.monotonic() < deadline, "process 0's first batch did not finish in time"
            time.sleep(POLL_S)
    finally:
        for job in killed:
            job.kill()
    res["rows_at_kill"] = [_rows(base / "killed" / f"results.p{i}.jsonl") for i in range(2)]
    with open(part, "ab") as f:
        f.write(b'{"episode_id": "torn')
    resumed = _group("killed", base, ["--resume"], "resumed")
    res.update({f"process{i}": job.wait() for i, job in enumerate(procs)})
    one = Job(FLAGS + ["--out", str(base / "two_processes"), "--resume"], base, "one_process",
              _env(1))
    res.update({f"resumed{i}": job.wait() for i, job in enumerate(resumed)})
    res["one_process"] = one.wait()
    return base, res


def _group(out: str, base: Path, flags: list, name: str = "") -> list:
    """The two processes of one run into ``base / out``, started at once."""
    group = ["--num-processes", "2", "--coordinator", f"127.0.0.1:{_free_port()}",
             "--out", str(base / out), *flags]
    return [Job(FLAGS + group + ["--process-id", str(i)], base, f"{name or out}{i}", _env(1))
            for i in range(2)]


def _rows(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def _summary(path: Path) -> dict:
    return json.loads((path / "summary.json").read_text())


def test_episodes_sharded_over_two_devices_give_the_same_rows(runs):
    base, res = runs
    _ok(res["ref"], "the one-device run")
    _ok(res["two_devices"], "the two-device run")
    ref = (base / "ref" / "results.jsonl").read_bytes()
    assert ref.count(b"\n") == EPISODES
    assert (base / "two_devices" / "results.jsonl").read_bytes() == ref
    one, two = _summary(base / "ref"), _summary(base / "two_devices")
    assert one["environment"]["devices_used"] == 1
    assert two["environment"]["devices_used"] == 2 and two["environment"]["processes"] == 1
    assert [(b["episodes"], b["slots"]) for b in two["batches"]] == [(EPISODES, 4)]  # 3 slots, padded
    assert {k: v for k, v in two.items() if k not in TIMING} == {
        k: v for k, v in one.items() if k not in TIMING}


def test_two_processes_form_one_run_with_the_same_rows(runs):
    base, res = runs
    _ok(res["ref"], "the one-device run")
    _ok(res["process0"], "process 0")
    _ok(res["process1"], "process 1")
    out = base / "two_processes"
    _same_run(base, out)
    two = _summary(out)
    assert two["environment"]["processes"] == 2 and two["environment"]["devices_used"] == 2
    assert [b["episodes"] for b in two["batches"]] == [P0_EPISODES, P1_EPISODES]


def _same_run(base: Path, out: Path, resumed: bool = False) -> None:
    """``out`` holds the reference's rows byte for byte, no part file, and its summary but
    for timings and what a resumed run's invocation did (its agent steps, what it took
    over)."""
    assert (out / "results.jsonl").read_bytes() == (base / "ref" / "results.jsonl").read_bytes()
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json", "failure_modes.csv", "metrics.csv", "results.jsonl", "summary.json",
        "trajectories"]  # no part files left
    assert (out / "config.json").read_text() == (base / "ref" / "config.json").read_text(
        ).replace(str(base / "ref"), str(out)).replace('"processes": 1', '"processes": 2')
    one, two = _summary(base / "ref"), _summary(out)
    free = TIMING | {"resumed_episodes", "agent_steps"} if resumed else TIMING
    assert {k: v for k, v in two.items() if k not in free} == {
        k: v for k, v in one.items() if k not in free}


def test_killed_two_process_run_resumes_to_the_same_rows(runs):
    base, res = runs
    _ok(res["resumed0"], "resumed process 0")
    _ok(res["resumed1"], "resumed process 1")
    p0, p1 = res["rows_at_kill"]
    assert FIRST_BATCH <= p0 < P0_EPISODES, "process 0 finished before the kill"
    _same_run(base, base / "killed", resumed=True)
    s = _summary(base / "killed")
    assert 0 <= p1 <= P1_EPISODES
    kept = p0 + p1
    assert s["resumed_episodes"] == kept
    assert sum(b["episodes"] for b in s["batches"]) == EPISODES - kept


def test_resume_with_another_process_count_is_refused(runs):
    base, res = runs
    code, err = res["one_process"]
    lines = [line for line in err.splitlines() if line.startswith("ofjax")]
    assert code == 2 and "Traceback" not in err and len(lines) == 1, err[-2000:]
    assert "differing: processes" in lines[0], lines[0]


BAD = {
    "alone": (["--num-processes", "2"], "go together"),
    "no_count": (["--process-id", "0", "--coordinator", "127.0.0.1:1"], "go together"),
    "id_out_of_range": (["--num-processes", "2", "--process-id", "2", "--coordinator",
                         "127.0.0.1:1"], "--process-id"),
    "bad_coordinator": (["--num-processes", "2", "--process-id", "0", "--coordinator",
                         "localhost"], "--coordinator"),
}


def test_bad_process_flags_are_one_error_line(tmp_path):
    jobs = {name: Job(FLAGS + flags + ["--out", str(tmp_path / name)], tmp_path, name, _env())
            for name, (flags, _) in BAD.items()}
    jobs["no_out"] = Job(FLAGS + ["--num-processes", "2", "--process-id", "0",
                                  "--coordinator", "127.0.0.1:1"], tmp_path, "no_out", _env())
    for name, job in jobs.items():
        code, err = job.wait()
        lines = [line for line in err.splitlines() if line.startswith("ofjax")]
        assert code == 2, f"{name}: exit {code}\n{err[-2000:]}"
        assert "Traceback" not in err and len(lines) == 1 and ERROR_LINE.match(lines[0]), err
        assert BAD[name][1] in lines[0] if name in BAD else "--out" in lines[0], lines[0]
        assert not (tmp_path / name).exists()
