"""Packaging: only `deconf` lands in site-packages; the bare folder names are never importable."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_bare_folder_names_not_importable(tmp_path):
    code = (
        "import importlib.util, deconf, deconf.models, deconf.checks, deconf.il\n"
        "bad = [n for n in ('models', 'checks', 'il') if importlib.util.find_spec(n) is not None]\n"
        "assert not bad, bad\n"
        "assert deconf.models.__name__ == 'deconf.models'\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)


def test_wheel_contains_only_the_deconf_package(tmp_path):
    pytest.importorskip("setuptools")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("deconf-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops <= {"deconf", next(t for t in tops if t.endswith(".dist-info"))}, tops
    for pkg in ("deconf/models/ppca.py", "deconf/checks/__init__.py", "deconf/il/expert.py",
                "deconf/il/assets/hopper_sac_actor.safetensors"):
        assert pkg in names


def test_models_import_only_torch_and_pyro(tmp_path):
    code = (
        "import sys, deconf.models\n"
        "bad = [m for m in ('deconf.il', 'deconf.checks', 'gymnasium', 'arviz', 'matplotlib') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)


def test_public_names_are_the_functions_whatever_is_imported_first(tmp_path):
    """``deconf.substitute`` is the function, defined in a private module that no attribute of ``deconf``
    shadows (as scikit-learn's ``_pca.py`` and ``PCA``), whether or not that module was imported before."""
    code = (
        "import inspect, deconf\n"
        "import deconf._substitute, deconf.effects, deconf.checks\n"
        "assert inspect.isfunction(deconf.substitute), deconf.substitute\n"
        "assert deconf.substitute.__module__ == 'deconf._substitute', deconf.substitute.__module__\n"
        "assert deconf.load is deconf._substitute.load and deconf.Substitution is deconf._substitute.Substitution\n"
        "assert deconf.compare is deconf.checks.compare and inspect.isfunction(deconf.compare)\n"
        "missing = [n for n in deconf.__all__ if not hasattr(deconf, n)]\n"
        "assert not missing, missing\n"
        "assert type(deconf) is type(inspect)  # a plain module: nothing patches the package\n"
    )
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)


# ---------------------------------------------------------------------------------------------- import graph
def _package_dirs() -> dict[str, Path]:
    """Package name -> folder, from pyproject's ``package-dir`` (deconf -> deconf/, deconf.models -> models/, ...)."""
    import tomllib

    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = {name: ROOT / folder for name, folder in setuptools["package-dir"].items()}
    for name in setuptools["packages"]:  # a package without an entry lives under its parent's folder
        if name not in dirs:
            parent, _, leaf = name.rpartition(".")
            dirs[name] = dirs[parent] / leaf
    return dirs


def _project_modules() -> dict[str, tuple[Path, bool]]:
    """Every project module: name -> (file, is a package ``__init__``)."""
    modules = {}
    for pkg, folder in _package_dirs().items():
        for path in sorted(folder.glob("*.py")):
            if path.name == "__init__.py":
                modules[pkg] = (path, True)
            else:
                modules[f"{pkg}.{path.stem}"] = (path, False)
    return modules


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports, from every ``import`` statement in its source (at module level,
    inside functions and under ``if TYPE_CHECKING``). ``from pkg import name`` points at ``pkg.name`` when that is
    a module, else at ``pkg``; relative imports are resolved against the importing module's package."""
    import ast

    modules = _project_modules()
    graph: dict[str, set[str]] = {}
    for name, (path, is_package) in modules.items():
        package = name if is_package else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                for a in node.names:
                    targets.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
        resolved = set()
        for t in targets:
            while t and t not in modules:  # `import deconf.models.ppca.x` style: the longest project module
                t = t.rpartition(".")[0]
            if t and t != name:
                resolved.add(t)
        graph[name] = resolved
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_import_graph_sees_every_package_and_the_known_edges():
    graph = import_graph()
    for pkg in ("deconf", "deconf.models", "deconf.checks", "deconf.il"):
        assert pkg in graph
    assert "deconf.models.base" in graph["deconf.models.ppca"]  # a relative import
    assert "deconf.models" in graph["deconf.checks.heldout"]  # `from deconf.models import MODELS`
    assert "deconf.checks.heldout" in graph["deconf.checks.compare"]


def test_no_two_project_modules_import_each_other():
    graph = import_graph()
    mutual = sorted({tuple(sorted((a, b))) for a, targets in graph.items() for b in targets if a in graph.get(b, ())})
    assert not mutual, f"modules that import each other (also via function-level imports): {mutual}"


def test_project_import_graph_has_no_cycle():
    cycles = _cycles(import_graph())
    assert not cycles, f"import cycles (also via function-level imports): {cycles}"


def test_io_is_format_only():
    """``deconf.io`` (file formats) imports no other project module; the objects it stores import it."""
    graph = import_graph()
    assert graph["deconf.io"] == set(), graph["deconf.io"]
    assert "deconf.io" in graph["deconf._substitute"] and "deconf.io" in graph["deconf.il.bc"]


def test_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
