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


def pytest_collection_modifyitems(items):
    for item in items:
        layer = Path(str(item.fspath)).parent.name
        if layer in LAYERS:
            item.add_marker(getattr(pytest.mark, layer))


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
