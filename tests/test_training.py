"""The shared training loop (experiments.train.training.run): resume, checkpoints and the stop at the
first non-finite gradient norm, on a toy state so that no network is compiled."""
import json
import time

import jax.numpy as jnp
import numpy as np
import pytest

from experiments.train import training
def _run(out, step, iterations=6, checkpoint_every=2, minutes=5.0):
    state = {"w": jnp.zeros(3), "iteration": jnp.int32(0)}
    return training.run(str(out), state, step, iterations=iterations, minutes=minutes,
                        checkpoint_every=checkpoint_every, t_start=time.perf_counter(),
                        count=("samples", 8, "samples_per_s"), postfix=lambda s: {},
                        progress=False)


def _rows(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_resumes_from_the_last_checkpoint(tmp_path):
    def step(state, it):
        return {**state, "w": state["w"] + 1.0}, {"grad_norm": 1.0}

    done = _run(tmp_path, step, iterations=4)
    assert done.iterations == 4 and float(done.state["w"][0]) == 4.0
    again = _run(tmp_path, step, iterations=6)
    assert again.start_iteration == 4 and float(again.state["w"][0]) == 6.0
    assert [r["iteration"] for r in _rows(tmp_path)] == [1, 2, 3, 4, 5, 6]


def test_a_slow_first_iteration_does_not_end_a_short_budget(tmp_path):
    # the first iteration stands for a compile: far longer than the budget's margin allows
    # twice over, yet the later (fast) iterations fit
    def step(state, it):
        time.sleep(0.6 if it == 0 else 0.01)
        return {**state, "w": state["w"] + 1.0}, {"grad_norm": 1.0}

    done = _run(tmp_path, step, iterations=5, minutes=1.0 / 60)
    assert done.iterations == 5 and done.times and max(done.times) < 0.3


def test_the_budget_stops_the_run_with_a_checkpoint(tmp_path):
    def step(state, it):
        time.sleep(0.2)
        return {**state, "w": state["w"] + 1.0}, {"grad_norm": 1.0}

    done = _run(tmp_path, step, iterations=50, checkpoint_every=100, minutes=1.0 / 60)
    assert 2 <= done.iterations < 6
    again = _run(tmp_path, step, iterations=done.iterations)
    assert again.start_iteration == done.iterations


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_gradient_norm_stops_the_run_and_keeps_the_last_good_checkpoint(
        tmp_path, bad):
    def step(state, it):  # iteration 3 (it == 2) writes garbage into the params
        w = state["w"] + (bad if it == 2 else 1.0)
        return {**state, "w": w}, {"grad_norm": bad if it == 2 else 1.0}

    with pytest.raises(training.TrainingDiverged, match="iteration 3.*iteration 2"):
        _run(tmp_path, step)
    rows = _rows(tmp_path)
    assert len(rows) == 3 and not np.isfinite(rows[-1]["grad_norm"])
    resumed = _run(tmp_path, lambda s, it: ({**s, "w": s["w"] + 1.0}, {"grad_norm": 1.0}))
    assert resumed.start_iteration == 2 and float(resumed.state["w"][0]) == 6.0


def test_a_diverged_run_is_one_error_line_and_exit_status_1(tmp_path, monkeypatch, capsys):
    from experiments import cli
    from experiments.train import train_pointnav
    def diverge(cfg, out, progress=True):
        raise training.TrainingDiverged("iteration 3: the gradient norm is nan")
    monkeypatch.setattr(train_pointnav, "train", diverge)
    assert cli.main(["pointnav", "train", "--out", str(tmp_path), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "ofjax: error: iteration 3: the gradient norm is nan"
