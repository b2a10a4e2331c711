"""The test suite in three folders, each a marker (``pytest -m unit``):

* ``unit/``: one function or class against an analytic answer, finite differences or a
  toy problem (seconds in all);
* ``integration/``: models built and solved, engines against each other, sensitivities
  and gradients against finite differences of full solves;
* ``e2e/``: the command line, run folders, reports, studies on Dask, the shipped cases, the
  bad-input corpus and the documentation's examples.
"""

import os
from pathlib import Path

import numpy as np
import pytest

LAYERS = ("unit", "integration", "e2e")


#: the test files that take longest, longest first (measured with ``--durations=0``): the
#: workers start on them, so that the run does not end on one long file while the other
#: worker is idle. Only the order depends on this list; a file not in it runs after these.
SLOW_FILES = (
    "e2e/test_docs.py", "e2e/test_report.py", "integration/test_design.py", "e2e/test_robustness.py",
    "e2e/test_convergence.py", "e2e/test_study.py", "integration/test_contact.py", "integration/test_carve.py",
    "e2e/test_findings_study.py", "e2e/test_design_outputs.py", "integration/test_fast_path.py",
    "integration/test_loadpath.py", "integration/test_reference_contact.py", "integration/test_force_target.py",
    "integration/test_refine.py",
)


def _shares_a_module_fixture(item) -> bool:
    """Whether the test uses a module- or session-scoped fixture of its own file (a model
    built or a run made once for the file), rather than only this conftest's."""
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info else ()):
        d = defs[-1]
        if d.scope in ("module", "package", "session") and d.baseid.endswith(".py"):
            return True
    return False


def pytest_collection_modifyitems(config, items):
    """The layer markers; and for pytest-xdist (``--dist loadgroup``, pyproject.toml): the
    tests of a file that share a module or session fixture stay together on one worker (the
    fixture is made once), every other test goes to whichever worker is free, and the
    slowest files are handed out first (:data:`SLOW_FILES`). A file's tests keep their order."""
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    grouped = config.pluginmanager.hasplugin("xdist")
    for item in items:
        path = Path(str(item.fspath))
        layer = path.parent.name
        if layer in LAYERS:
            item.add_marker(getattr(pytest.mark, layer))
        if grouped and _shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(f"{layer}/{path.name}"))
    # by file (a file stays contiguous: its module fixtures are made and torn down once), the
    # slow files first, the others and the tests of each file in their collection order
    first: dict[str, int] = {}
    for k, item in enumerate(items):
        first.setdefault(str(item.fspath), k)

    def key(pair):
        k, item = pair
        path = Path(str(item.fspath))
        return rank.get(f"{path.parent.name}/{path.name}", len(rank)), first[str(item.fspath)], k

    items[:] = [item for _, item in sorted(enumerate(items), key=key)]


@pytest.fixture(scope="session", autouse=True)
def mesh_cache_of_this_test_run(tmp_path_factory):
    """One mesh cache for the whole test run, shared by the xdist workers and the processes the
    tests start (``EXUTORSO_MESH_CACHE``, exutorso/geometry/mesh_cache.py): each mesh is made
    once per run, and nothing is read from or written to the user's cache."""
    base = tmp_path_factory.getbasetemp()
    shared = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "mesh-cache"
    old = os.environ.get("EXUTORSO_MESH_CACHE")
    os.environ["EXUTORSO_MESH_CACHE"] = str(shared)
    yield shared
    if old is None:
        os.environ.pop("EXUTORSO_MESH_CACHE", None)
    else:
        os.environ["EXUTORSO_MESH_CACHE"] = old


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
