"""Config files and overrides: the shipped configs hold the paper's table, overrides are typed by
the field they replace, and `ofjax run` layers config < given flags < --set."""
import numpy as np
import pytest

from experiments import cli, cli_args

from experiments.eval import configs, runner
from ofjax.manager import default_params


@pytest.mark.parametrize("name", ["hm3d-like", "mp3d-like", "ovon-like"])
def test_shipped_configs_hold_the_papers_setup(name):
    exp = configs.load(name)
    assert exp.run["split"] == name and exp.run["episodes"] == "benchmark"
    assert (exp.run["width"], exp.run["height"], exp.run["max_steps"]) == (640, 480, 500)
    paper = default_params()  # the paper's appendix table, as the manager encodes it
    for field, value in exp.manager.items():
        assert value == pytest.approx(float(np.asarray(getattr(paper, field)))), field
    assert {"tau_merge", "r_clear", "r_near", "t_stall", "eps_stall", "p_presence",
            "g_min"} <= set(exp.manager)
    from sims.perception import PERCEPTION_DEFAULTS
    assert exp.perception == pytest.approx(PERCEPTION_DEFAULTS)  # every field, the defaults


def test_perception_overrides_reach_the_run_and_its_variants():
    """A bare perception field resolves to its section; the run's value reaches each variant
    under the method's own (oracle_vlm: perfect perception) and a grid point's wins."""
    exp = configs.load("hm3d-like", ["seg_miss=0.3", "perception.verify_false_accept=0.1"])
    assert exp.perception["seg_miss"] == 0.3 and exp.perception["verify_false_accept"] == 0.1
    cfg = runner.RunConfig(**dict(exp.run_kwargs(), episodes=4),
                           method=("openfrontier", "oracle_vlm"),
                           grid=({"seg_false": 0.5},))
    got = {v.method: v.perception(dict(cfg.perception)) for v in cfg.variants()}
    assert float(got["openfrontier"].seg_miss) == pytest.approx(0.3)
    assert float(got["openfrontier"].seg_false) == pytest.approx(0.5)
    assert float(got["oracle_vlm"].seg_miss) == 0.0
    assert float(got["oracle_vlm"].seg_false) == pytest.approx(0.5)  # the point wins
    v = cfg.variants()[0]
    assert v.tags()["point"] == {"perception.seg_false": 0.5}
    with pytest.raises(ValueError, match="not in"):
        runner.RunConfig(episodes=4, perception={"seg_miss": 2.0})


def test_overrides_are_typed_by_their_field():
    exp = configs.load("hm3d-like", ["run.episodes=12", "manager.t_stall=20",
                                     "manager.tau_merge=2", "run.vlm=oracle,constant",
                                     "run.vlm_service=true"])
    assert exp.run["episodes"] == 12 and exp.manager["t_stall"] == 20
    assert isinstance(exp.manager["tau_merge"], float) and exp.manager["tau_merge"] == 2.0
    assert exp.run["vlm"] == ("oracle", "constant") and exp.run["vlm_service"] is True


@pytest.mark.parametrize("override, message", [
    ("run.nope=1", "unknown field 'run.nope'"), ("manager.t_stall=1.5", "not an integer"),
    ("loop.x=1", "SECTION.FIELD"), ("run.width", "SECTION.FIELD=VALUE"),
    ("run.episodes=many", "not an integer"), ("run.out=x", "unknown field 'run.out'")])
def test_bad_overrides_name_the_field(override, message):
    with pytest.raises(ValueError, match=message):
        configs.load("hm3d-like", [override])


def test_bad_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nwidth = 'wide'\n")
    with pytest.raises(ValueError, match="bad.toml: run.width"):
        configs.load(str(bad))
    bad.write_text("[planner]\nx = 1\n")
    with pytest.raises(ValueError, match=r"unknown table \[planner\]"):
        configs.load(str(bad))
    bad.write_text("[run\n")
    with pytest.raises(ValueError, match="bad.toml"):
        configs.load(str(bad))
    with pytest.raises(ValueError, match="hm3d-like"):  # the message lists the shipped ones
        configs.load("no-such-config")


def _kwargs(argv):
    args = cli.build_parser().parse_args(argv)
    return cli_args.run_config_kwargs(args, cli_args.given_flags(args.parser, argv[1:]))


def test_run_layers_config_flags_and_sets():
    kw = _kwargs(["run", "--config", "mp3d-like"])
    assert (kw["width"], kw["split"], kw["episodes"]) == (640, "mp3d-like", 2195)
    # a flag given beside the config wins, also when it equals the flag's default
    kw = _kwargs(["run", "--config", "mp3d-like", "--resolution", "160x120", "--episodes", "3"])
    assert (kw["width"], kw["height"], kw["episodes"]) == (160, 120, 3)
    kw = _kwargs(["run", "--config", "mp3d-like", "--episodes", "3",
                  "--set", "run.episodes=5", "--set", "manager.r_clear=0.7"])
    assert kw["episodes"] == 5 and kw["manager"]["r_clear"] == 0.7
    assert kw["manager"]["tau_merge"] == 1.8
    kw = _kwargs(["run", "--episodes", "3"])  # no config: every flag, as before
    assert kw["vlm"] == "oracle" and kw["width"] == 160 and kw["manager"] == {}


def test_run_config_applies_manager_overrides():
    from experiments.eval.runner import RunConfig
    cfg = RunConfig(manager={"t_stall": 30, "tau_merge": 2.5})
    p = cfg.manager_params()
    assert p.t_stall.dtype == np.int32 and int(p.t_stall) == 30
    assert float(p.tau_merge) == 2.5 and float(p.r_clear) == float(default_params().r_clear)
    with pytest.raises(ValueError, match="unknown ManagerParams field 'nope'"):
        RunConfig(manager={"nope": 1})


def test_run_config_checks_the_network_fields():
    with pytest.raises(ValueError, match="run.network_frames"):
        runner.RunConfig(network_frames=0)
    with pytest.raises(ValueError, match="run.network_dtype"):
        runner.RunConfig(network_dtype="float16")
