"""`ofjax sweep`: grids parse and expand, traced points run side by side in one program whose
rows equal the points run one by one, structural values get their own run folders."""
import json

import pytest

from experiments import cli, cli_args

from experiments.eval import configs, sweep
TINY = ["--set", "run.episodes=2", "--set", "run.max_steps=24", "--set", "run.width=64",
        "--set", "run.height=48", "--set", "run.plots=0", "--no-progress"]
# the same through the flags `sweep` shares with `run`
TINY_FLAGS = ["--episodes", "2", "--max-steps", "24", "--resolution", "64x48", "--set",
              "run.plots=0", "--no-progress"]


def test_grid_parses_typed_values_and_expands():
    fields = sweep.parse_grid(["manager.tau_merge=1,2.5", "manager.t_stall=10,20",
                               "run.method=openfrontier,no_gain"])
    assert fields[0] == ("manager.tau_merge", (1.0, 2.5))
    assert fields[1] == ("manager.t_stall", (10, 20))
    assert fields[2] == ("run.method", ("openfrontier", "no_gain"))
    points = sweep.grid_points(fields)
    assert len(points) == 8 and points[0] == {"manager.tau_merge": 1.0, "manager.t_stall": 10,
                                             "run.method": "openfrontier"}
    listed = sweep.grid_points(fields[:2], listed=True)
    assert listed == [{"manager.tau_merge": 1.0, "manager.t_stall": 10},
                      {"manager.tau_merge": 2.5, "manager.t_stall": 20}]
    assert sweep.traced("manager.g_min") and sweep.traced("run.vlm")
    assert not sweep.traced("run.max_steps")


@pytest.mark.parametrize("grid, message", [
    ([], "at least one --grid"), (["manager.tau_merge="], "no values"),
    (["manager.t_stall=1.5"], "not an integer"), (["manager.nope=1"], "unknown field"),
    (["manager.g_min=1", "manager.g_min=2"], "given twice")])
def test_bad_grids_are_one_clear_error(grid, message):
    with pytest.raises(ValueError, match=message):
        sweep.parse_grid(grid)


def test_listed_grids_need_equal_lengths():
    with pytest.raises(ValueError, match="as many values"):
        sweep.grid_points(sweep.parse_grid(["manager.g_min=1,2", "manager.r_near=1"]), True)


def test_a_bare_field_name_is_the_one_field_of_that_name(monkeypatch, capsys):
    assert sweep.parse_grid(["tau_merge=1,2"]) == [("manager.tau_merge", (1.0, 2.0))]
    assert configs.parse_override("max_steps=9") == ("run.max_steps", "9")
    with pytest.raises(ValueError, match="'tau': no section has this field"):
        sweep.parse_grid(["tau=1,2"])
    fields = configs.run_fields()  # a run field named like a threshold: the name is ambiguous
    monkeypatch.setattr(configs, "run_fields", lambda: {**fields, "tau_merge": 1.0})
    assert cli.main(["sweep", "hm3d-like", "--grid", "tau_merge=1,2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ofjax: error: ")
    assert "'tau_merge' names several fields: run.tau_merge, manager.tau_merge" in err
    assert sweep.parse_grid(["manager.tau_merge=1"]) == [("manager.tau_merge", (1.0,))]


def _experiment(argv):
    args = cli.build_parser().parse_args(argv)
    args.argv = argv
    given = cli_args.given_flags(args.parser, argv[1:])
    return cli_args.experiment(args, cli_args.RUN_FLAGS_SHARED, given)


def test_runs_flags_override_the_config_and_set_overrides_them():
    config = configs.load("mp3d-like").run
    exp = _experiment(["sweep", "mp3d-like", "--grid", "g_min=1", "--episodes", "3",
                       "--resolution", "64x48", "--seed", "4", "--max-steps", "30",
                       "--set", "seed=5"])
    assert [exp.run[k] for k in ("episodes", "width", "height", "seed", "max_steps")] == [
        3, 64, 48, 5, 30]
    exp = _experiment(["sweep", "mp3d-like", "--grid", "g_min=1", "--episodes", "benchmark"])
    assert exp.run["episodes"] == 2195  # the split's validation size
    assert {k: exp.run.get(k) for k in ("width", "height", "seed", "max_steps")} == {
        k: config.get(k) for k in ("width", "height", "seed", "max_steps")}  # not given
    assert exp.manager == configs.load("mp3d-like").manager


def test_cli_refuses_bad_sweeps(capsys):
    assert cli.main(["sweep", "hm3d-like", "--grid", "manager.nope=1,2"]) == 2
    assert "manager.nope" in capsys.readouterr().err
    assert cli.main(["sweep", "no-such-config", "--grid", "manager.g_min=1"]) == 2
    assert "no-such-config" in capsys.readouterr().err


@pytest.fixture(scope="module")
def traced_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "s"
    # two points (each run alone costs a compile): a threshold and a method that brings its
    # own simulated VLM, so both kinds of traced input differ between them
    # (bare field names: the one field of each name)
    argv = ["sweep", "hm3d-like", "--listed", "--grid", "tau_merge=1.0,2.5",
            "--grid", "method=openfrontier,nearest_frontier", "--out", str(out)] + TINY_FLAGS
    assert cli.main(argv) == 0
    return out


def test_traced_points_share_one_program_and_match_one_by_one(traced_sweep):
    index = json.loads((traced_sweep / "sweep.json").read_text())
    assert index["points"] == 2 and [r["folder"] for r in index["runs"]] == ["all"]
    run = index["runs"][0]
    assert run["variants"] == 2 and run["episodes"] == 4
    # one compile for the grid, one per point one after another
    assert run["identical_results"] and run["differing_rows"] == 0
    assert run["speedup"] > 0 and run["one_by_one"]["compile_seconds"] > 0
    text = (traced_sweep / "all" / "results.jsonl").read_text()
    rows = [json.loads(x) for x in text.splitlines()]
    points = {(r["method"], r["point"]["manager.tau_merge"]) for r in rows}
    assert points == {("openfrontier", 1.0), ("nearest_frontier", 2.5)}
    assert {r["vlm"] for r in rows if r["method"] == "nearest_frontier"} == {"constant"}
    # the same two episodes under every point
    assert len({(r["episode_id"], r["scene_id"]) for r in rows}) == 2
    summary = json.loads((traced_sweep / "all" / "summary.json").read_text())
    assert len(summary["per_variant"]) == 2
    run_cfg = json.loads((traced_sweep / "all" / "config.json").read_text())["run"]
    assert (run_cfg["episodes"], run_cfg["max_steps"], run_cfg["width"], run_cfg["height"]) == (
        2, 24, 64, 48)


def test_a_finished_sweep_is_not_overwritten(traced_sweep, capsys):
    assert cli.main(["sweep", "hm3d-like", "--grid", "manager.g_min=1",
                     "--out", str(traced_sweep)] + TINY) == 2
    assert "already holds a sweep" in capsys.readouterr().err


def test_structural_values_get_their_own_runs(tmp_path):
    out = tmp_path / "s"
    assert cli.main(["sweep", "hm3d-like", "--grid", "run.max_steps=12,24", "--grid",
                     "manager.r_near=0.2,0.5", "--out", str(out), "--no-compare"] + TINY) == 0
    index = json.loads((out / "sweep.json").read_text())
    assert [r["folder"] for r in index["runs"]] == ["max_steps=12", "max_steps=24"]
    for steps in (12, 24):
        rows = [json.loads(x) for x in
                (out / f"max_steps={steps}" / "results.jsonl").read_text().splitlines()]
        assert len(rows) == 4 and all(r["num_steps"] <= steps for r in rows)
        assert {r["point"]["run.max_steps"] for r in rows} == {steps}
        assert {r["point"]["manager.r_near"] for r in rows} == {0.2, 0.5}


def test_the_prediction_interval_is_a_traced_threshold():
    import jax
    import jax.numpy as jnp

    from experiments.eval import methods
    from ofjax import agent as ofa

    state = ofa.init(ofa.AgentConfig())
    rows = methods.stack_params([methods.manager_params("openfrontier", keyframe_interval=3),
                                 methods.manager_params("openfrontier")])
    keyframe = jax.jit(jax.vmap(lambda p, t: ofa.wants_keyframe(state, jnp.eye(4), t, p),
                                in_axes=(0, None)))
    assert keyframe(rows, 3).tolist() == [True, False]
    assert keyframe(rows, 6).tolist() == [True, True]
