"""The one-way import graph of docs/DESIGN.md, checked statically (AST) and at runtime.

ofjax (the method) never imports sims, policies or experiments; sims and policies never import
ofjax or experiments; policies never imports sims; weightio (shared by ofjax and policies)
imports none of the four, sparse_batch (vmap-aware control flow) none of the project; robot
(the method on a real robot) imports ofjax and policies but never sims or experiments. Imports
anywhere in a file count (inside functions, under ``if TYPE_CHECKING``), and so do
``importlib.import_module("...")`` and ``__import__("...")`` with a literal name.
"""
import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "ofjax": {"sims", "policies", "experiments"},
    "sims": {"ofjax", "experiments"},
    "policies": {"ofjax", "experiments", "sims"},
    "weightio": {"ofjax", "experiments", "sims", "policies"},
    "sparse_batch": {"ofjax", "experiments", "sims", "policies", "weightio", "robot"},
    "robot": {"sims", "experiments"},
}
OUTSIDE = "<beyond top level>"


def module_parts(path: Path) -> list[str]:
    """Dotted module name of a repo file, as parts; a package's __init__ is the package."""
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def imported_modules(source: str, parts: list[str], is_package: bool) -> list[tuple[str, int]]:
    """(absolute dotted module name, line) of every import in ``source`` of module ``parts``.

    Relative imports are resolved against the module's package; one that climbs above the top
    level gives OUTSIDE.
    """
    package = parts if is_package else parts[:-1]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                out.append((node.module, node.lineno))
                continue
            keep = len(package) - (node.level - 1)
            if keep <= 0:
                out.append((OUTSIDE, node.lineno))
                continue
            base = package[:keep] + (node.module.split(".") if node.module else [])
            out.append((".".join(base), node.lineno))
        elif isinstance(node, ast.Call) and node.args:
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            arg = node.args[0]
            if (name in ("import_module", "__import__") and isinstance(arg, ast.Constant)
                    and isinstance(arg.value, str) and not arg.value.startswith(".")):
                out.append((arg.value, node.lineno))
    return out


def package_files(pkg: str) -> list[Path]:
    return sorted(p for p in (REPO / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def test_resolver_on_synthetic_sources():
    src = "\n".join([
        "import numpy as np, sims.house",
        "from . import camera",
        "from .. import frontiers",
        "from ..reference.manager import x",
        "from ... import sims",
        "def f():",
        "    import policies.mapping_planner",
        "    importlib.import_module('experiments.eval.loop')",
        "    __import__('sims')",
    ])
    got = [m for m, _ in imported_modules(src, ["ofjax", "reference", "frontiers"], False)]
    assert sorted(got) == sorted([
        "numpy", "sims.house", "ofjax.reference", "ofjax", "ofjax.reference.manager", OUTSIDE,
        "policies.mapping_planner", "experiments.eval.loop", "sims"])
    got = [m for m, _ in imported_modules("from . import camera", ["ofjax"], True)]
    assert got == ["ofjax"]


@pytest.mark.parametrize("pkg", sorted(FORBIDDEN))
def test_import_direction(pkg):
    files = package_files(pkg)
    assert files, f"no .py files under {pkg}/"
    bad = []
    for path in files:
        parts = module_parts(path)
        found = imported_modules(path.read_text(), parts, path.name == "__init__.py")
        for name, line in found:
            top = name.split(".")[0]
            if top in FORBIDDEN[pkg] or name == OUTSIDE:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    assert not bad, f"{pkg} must not import {sorted(FORBIDDEN[pkg])}:\n" + "\n".join(bad)


def import_graph() -> dict[str, set[str]]:
    """{module: the project modules it imports} over every package (imports anywhere in a file
    count, as above); ``from pkg import mod`` names the module ``pkg.mod`` where it is one."""
    files = [p for pkg in sorted(FORBIDDEN) + ["experiments"] for p in package_files(pkg)]
    names = {".".join(module_parts(p)): p for p in files}
    graph = {}
    for name, path in names.items():
        found = imported_modules(path.read_text(), name.split("."), path.name == "__init__.py")
        graph[name] = {m for m, _ in found if m in names and m != name}
    for name, path in names.items():  # from experiments import cli: the module experiments.cli
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                graph[name] |= {f"{node.module}.{a.name}" for a in node.names
                                if f"{node.module}.{a.name}" in names} - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_on_a_synthetic_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}, "f": set()}
    assert cycles(graph) == [["a", "b", "c"]]


def test_no_import_cycles():
    """No module imports itself back through others, lazily inside a function or not: the
    subcommands take the command line's pieces from experiments.cli_args and raise
    experiments.errors' exceptions, never importing experiments.cli."""
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def run_python(code: str) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter at the repo root (on the CPU unless JAX_PLATFORMS says
    otherwise); fails the test if it exits non-zero."""
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def test_method_modules_load_no_world_or_policy_at_runtime():
    code = ("import json, sys\n"
            "import ofjax.agent, ofjax.manager, ofjax.frontiers, ofjax.som, ofjax.prompts\n"
            "tops = ('sims', 'policies', 'experiments')\n"
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in tops)))\n")
    proc = run_python(code)
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert loaded == [], f"importing the method modules loaded {loaded}"


def test_importing_any_module_starts_no_jax_backend():
    # Spawned worker processes (house generation) re-import the parent's __main__; a module
    # that computes a JAX array at import makes each worker claim its own share of a GPU.
    code = ("import importlib, pkgutil\n"
            "from jax._src import xla_bridge\n"
            f"for pkg in {sorted(FORBIDDEN)!r} + ['experiments']:\n"
            "    path = importlib.import_module(pkg).__path__\n"
            "    for m in pkgutil.walk_packages(path, pkg + '.'):\n"
            "        importlib.import_module(m.name)\n"
            "        assert not xla_bridge.backends_are_initialized(), m.name\n")
    run_python(code)
