"""The local update of a Delaunay tetrahedralisation (exutorso.geometry.local_delaunay) against
scipy's Delaunay of the whole new point set, and the mesher with and without it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from exutorso.geometry import local_delaunay as L
from exutorso.geometry.tetmesh import _TET_FACES, _tet_geometry


def _tri(pts):
    d = Delaunay(pts)
    simp, nb = d.simplices.astype(np.int64), d.neighbors.astype(np.int64)
    vol, rho, cc = _tet_geometry(pts, simp)
    neg = vol < 0
    simp[neg] = simp[neg][:, [1, 0, 2, 3]]
    nb[neg] = nb[neg][:, [1, 0, 2, 3]]
    return simp, nb, np.abs(vol), np.abs(rho), cc, np.zeros(len(simp), dtype=np.int8)


def _as_set(simp):
    return set(map(tuple, np.sort(simp, axis=1).tolist()))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_delete_and_move_match_a_fresh_delaunay(seed):
    rng = np.random.default_rng(seed)
    pts = rng.random((3000, 3))
    tri = _tri(pts)
    inner = np.flatnonzero((np.abs(pts - 0.5) < 0.4).all(axis=1))  # the mesher changes interior nodes
    pick = rng.choice(inner, 20, replace=False)
    delete = np.zeros(len(pts), dtype=bool)
    delete[pick[:12]] = True
    new = pts.copy()
    move = pick[12:]
    new[move] += 0.02 * rng.normal(size=(8, 3))
    changed = delete.copy()
    changed[move] = True
    keep = ~delete
    out = L.retriangulate(pts, new, keep, changed, tri, lambda t: np.full(len(t), 7, dtype=np.int8))
    assert out is not None
    simp, nb, vol, rho, cc, label = out
    ref = Delaunay(new[keep]).simplices
    assert _as_set(simp) == _as_set(ref)  # the same tets (random points: the Delaunay tets are unique)
    v, r, c = _tet_geometry(new[keep], simp)
    assert np.all(v > 0) and np.allclose(vol, v) and np.allclose(rho, r) and np.allclose(cc, c)
    # every neighbour shares the face opposite the vertex, both ways
    for t in rng.choice(len(simp), 400, replace=False):
        for j in range(4):
            u = nb[t, j]
            face = set(simp[t][_TET_FACES[j]])
            if u < 0:
                continue
            assert face <= set(simp[u]) and t in nb[u]
    assert np.sum(nb < 0) == np.sum(Delaunay(new[keep]).neighbors < 0)  # the hull faces
    n_new = len(simp) - np.sum(label == 0)
    assert 0 < n_new < len(simp) // 5 and set(np.unique(label)) == {0, 7}  # only new tets were labelled


def test_a_changed_hull_is_refused():
    """Deleting a vertex of the convex hull shrinks the hull: the region of the old tets is
    no longer what the new tets fill, and the update is refused (the caller re-triangulates)."""
    rng = np.random.default_rng(4)
    pts = rng.random((500, 3))
    tri = _tri(pts)
    hull = np.unique(tri[0][(tri[1] < 0).any(axis=1)])
    changed = np.zeros(len(pts), dtype=bool)
    changed[hull[0]] = True
    assert L.retriangulate(pts, pts, ~changed, changed, tri, lambda t: np.zeros(len(t), dtype=np.int8)) is None


def test_a_far_move_is_located_by_the_walk():
    rng = np.random.default_rng(5)
    pts = rng.random((2000, 3))
    tri = _tri(pts)
    new = pts.copy()
    i = int(np.argmin(np.linalg.norm(pts - 0.3, axis=1)))
    new[i] = [0.7, 0.7, 0.7]  # far outside its old star
    changed = np.zeros(len(pts), dtype=bool)
    changed[i] = True
    out = L.retriangulate(pts, new, np.ones(len(pts), dtype=bool), changed, tri,
                          lambda t: np.zeros(len(t), dtype=np.int8))
    assert out is not None and _as_set(out[0]) == _as_set(Delaunay(new).simplices)


def test_a_flat_tet_on_the_walk_refuses_the_update():
    """A zero-volume tet (Qhull keeps those of coplanar points) gives the walk no direction:
    the point is not located and the local update is refused (the caller re-triangulates),
    not a "Singular matrix" error (a 384k-tet mesh's repair ended with one)."""
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.2, 0.2, 1.0]], dtype=float)
    simp = np.array([[0, 1, 2, 3], [0, 1, 2, 4]])  # the first is flat
    nb = np.full((2, 4), -1)
    assert L._barycentric(pts[simp[0]], np.array([0.5, 0.5, 0.5])) is None
    assert L._locate(pts, simp, nb, 0, np.array([0.2, 0.2, 0.5])) == -1
    assert L._locate(pts, simp, nb, 1, np.array([0.2, 0.2, 0.5])) == 1


def test_mesher_is_the_same_with_and_without_local_updates(monkeypatch):
    """Every repair round after the first is a local update; the mesh is bit-identical to the
    one made with a full Delaunay every round (the stand-in torso of test_mesh)."""
    from exutorso.geometry import mesh as M
    from exutorso.geometry import mesher
    from tests.integration.test_mesh import H, stand_in_subject

    subject = stand_in_subject()
    skin = M.synthetic_skin(subject)
    bp, bi = M.sample_bones(subject, H)
    fast = M.tetrahedralize(skin, bp, bi, target_edge=H)
    assert fast.quality["n_local_retriangulations"] > 0
    monkeypatch.setattr(mesher, "retriangulate", lambda *a, **k: None)
    full = M.tetrahedralize(skin, bp, bi, target_edge=H)
    assert full.quality["n_local_retriangulations"] == 0
    for f in ("nodes", "tets", "bone", "skin_faces", "sample_node"):
        assert np.array_equal(getattr(fast, f), getattr(full, f)), f
