import os

import numpy as np
import pytest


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
