"""The package layout: the layers import only downwards, and the old flat module names
still import (the same module objects)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import exutorso

PKG = Path(exutorso.__file__).parent
# layer -> the layers (and leaf modules of the face) it may import from
ALLOWED = {
    "geometry": {"geometry", "validation"},
    "mechanics": {"geometry", "mechanics", "validation"},
    "solve": {"geometry", "mechanics", "solve", "validation"},
    "analysis": {"geometry", "mechanics", "solve", "analysis", "validation", "report.progress"},
}


def _imports(path: Path) -> list[str]:
    """Absolute names of the exutorso modules a file imports."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(PKG.parent).with_suffix("")
    pkg = list(rel.parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names = [f"{mod}.{a.name}" for a in node.names]    # a module or a name in one
            out += [n for n in names if n.startswith("exutorso")]
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.startswith("exutorso")]
    return out


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_layers_import_only_downwards(layer):
    bad = []
    for f in sorted((PKG / layer).glob("*.py")):
        for name in _imports(f):
            parts = name.split(".")[1:]
            if not parts:
                bad.append(f"{f.name}: imports the package exutorso itself")
                continue
            if parts[0] not in ALLOWED[layer] and ".".join(parts[:2]) not in ALLOWED[layer]:
                bad.append(f"{f.name}: {name}")
    assert not bad, f"exutorso/{layer} imports upwards: {bad}"


def test_old_flat_module_names_are_the_moved_modules():
    for old, new in exutorso.MOVED_MODULES.items():
        a = importlib.import_module(f"exutorso.{old}")
        b = importlib.import_module(f"exutorso.{new}")
        assert a is b, old
        assert not (PKG / f"{old}.py").exists(), f"exutorso/{old}.py is back beside exutorso/{new.replace('.', '/')}.py"
    from exutorso.mesh import TetMesh                    # a name through the old path
    from exutorso.geometry.mesh import TetMesh as T2
    assert TetMesh is T2


ROOT = Path(__file__).resolve().parents[1]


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
