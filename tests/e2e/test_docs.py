"""The documentation: README.md and docs/ build with MkDocs without a warning, and every
Python and shell example in them runs (tests/e2e/doc_examples.py says how examples are found
and marked).

Each page's examples run in a fresh temporary copy of the folders they use (cases/,
studies/, scripts/), so they write nothing into the repository; ``.venv`` there points at
the running environment, whose ``bin`` comes first on ``PATH`` (``exutorso``, ``python``).
Where a full example would take long, the page itself shows the coarse variant that runs
(for example ``--set tissue.n_tets=3000``): the test runs exactly what the page says.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import doc_examples as dx

ROOT = dx.ROOT
#: the folders copied into each page's working folder
COPIED = ("cases", "studies", "scripts")
#: at most this many blocks (and includes) may be marked not-run; each says why
MAX_NOT_RUN = 8
README_MAX_LINES = 250


def _parsed():
    out = {}
    for p in dx.pages():
        out[p.relative_to(ROOT).as_posix()] = dx.parse(p)
    return out


PARSED = _parsed()
NOT_RUN = [(b.where, b.not_run) for blocks, _ in PARSED.values() for b in blocks if b.not_run] + \
          [(f"{i.page}:{i.line} (include {i.path})", i.not_run) for _, incs in PARSED.values() for i in incs
           if i.not_run]
RUN_PAGES = [page for page, (blocks, _) in PARSED.items() if any(b.runs for b in blocks)]


def test_readme_is_short():
    n = len((ROOT / "README.md").read_text().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; at most {README_MAX_LINES} (the rest goes to docs/)"


@pytest.mark.parametrize("where,reason", NOT_RUN, ids=[w for w, _ in NOT_RUN])
def test_not_run(where, reason):
    """Each block marked not-run, listed in the summary (``-ra``) with its reason."""
    pytest.skip(f"not run: {where}: {reason}")


def test_not_run_blocks_are_few():
    listing = "\n".join(f"  {w}: {r}" for w, r in NOT_RUN)
    assert len(NOT_RUN) <= MAX_NOT_RUN, f"{len(NOT_RUN)} blocks are marked not-run (at most {MAX_NOT_RUN}):\n" \
                                        f"{listing}"


def test_includes_exist():
    for page, (_, includes) in PARSED.items():
        for inc in includes:
            assert (ROOT / inc.path).is_file(), f"{page}:{inc.line}: included file {inc.path} does not exist"


def _workdir(tmp_path: Path) -> tuple[Path, dict]:
    work = tmp_path / "repo"
    work.mkdir()
    for name in COPIED:
        shutil.copytree(ROOT / name, work / name, ignore=shutil.ignore_patterns("__pycache__"))
    (work / ".venv").symlink_to(sys.prefix, target_is_directory=True)
    # the run's own mesh cache (tests/conftest.py) is kept: the pages mesh the same subjects
    env = {k: v for k, v in os.environ.items()
           if k == "EXUTORSO_MESH_CACHE" or not k.startswith(("EXUTORSO_", "PYTEST_"))}
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(ROOT), env.get("PYTHONPATH", "")] if p)
    env["MPLBACKEND"] = "Agg"
    env.setdefault("EXUTORSO_MESH_CACHE", str(tmp_path / "mesh-cache"))
    env["CI"] = "true"
    return work, env


@pytest.mark.parametrize("page", RUN_PAGES)
def test_examples(page, tmp_path):
    """The page's Python and shell blocks, in order, in a temporary copy of the repository."""
    blocks = [b for b in PARSED[page][0] if b.runs]
    work, env = _workdir(tmp_path)
    spec = tmp_path / "blocks.json"
    dx.dump(blocks, spec)
    r = subprocess.run([sys.executable, str(Path(dx.__file__)), str(spec)], cwd=work, env=env,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=600)
    assert r.returncode == 0, f"an example of {page} failed:\n{r.stdout[-20000:]}"


TOML_BLOCKS = [b for blocks, _ in PARSED.values() for b in blocks if b.lang == "toml"]


@pytest.mark.parametrize("block", TOML_BLOCKS, ids=[b.where for b in TOML_BLOCKS])
def test_toml_examples(block, tmp_path):
    """Every TOML block parses; one marked as a case or a study file is valid as one (every
    key it shows exists, with a value of the right type)."""
    raw = tomllib.loads(block.code)
    if block.toml == "case":
        import exutorso as et

        et.case_from_dict({**raw, "base_dir": str(ROOT / "cases")})
    elif block.toml == "study":
        from exutorso.study import study_from_dict

        study_from_dict(raw, base_dir=ROOT / "studies")


def test_mkdocs_build_strict(tmp_path):
    """``mkdocs build --strict``: no warning from MkDocs, its plugins or the docstrings."""
    pytest.importorskip("mkdocs", reason="the docs extra (pip install -e '.[docs]') is not installed")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
                        "--site-dir", str(tmp_path / "site")], cwd=ROOT, stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True, timeout=300)
    assert r.returncode == 0, r.stdout
    warnings = [line for line in r.stdout.splitlines() if line.startswith(("WARNING", "ERROR"))]
    assert not warnings, "\n".join(warnings)
    assert (tmp_path / "site" / "index.html").is_file()
    assert (tmp_path / "site" / "api" / "api" / "index.html").is_file()


def test_readme_links_exist():
    """The README's relative links (docs pages, the figure) point at files of the repository."""
    import re

    text = (ROOT / "README.md").read_text()
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" in target:
            continue
        assert (ROOT / target).exists(), f"README.md links to {target}, which does not exist"


def test_pages_are_parsed():
    """The parser saw the pages (an empty list would make every test above pass vacuously)."""
    assert "README.md" in PARSED and len(PARSED) > 5
    assert RUN_PAGES, "no page has a runnable example"
    json.dumps([b.where for blocks, _ in PARSED.values() for b in blocks])
