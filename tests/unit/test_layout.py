"""The package layout: the import graph of ``exutorso`` and its plugins is a tree (no
cycles, counting every import of a module, those inside functions too), the layers import
only downwards, only the Exudyn engine backend imports exudyn, and nothing in the package
is found by an import hook or shadowed by a name."""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

import pytest

import exutorso

PKG = Path(exutorso.__file__).parent
ROOT = PKG.parent
PLUGINS = ROOT / "plugins"
# layer -> the layers (and leaf modules of the face) it may import from
ALLOWED = {
    "geometry": {"geometry", "validation"},
    "mechanics": {"geometry", "mechanics", "validation"},
    "solvers": {"geometry", "mechanics", "solvers", "validation"},
    "analysis": {"geometry", "mechanics", "solvers", "analysis", "validation", "report.progress"},
}
#: the one module that may import the engine (plugins are pure physics; docs/theory.md)
ENGINE_MODULES = ("plugins.engines.exudyn_engine",)


def _modules() -> dict[str, Path]:
    """Module name -> file, for the package and its plugins (the plugins under the folder's
    name, ``plugins``, whatever name they install under)."""
    out = {}
    for top in (PKG, PLUGINS):
        for f in top.rglob("*.py"):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = f
    return out


MODULES = _modules()
ALIASES = {"exutorso_plugins": "plugins"}  # the installed name of the plugins folder


def _canonical(name: str) -> str:
    head, _, tail = name.partition(".")
    return ALIASES.get(head, head) + ("." + tail if tail else "")


def _imported(path: Path, module: str) -> list[str]:
    """Every absolute name a module imports (``from a import b``: ``a.b``), at any depth of
    the file (inside functions too)."""
    pkg = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else [])) \
                if node.level else node.module or ""
            out += [f"{base}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names]
    return [_canonical(n) for n in out]


def _resolve(name: str) -> str | None:
    """The module of ours that ``name`` (a module or a name in one) is, if any."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of ours it imports."""
    graph = {}
    for mod, f in MODULES.items():
        targets = set()
        for name in _imported(f, mod):
            r = _resolve(name)
            if r and r != mod and not mod.startswith(r + "."):   # a module's own package is not an edge
                targets.add(r)
        graph[mod] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), and self-loops."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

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
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph)))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def test_the_import_graph_has_no_cycle():
    graph = import_graph()
    assert sum(map(len, graph.values())) > 100    # the graph is read at all
    found = cycles(graph)
    assert not found, "import cycles (every import counts, those inside functions too): " + "; ".join(
        " <-> ".join(c) for c in found)


def test_the_cycle_finder_finds_a_cycle_inside_functions(tmp_path):
    """The test above would see a cycle made only by an import inside a function."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from .x import y\n    import exutorso.case\n")
    assert set(_imported(f, "exutorso.m")) >= {"exutorso.x.y", "exutorso.case"}


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_layers_import_only_downwards(layer):
    bad = []
    for mod, f in sorted(MODULES.items()):
        if not mod.startswith(f"exutorso.{layer}"):
            continue
        for name in _imported(f, mod):
            if not name.startswith("exutorso"):
                continue
            parts = name.split(".")[1:]
            if not parts:
                bad.append(f"{f.name}: imports the package exutorso itself")
            elif parts[0] not in ALLOWED[layer] and ".".join(parts[:2]) not in ALLOWED[layer]:
                bad.append(f"{f.name}: {name}")
    assert not bad, f"exutorso/{layer} imports upwards: {bad}"


def test_only_the_exudyn_backend_imports_the_engine():
    """Joints, materials, loads, supports and subjects are pure physics, and so is the
    package: only the Exudyn engine backend imports exudyn (at any depth of its file)."""
    offenders = [mod for mod, f in sorted(MODULES.items())
                 if not mod.startswith(ENGINE_MODULES)
                 and any(n.split(".")[0] == "exudyn" for n in _imported(f, mod))]
    assert offenders == []
    assert any(n.split(".")[0] == "exudyn" for mod, f in MODULES.items() if mod.startswith(ENGINE_MODULES)
               for n in _imported(f, mod))


def test_no_import_hook_and_no_shadowed_subpackage():
    """``exutorso`` installs no import hook, and its attributes are its subpackages where a
    subpackage has the name (``exutorso.study.read_table`` works)."""
    assert not [f for f in sys.meta_path if type(f).__module__.startswith("exutorso")]
    for sub in ("study", "design", "geometry", "mechanics", "solvers", "analysis", "report"):
        m = importlib.import_module(f"exutorso.{sub}")
        assert getattr(exutorso, sub) is m, sub
    assert callable(exutorso.study.read_table)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("exutorso.mesh")       # a name of the flat layout of an earlier release


def test_one_version():
    from exutorso._version import __version__

    assert exutorso.__version__ == __version__
    assert "version" not in (ROOT / "pyproject.toml").read_text().split("[project]")[1].split("\n[")[0].replace(
        'dynamic = ["version"]', "")


def test_every_package_folder_is_installed():
    """pyproject.toml lists the packages by hand (the folder plugins/ installs as
    exutorso_plugins, which packages.find cannot map): the list names every package folder."""
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = {name: ROOT / folder for name, folder in tool["package-dir"].items()} | {"exutorso": PKG}
    found = set()
    for top, folder in dirs.items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder).parts
            found.add(".".join((top, *rel)))
    assert found == set(tool["packages"]), (f"missing from [tool.setuptools] packages: {sorted(found - set(tool['packages']))}; "
                                            f"listed but not a package folder: {sorted(set(tool['packages']) - found)}")


def test_plugins_install_as_exutorso_plugins():
    """The built-in plugins are the package exutorso_plugins (a top-level "plugins" would clash
    with other distributions): every entry point names it, and no file imports "plugins"."""
    from importlib.metadata import distribution

    import exutorso_plugins

    assert Path(exutorso_plugins.__file__).parent.name in ("plugins", "exutorso_plugins")
    eps = [ep for ep in distribution("exutorso").entry_points if ep.group.startswith("exutorso.")]
    assert eps and all(ep.value.startswith("exutorso_plugins.") for ep in eps), [ep.value for ep in eps]
    bad = []
    for folder in ("exutorso", "plugins", "tests", "scripts", "benchmarks"):
        for f in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(f.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                bad += [f"{f.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] == "plugins"]
    assert bad == [], f"import the built-in plugins as exutorso_plugins: {bad}"
