"""The package as a user installs it: a wheel built from this tree, installed into an empty
folder and imported from another folder with only that folder on the path (the source tree out
of reach), where every data file the packages read next to their modules loads: the splits, the
vocabulary, the experiment configs, the prompt sets and the shipped PointNav weights.

.ci/run goes further (a fresh venv with the dependencies, one tiny episode); this test needs no
registry and runs no compiled loop.
"""
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.specifiers import SpecifierSet

from experiments.eval import configs, runner
from ofjax import prompts
from sims import splits, vocabulary

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PACKAGES = [p.rstrip("*") for p in PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]]
# Files beside the modules that are not package data: device scripts, run from a checkout.
NOT_DATA = (".py", ".pyc", ".sh")

# Runs in the installed copy: every loader goes through its own module's path.
PROBE = """
import dataclasses, json, sys
import jax
import experiments, ofjax, policies, robot, sims, sparse_batch, weightio
from experiments.eval import configs, runner
from ofjax import prompts
from sims import splits, vocabulary
params, policy = runner.controller_weights(runner.SHIPPED_POINTNAV)
print(json.dumps({
    "modules": {m.__name__: m.__file__ for m in (experiments, ofjax, policies, robot, sims,
                                                 sparse_batch, weightio)},
    "splits": {n: splits.load_split(n).name for n in splits.available()},
    "vocabulary": [vocabulary.VERSION, len(vocabulary.NAMES)],
    "configs": {n: [configs.load(n).run, configs.load(n).manager] for n in configs.available()},
    "prompt_sets": {n: prompts.load_prompt_set(n).version for n in prompts.available_prompt_sets()},
    "weights": [runner.SHIPPED_POINTNAV, dataclasses.asdict(policy),
                sum(x.size for x in jax.tree.leaves(params))],
}))
"""


def source_data_files() -> dict[str, bytes]:
    """{path relative to the repo: contents} of every data file under the packages."""
    out = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts and path.suffix not in NOT_DATA:
                out[path.relative_to(REPO).as_posix()] = path.read_bytes()
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A folder holding the wheel's files, installed with pip (no dependencies, no registry)."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"  # a copy, so the build's build/ and egg-info stay out of the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for package in PACKAGES:
        shutil.copytree(REPO / package, src / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"),
                          str(src)], check=True, cwd=tmp)
    (wheel,) = (tmp / "dist").glob("ofjax-*.whl")
    site = tmp / "site"
    subprocess.run(pip + ["install", "--no-deps", "--no-index", "--target", str(site),
                          str(wheel)], check=True, cwd=tmp)
    return site


def test_the_wheel_holds_every_data_file(installed):
    """Each data file under the packages is in the installed tree, byte for byte."""
    expected = source_data_files()
    assert "policies/weights/pointnav_mjx/config.json" in expected  # the walk sees the weights
    missing = [p for p in expected if not (installed / p).is_file()]
    assert not missing, f"the wheel lacks {missing}"
    assert [p for p in expected if (installed / p).read_bytes() != expected[p]] == []


def test_the_installed_package_loads_its_data_from_another_folder(installed, tmp_path):
    """From an empty folder, with only the install on PYTHONPATH, every package is the installed
    copy and every shipped split, config, prompt set, the vocabulary and the PointNav weights
    load, the same as from the source tree."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(installed), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", PROBE], cwd=tmp_path, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    outside = {m: f for m, f in got["modules"].items() if not Path(f).is_relative_to(installed)}
    assert not outside, f"imported from outside the install: {outside}"
    assert got["splits"] == {n: splits.load_split(n).name for n in splits.available()}
    assert len(got["splits"]) >= 3
    assert got["vocabulary"] == [vocabulary.VERSION, len(vocabulary.NAMES)]
    assert sorted(got["configs"]) == configs.available() and got["configs"]
    assert all(run for run, _ in got["configs"].values())  # each config file's [run] table read
    assert got["prompt_sets"] == {n: prompts.load_prompt_set(n).version
                                  for n in prompts.available_prompt_sets()}
    path, policy, size = got["weights"]
    assert Path(path).is_relative_to(installed)
    assert Path(path).relative_to(installed) == Path(runner.SHIPPED_POINTNAV).relative_to(REPO)
    assert policy == json.loads((Path(runner.SHIPPED_POINTNAV) / "config.json").read_text())
    assert size > 10**6  # the ResNet-18 policy's parameters, not an empty tree


def test_the_gpu_extras_bring_cuda_jax_in_the_supported_range():
    """`pip install '.[cuda12]'` (the README's GPU line) asks for jax's own CUDA extra over
    exactly the jax versions the project supports, and CI's constraints pin a jax in them."""
    deps = PYPROJECT["project"]["dependencies"]
    (jax_dep,) = [d for d in deps if d.startswith("jax")]
    supported = jax_dep[len("jax"):]
    extras = PYPROJECT["project"]["optional-dependencies"]
    for cuda in ("cuda12", "cuda13"):
        assert extras[cuda] == [f"jax[{cuda}]{supported}"]
    pins = (REPO / "constraints" / "ci.txt").read_text().splitlines()
    (pinned,) = [p for p in pins if p.startswith("jax==")]
    assert pinned[len("jax=="):] in SpecifierSet(supported)
