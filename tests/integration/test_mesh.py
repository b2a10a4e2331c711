"""Tests of exutorso.geometry.mesh on a stand-in skeleton (no dependency on exutorso.geometry.anatomy).

The stand-in: 17 vertebrae (cylindrical body + a separate posterior block) along a gently
S-curved, axially rotated line, a pelvis block, 12 tube ribs per side and a sternum plate,
all with the names and kinds of the real generator.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from exutorso.geometry import mesh as M
from exutorso.geometry.subject import RIBS, VERTEBRAE, Bone, Subject


# ----------------------------------------------------------------------------------------------
# stand-in subject
# ----------------------------------------------------------------------------------------------


def _tube(path: np.ndarray, radius: float, n_sides: int = 8) -> trimesh.Trimesh:
    """Closed tube of circular cross-section along a polyline (parallel-transport frames)."""
    path = np.asarray(path, dtype=float)
    t = np.gradient(path, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.array([0.0, 1.0, 0.0]) if abs(t[0, 1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.cross(t[0], ref)
    n /= np.linalg.norm(n)
    ang = np.linspace(0, 2 * np.pi, n_sides, endpoint=False)
    rings = []
    for k in range(len(path)):
        n = n - t[k] * (n @ t[k])
        n /= np.linalg.norm(n)
        b = np.cross(t[k], n)
        rings.append(path[k] + radius * (np.cos(ang)[:, None] * n + np.sin(ang)[:, None] * b))
    V = np.vstack(rings + [path[:1], path[-1:]])
    F = []
    i = np.arange(n_sides)
    j = (i + 1) % n_sides
    for r in range(len(path) - 1):
        a, bb = r * n_sides + i, r * n_sides + j
        c, d = (r + 1) * n_sides + j, (r + 1) * n_sides + i
        F += [np.stack([a, bb, c], 1), np.stack([a, c, d], 1)]
    s0, s1 = len(V) - 2, len(V) - 1
    last = (len(path) - 1) * n_sides
    F += [np.stack([np.full(n_sides, s0), j, i], 1), np.stack([np.full(n_sides, s1), last + i, last + j], 1)]
    m = trimesh.Trimesh(V, np.vstack(F), process=False)
    if m.volume < 0:
        m.invert()
    return m


def _rot_y(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def stand_in_subject(shift: float = 0.02, rotation_deg: float = 8.0) -> Subject:
    """A scoliotic stand-in skeleton: 41 bones named like exutorso.geometry.anatomy's."""
    n = len(VERTEBRAE)
    ys = np.linspace(0.44, 0.06, n)  # T1 (top) .. L5
    s = (ys - ys[-1]) / (ys[0] - ys[-1])  # 0 at L5, 1 at T1
    xs = shift * np.sin(np.pi * s) * np.sign(np.sin(1.3 * np.pi * s + 0.2))  # right thoracic, left lumbar
    zs = -0.01 * np.cos(np.pi * s)
    phis = np.radians(rotation_deg) * np.sin(np.pi * s)
    bones, frames, endplates = [], {}, {}
    for k, name in enumerate(VERTEBRAE):
        r = 0.014 + 0.008 * (1 - s[k])
        R = _rot_y(phis[k])
        body = trimesh.creation.cylinder(radius=r, height=0.017, sections=16)
        body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        post = trimesh.creation.box(extents=[0.02, 0.012, 0.025])
        post.apply_translation([0, 0, -(r + 0.003 + 0.0125)])
        m = trimesh.util.concatenate([body, post])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [xs[k], ys[k], zs[k]]
        m.apply_transform(T)
        bones.append(Bone(name, "vertebra", m, np.asarray(m.center_mass)))
        frames[name] = R.copy()
        endplates[name] = (R[:, 1].copy(), R[:, 1].copy())
    pel = trimesh.creation.box(extents=[0.20, 0.05, 0.09])
    pel.apply_translation([xs[-1] * 0.5, 0.0, 0.0])
    bones.append(Bone("pelvis", "pelvis", pel, np.asarray(pel.center_mass)))
    ster = trimesh.creation.box(extents=[0.03, 0.15, 0.008])
    ster.apply_translation([0.3 * xs[5], 0.33, 0.075])
    bones.append(Bone("sternum", "sternum", ster, np.asarray(ster.center_mass)))
    rib_heads = {}
    half_w = [0.05, 0.068, 0.08, 0.09, 0.095, 0.10, 0.10, 0.098, 0.094, 0.088, 0.08, 0.07]
    sweep = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.85, 0.75, 0.65, 0.5, 0.4]
    for name in RIBS:
        side = 1.0 if name[4] == "L" else -1.0
        i = int(name[5:]) - 1
        k = i  # T1..T12 are the first 12 vertebrae
        c = np.array([xs[k], ys[k], zs[k]])
        th = np.linspace(0.35, 0.35 + sweep[i] * (np.pi - 0.75), 14)
        a, b = half_w[i], 0.05 + 0.015 * min(i, 6) / 6
        local = np.stack([side * a * np.sin(th), -0.035 * (th - th[0]) / np.pi, -b * np.cos(th) + 0.2 * b], 1)
        path = c + local @ _rot_y(phis[k]).T
        m = _tube(path, 0.005)
        bones.append(Bone(name, "rib", m, np.asarray(m.center_mass)))
        rib_heads[name] = VERTEBRAE[k]
    return Subject("stand-in", bones, endplates, frames, rib_heads, meta={"stand_in": True})


# ----------------------------------------------------------------------------------------------
# fixtures (coarse: ~5k tets, well under a second each)
# ----------------------------------------------------------------------------------------------

H = 0.032  # coarse target edge [m]


@pytest.fixture(scope="module")
def subject():
    return stand_in_subject()


@pytest.fixture(scope="module")
def skin(subject):
    return M.synthetic_skin(subject)


@pytest.fixture(scope="module")
def samples(subject):
    report = {}
    bp, bi = M.sample_bones(subject, H, report=report)
    return bp, bi, report


@pytest.fixture(scope="module")
def tm(skin, samples):
    bp, bi, _ = samples
    return M.tetrahedralize(skin, bp, bi, target_edge=H)


# ----------------------------------------------------------------------------------------------
# skin
# ----------------------------------------------------------------------------------------------


def test_skin_closed_outward_contains_bones(subject, skin):
    assert skin.is_watertight and skin.is_winding_consistent
    assert skin.volume > 0
    assert M.bones_outside(skin, subject) == {}
    # independent check of the soft-tissue margin: exact point-to-surface distance
    v = np.vstack([b.mesh.vertices for b in subject.bones])
    sd = trimesh.proximity.signed_distance(skin, v[::3])  # > 0 inside
    assert sd.min() > 0.8 * 0.015, sd.min()


def test_skin_dimensions_and_spine_following(subject, skin):
    def section(mesh, y):
        v = mesh.vertices[np.abs(mesh.vertices[:, 1] - y) < 0.008]
        return v[:, 0].max() - v[:, 0].min(), v[:, 2].max() - v[:, 2].min(), 0.5 * (v[:, 0].max() + v[:, 0].min())

    b, d, _ = section(skin, subject.bone("L3").com[1])
    assert 0.20 < b < 0.27 and 0.14 < d < 0.21, (b, d)  # waist ~ 22-24 cm
    b, d, _ = section(skin, subject.bone("T7").com[1])
    assert 0.24 < b < 0.32 and 0.16 < d < 0.23, (b, d)  # chest (bones may widen it)
    # the trunk follows the lateral shift of the spine
    straight = M.synthetic_skin(stand_in_subject(shift=0.0, rotation_deg=0.0))
    shifted = M.synthetic_skin(stand_in_subject(shift=0.04, rotation_deg=0.0))
    y = subject.bone("L2").com[1]
    dx = section(shifted, y)[2] - section(straight, y)[2]
    spine_dx = stand_in_subject(shift=0.04).bone("L2").com[0] - stand_in_subject(shift=0.0).bone("L2").com[0]
    assert abs(spine_dx) > 0.01 and np.sign(dx) == np.sign(spine_dx) and abs(dx) > 0.3 * abs(spine_dx)


def test_skin_parameters(subject, skin):
    wide = M.synthetic_skin(subject, waist_breadth=0.27, hip_breadth=0.34)
    assert wide.volume > skin.volume
    with pytest.raises(ValueError, match="waist_breadth"):
        M.synthetic_skin(subject, waist_breadth=-0.1)
    assert np.array_equal(M.synthetic_skin(subject).vertices, skin.vertices)


def test_load_skin_units_and_checks(tmp_path, subject, skin):
    p = tmp_path / "skin_mm.stl"
    s = skin.copy()
    s.apply_scale(1000.0)
    s.export(p)
    loaded = M.load_skin(p, "mm", subject=subject)
    assert loaded.is_watertight and abs(loaded.volume - skin.volume) < 1e-6 * skin.volume + 1e-12
    # inward normals are fixed
    inv = skin.copy()
    inv.invert()
    pi = tmp_path / "inverted.ply"
    inv.export(pi)
    assert M.load_skin(pi, "m").volume > 0
    # holes
    holed = trimesh.Trimesh(skin.vertices, skin.faces[10:], process=False)
    ph = tmp_path / "holed.stl"
    holed.export(ph)
    with pytest.raises(ValueError, match=r"holed\.stl.*not watertight"):
        M.load_skin(ph, "m")
    # wrong units: a skin in metres read as mm no longer contains the bones
    pm = tmp_path / "skin_m.stl"
    skin.export(pm)
    with pytest.raises(ValueError, match=r"skin_m\.stl.*bones not inside"):
        M.load_skin(pm, "mm", subject=subject)
    with pytest.raises(ValueError, match="units"):
        M.load_skin(pm, "inch")
    with pytest.raises(ValueError, match="no such file"):
        M.load_skin(tmp_path / "missing.stl")


def test_bone_outside_skin_is_rejected(subject, skin, samples):
    bp, bi, _ = samples
    moved = stand_in_subject()
    b = moved.bone("rib_L7")
    b.mesh = b.mesh.copy()
    b.mesh.apply_translation([0.2, 0, 0])
    assert "rib_L7" in M.bones_outside(skin, moved)
    bad = bp.copy()
    bad[bi == 0] += [0, 0, -0.5]
    with pytest.raises(ValueError, match="outside the skin"):
        M.tetrahedralize(skin, bad, bi, target_edge=H)
    with pytest.raises(ValueError, match="target_edge"):
        M.tetrahedralize(skin, bp, bi, target_edge=-1.0)
    with pytest.raises(ValueError, match="not watertight"):
        M.tetrahedralize(trimesh.Trimesh(skin.vertices, skin.faces[3:], process=False), bp, bi, target_edge=H)


# ----------------------------------------------------------------------------------------------
# bone samples
# ----------------------------------------------------------------------------------------------


def test_sample_bones(subject, samples):
    bp, bi, report = samples
    assert bp.shape == (len(bi), 3) and bi.dtype.kind == "i"
    counts = np.bincount(bi, minlength=len(subject.bones))
    assert counts.min() >= 6  # a handful even for thin ribs and the sternum plate
    assert report["per_bone"] == {b.name: int(c) for b, c in zip(subject.bones, counts)}
    # samples lie on their bone's surface
    for k in (0, 17, 18, 30):
        d = np.abs(trimesh.proximity.signed_distance(subject.bones[k].mesh, bp[bi == k]))
        assert d.max() < 1e-9
    # roughly the requested spacing on a large bone (vertebra L5, pelvis)
    from scipy.spatial import cKDTree

    pel = bp[bi == 17]
    nn = cKDTree(pel).query(pel, k=2)[0][:, 1]
    assert 0.7 * H < np.median(nn) < 1.3 * H
    # cross-bone separation
    tree = cKDTree(bp)
    pairs = tree.query_pairs(0.3 * H, output_type="ndarray")
    assert np.all(bi[pairs[:, 0]] == bi[pairs[:, 1]])
    bp2, bi2 = M.sample_bones(subject, H)
    assert np.array_equal(bp, bp2) and np.array_equal(bi, bi2)


def test_sample_bones_drops_close_samples_of_other_bones():
    a = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    b = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    b.apply_translation([0.052, 0, 0])  # 2 mm gap
    s = Subject("two", [Bone("A", "vertebra", a, np.zeros(3)), Bone("B", "vertebra", b, np.array([0.052, 0, 0]))],
                {}, {}, {})
    report = {}
    bp, bi = M.sample_bones(s, 0.02, report=report)
    assert report["n_dropped"] > 0
    from scipy.spatial import cKDTree

    d, j = cKDTree(bp[bi == 1]).query(bp[bi == 0])
    assert d.min() >= 0.3 * 0.02
    assert min(np.bincount(bi)) >= 6
    with pytest.raises(ValueError, match="spacing"):
        M.sample_bones(s, 0.0)


# ----------------------------------------------------------------------------------------------
# tet mesh
# ----------------------------------------------------------------------------------------------


def test_mesh_quality_regular_and_inverted_tet():
    x = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    q = M.mesh_quality(x, np.array([[0, 1, 2, 3]]))
    if q["min_volume"] < 0:
        q = M.mesh_quality(x, np.array([[1, 0, 2, 3]]))
    assert q["min_radius_ratio"] == pytest.approx(1.0)
    assert q["min_dihedral_deg"] == pytest.approx(np.degrees(np.arccos(1 / 3)))
    assert q["min_volume"] == pytest.approx(8 / 3)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1e-6]], dtype=float)
    q2 = M.mesh_quality(np.vstack([x, flat]), np.array([[1, 0, 2, 3], [0, 1, 2, 3], [4, 5, 6, 7]]))
    assert q2["n_inverted"] >= 1 and q2["n_degenerate"] >= 2


def test_tets_valid_and_above_floor(tm):
    x, t = tm.nodes, tm.tets
    assert t.dtype.kind == "i" and t.min() >= 0 and t.max() < len(x)
    e1, e2, e3 = (x[t[:, k]] - x[t[:, 0]] for k in (1, 2, 3))
    det = np.einsum("ij,ij->i", e1, np.cross(e2, e3))
    assert det.min() > 0
    q = M.mesh_quality(x, t)
    assert q["n_inverted"] == 0 and q["n_degenerate"] == 0
    assert q["min_radius_ratio"] >= M.RADIUS_RATIO_FLOOR
    assert q["median_radius_ratio"] > 0.7
    assert len(np.unique(t)) == len(x)  # no unused node
    assert len(np.unique(np.sort(t, axis=1), axis=0)) == len(t)
    assert tm.quality["n_tets"] == len(t)


def test_bone_nodes(tm, samples):
    bp, bi, _ = samples
    s = tm.sample_node
    assert s.shape == (len(bp),)
    kept = s >= 0
    assert np.sum(~kept) == tm.quality["n_bone_samples_dropped"] <= 0.03 * len(bp)
    assert np.array_equal(tm.nodes[s[kept]], bp[kept])
    assert np.array_equal(tm.bone[s[kept]], bi[kept])
    assert np.array_equal(np.sort(s[kept]), np.flatnonzero(tm.bone >= 0))
    b4 = tm.bone[tm.tets]
    same = (b4[:, 0] >= 0) & (b4 == b4[:, :1]).all(axis=1)
    assert not same.any()


def test_volume_close_to_skin(tm, skin):
    ratio = tm.quality["volume_ratio"]
    vol = np.abs(np.linalg.det(np.stack([tm.nodes[tm.tets[:, k]] - tm.nodes[tm.tets[:, 0]] for k in (1, 2, 3)], 1))).sum() / 6
    assert ratio == pytest.approx(vol / skin.volume)
    # deficit = chord error + peeled boundary slivers: first order in h, about 0.03 h A / V measured
    tol = 0.08 * H * skin.area / skin.volume
    assert 1 - tol < ratio < 1 + 0.1 * tol, (ratio, tol)


def test_skin_faces_closed_on_skin_outward(tm, skin):
    sf = trimesh.Trimesh(tm.nodes, tm.skin_faces, process=False)
    assert sf.is_watertight and sf.is_winding_consistent
    assert sf.volume > 0
    ids, normals, areas = M.skin_nodes_and_normals(tm)
    assert np.array_equal(ids, np.unique(tm.skin_faces))
    assert np.all(tm.bone[ids] == -1)
    d = np.abs(trimesh.proximity.signed_distance(skin, tm.nodes[ids]))
    assert d.max() < 1e-9  # skin nodes lie on the skin
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    eps = 0.003
    assert np.all(trimesh.proximity.signed_distance(skin, tm.nodes[ids] + eps * normals) < 0)  # outside
    assert np.all(trimesh.proximity.signed_distance(skin, tm.nodes[ids] - eps * normals) > 0)  # inside
    assert areas.sum() == pytest.approx(sf.area, rel=1e-12)
    assert sf.area == pytest.approx(skin.area, rel=0.05)
    # the skin faces enclose the tets (plus the bone cavities) and little else
    assert tm.quality["total_volume"] < sf.volume < 1.01 * skin.volume


def test_edge_for_tets():
    s = stand_in_subject()
    sk = M.synthetic_skin(s)
    for n in (3000, 8000):
        h = M.edge_for_tets(sk.volume, n)
        bp, bi = M.sample_bones(s, h)
        got = M.tetrahedralize(sk, bp, bi, target_edge=h).quality["n_tets"]
        assert 0.7 * n < got < 1.3 * n, (n, got)
    with pytest.raises(ValueError):
        M.edge_for_tets(-1.0, 100)


def test_bone_meshes_exclude_bone_interiors(subject, skin, samples, tm):
    bp, bi, _ = samples
    t2 = M.tetrahedralize(skin, bp, bi, target_edge=H, bone_meshes=[b.mesh for b in subject.bones])
    assert t2.quality["min_radius_ratio"] >= M.RADIUS_RATIO_FLOOR
    assert t2.quality["total_volume"] < tm.quality["total_volume"]
    cen = t2.nodes[t2.tets].mean(axis=1)
    pel = subject.bone("pelvis").mesh
    assert not pel.contains(cen[(np.abs(cen - pel.centroid) < 0.12).all(axis=1)]).any()
    free = t2.nodes[t2.bone < 0]
    assert not pel.contains(free).any()


def test_deterministic(skin, samples, tm):
    bp, bi, _ = samples
    again = M.tetrahedralize(skin, bp, bi, target_edge=H)
    for f in ("nodes", "tets", "bone", "skin_faces", "sample_node"):
        assert np.array_equal(getattr(tm, f), getattr(again, f)), f


def test_repair_moves_free_nodes_of_late_slivers(monkeypatch, skin, samples, tm):
    """From repair round ``_JIGGLE_FROM_ROUND`` on, the free nodes of a bad tet are moved
    instead of deleted (the 400k-tet torso cycled with deletion alone). Forced from the first
    round here (on the raw Poisson-disk skin, ``skin_relax = 0``): the mesh still meets the
    radius-ratio floor, keeps every bone sample the default repair keeps, deletes fewer fill
    nodes, and is deterministic."""
    from exutorso.geometry import mesher

    bp, bi, _ = samples
    tm = M.tetrahedralize(skin, bp, bi, target_edge=H, skin_relax=0)
    monkeypatch.setattr(mesher, "_JIGGLE_FROM_ROUND", 0)
    moved = M.tetrahedralize(skin, bp, bi, target_edge=H, skin_relax=0)
    q = moved.quality
    assert q["n_free_nodes_moved"] > 0 and tm.quality["n_free_nodes_moved"] == 0
    assert q["n_free_nodes_deleted"] < tm.quality["n_free_nodes_deleted"]
    assert q["min_radius_ratio"] >= M.RADIUS_RATIO_FLOOR and q["n_inverted"] == 0
    assert np.array_equal(moved.sample_node >= 0, tm.sample_node >= 0)
    again = M.tetrahedralize(skin, bp, bi, target_edge=H, skin_relax=0)
    assert np.array_equal(moved.nodes, again.nodes) and np.array_equal(moved.tets, again.tets)


def test_jiggle_step_and_limits():
    """A moved free node steps exactly ``_JIGGLE * h``; skin and bone nodes never move; a node
    moved ``_MAX_JIGGLES`` times, or a step that would leave the skin, hands its tet to
    deletion."""
    from scipy.spatial import cKDTree

    from exutorso.geometry import mesher

    h = 0.1
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]], dtype=float) * h
    kind = np.array([mesher._KIND_FREE, mesher._KIND_SKIN, mesher._KIND_BONE, mesher._KIND_FREE,
                     mesher._KIND_FREE])
    simp = np.array([[0, 1, 2, 3], [1, 2, 4, 0], [1, 2, 3, 4]])
    far_skin = cKDTree(np.array([[100.0, 100.0, 100.0]]))
    everywhere = lambda x: np.ones(len(x), dtype=bool)  # noqa: E731
    moves = np.zeros(len(pts), dtype=np.int64)
    moves[4] = mesher._MAX_JIGGLES
    stats = mesher._RepairStats()
    before = pts.copy()
    left = mesher._jiggle_free_nodes(pts, kind, simp, np.array([0, 2]), h, np.random.default_rng(0), everywhere,
                                     far_skin, moves, stats)
    assert left.tolist() == [2]  # its free node 4 has been moved the most times allowed
    step = np.linalg.norm(pts - before, axis=1)
    assert np.allclose(step[[0, 3]], mesher._JIGGLE * h) and np.all(step[[1, 2, 4]] == 0)
    assert moves.tolist() == [1, 0, 0, 1, mesher._MAX_JIGGLES] and stats.jiggled == 2
    nowhere = lambda x: np.zeros(len(x), dtype=bool)  # noqa: E731
    left = mesher._jiggle_free_nodes(pts, kind, simp, np.array([0]), h, np.random.default_rng(0), nowhere,
                                     far_skin, moves, stats)
    assert left.tolist() == [0] and moves.tolist() == [1, 0, 0, 1, mesher._MAX_JIGGLES]


def test_union_inside_test_is_the_or_of_overlapping_surfaces():
    """The one-pass test for "inside any bone" counts ray crossings per surface: points in
    the overlap of two surfaces (an even total of crossings) are inside, and the answer is
    the OR of the single-surface tests and of trimesh's containment everywhere."""
    from exutorso.geometry.surface import _InsideTest, _UnionInsideTest

    a = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    b = trimesh.creation.icosphere(subdivisions=2, radius=0.12)
    b.apply_translation([0.1, 0.05, 0.08])   # overlaps a
    c = trimesh.creation.box(extents=[0.05, 0.05, 0.3])
    c.apply_translation([-0.3, 0.0, 0.0])    # apart from both, its ray column under a's
    meshes = [a, b, c]
    rng = np.random.default_rng(4)
    q = rng.uniform([-0.4, -0.2, -0.3], [0.3, 0.25, 0.3], size=(20000, 3))
    q = np.vstack([q, [[0.07, 0.04, 0.06]]])  # in the overlap
    got = _UnionInsideTest(meshes)(q)
    single = np.zeros(len(q), dtype=bool)
    for m in meshes:
        single |= _InsideTest(m.vertices, m.faces)(q)
    ref = np.zeros(len(q), dtype=bool)
    for m in meshes:
        ref |= m.contains(q)
    assert got[-1] and np.array_equal(got, single) and np.array_equal(got, ref)
    both = a.contains(q) & b.contains(q)
    assert both.sum() > 50 and got[both].all()
    assert not _UnionInsideTest([])(q).any()


def test_self_intersections():
    """The one self-intersection test (the skin check, the carved mesher, the brace-mesh
    check): none on closed surfaces, also with a few large faces (a fine sphere inside a box
    of 12 triangles) or with every vertex repeated per face (a surface read from STL); the
    crossings of two overlapping spheres, at most ``limit`` of them; a fold of two triangles
    through their shared vertex; no crossing where two parts meet along a seam of coincident
    vertices (an open shell of two halves) or touch (a vertex of one on an edge of the other)."""
    from exutorso.validation import self_intersections

    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    box = trimesh.creation.box(extents=[0.5, 0.5, 0.5])
    surf = trimesh.util.concatenate([ball, box])
    assert self_intersections(surf.vertices, surf.faces) == []
    loose = ball.vertices[ball.faces].reshape(-1, 3)
    assert self_intersections(loose, np.arange(len(loose)).reshape(-1, 3)) == []
    other = ball.copy()
    other.apply_translation([0.05, 0.013, 0.007])  # (not a mirror image: edges would cross exactly on edges)
    both = trimesh.util.concatenate([ball, other])
    every = self_intersections(both.vertices, both.faces, limit=None)
    assert len(every) > 5 and every == sorted(every) and all(i < j for i, j in every)
    assert all(i < len(ball.faces) <= j for i, j in every)            # one face of each sphere
    assert self_intersections(both.vertices, both.faces) == every[:5]  # the default limit
    assert self_intersections(both.vertices, both.faces, limit=1) == every[:1]
    fold = np.array([[0, 0, 0], [2, -1, 0], [2, 1, 0], [1.5, 0, -1], [1.5, 0.2, 1]], dtype=float)
    assert self_intersections(fold, [[0, 1, 2], [0, 3, 4]]) == [(0, 1)]
    seam = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1.0]])
    assert self_intersections(seam, [[0, 1, 2], [3, 4, 5]]) == []
    assert self_intersections(seam, np.zeros((0, 3), dtype=int)) == []
    touch = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0.5, 0], [1, 1, 0.3], [0.5, 0.5, 1]])
    assert self_intersections(touch, [[0, 1, 2], [3, 4, 5]]) == []


def test_finer_skin_spacing_grades_the_mesh_towards_the_skin(skin, samples, tm):
    """``skin_spacing = h / 2``: about four times the skin nodes (a 2-D sampling), a valid
    mesh above the quality floor with a closed skin on the skin surface; the interior fill
    is unchanged in spacing. Out-of-range spacings are refused."""
    bp, bi, _ = samples
    fine = M.tetrahedralize(skin, bp, bi, target_edge=H, skin_spacing=H / 2)
    ids0, ids1 = np.unique(tm.skin_faces), np.unique(fine.skin_faces)
    assert 3.0 < len(ids1) / len(ids0) < 5.0
    q = M.mesh_quality(fine.nodes, fine.tets)
    assert q["n_inverted"] == 0 and q["min_radius_ratio"] >= M.RADIUS_RATIO_FLOOR
    sf = trimesh.Trimesh(fine.nodes, fine.skin_faces, process=False)
    assert sf.is_watertight and sf.volume > 0
    assert np.abs(trimesh.proximity.signed_distance(skin, fine.nodes[ids1])).max() < 1e-9
    # a finer skin follows the curved skin closer: less chord deficit
    assert abs(1 - fine.quality["volume_ratio"]) < abs(1 - tm.quality["volume_ratio"])
    for bad in (0.0, -H, 3 * H, np.nan):
        with pytest.raises(ValueError, match="skin_spacing"):
            M.tetrahedralize(skin, bp, bi, target_edge=H, skin_spacing=bad)


@pytest.mark.parametrize("key,value,msg", [
    ("skin_spacing", "-0.01", "= -0.01; valid: 0"), ("skin_spacing", "2.0", "= 2.0; valid: 0"),
    ("bone_sample_spacing", "1e-6", "= 1e-06; valid: 0"), ("bone_sample_spacing", "true", "must be float"),
    ("skin_spacing", "'fine'", "must be float"), ("skin_relax", "-1", "= -1; valid: an integer 0-100"),
    ("curved", "1", "must be bool"), ("bone_sample_ratio", "0.1", "= 0.1; valid: a number from 0.25 to 2.0"),
    ("bone_sample_ratio", "'half'", "must be float")])
def test_mesh_spacings_are_checked_in_the_case(key, value, msg):
    import exutorso as et

    case = Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml"
    with pytest.raises(et.CaseError, match=f"tissue.{key} {msg}"):
        et.load_case(case, overrides=[f"tissue.{key}={value}"])


def test_skin_relaxation_evens_out_the_skin_nodes(skin, samples, tm):
    """Lloyd relaxation of the skin nodes (``skin_relax``; off by default): every skin node
    stays on the skin, the spread of the skin nodes' lumped areas (their shares of the skin,
    on which the contact pressure acts) shrinks against the raw Poisson-disk set, the mesh
    keeps the quality floor, and the relaxation is deterministic."""
    from exutorso.geometry.mesher import SKIN_RELAX

    bp, bi, _ = samples
    assert SKIN_RELAX == 0
    rel = M.tetrahedralize(skin, bp, bi, target_edge=H, skin_relax=8)
    assert rel.quality["min_radius_ratio"] >= M.RADIUS_RATIO_FLOOR and rel.quality["n_inverted"] == 0

    def area_cv(m):
        ids, _, a = M.skin_nodes_and_normals(m)
        return a.std() / a.mean(), m.nodes[ids]

    cv_raw, _ = area_cv(tm)
    cv_rel, x = area_cv(rel)
    assert np.abs(trimesh.proximity.signed_distance(skin, x)).max() < 1e-9
    assert cv_rel < 0.9 * cv_raw, (cv_rel, cv_raw)
    again = M.tetrahedralize(skin, bp, bi, target_edge=H, skin_relax=8)
    assert np.array_equal(rel.nodes, again.nodes) and np.array_equal(rel.tets, again.tets)
    with pytest.raises(ValueError, match="skin_relax"):
        M.tetrahedralize(skin, bp, bi, target_edge=H, skin_relax=-1)


@pytest.mark.parametrize("value", ["0.9", "0.001"])
def test_skin_spacing_far_from_the_target_edge_is_a_case_error(value):
    """A skin spacing more than twice the target edge or finer than a quarter of it (here
    1 mm at 2000 tets: about 600k skin nodes) is refused before meshing, naming the key,
    the value and the valid range for this n_tets."""
    import exutorso as et

    case = et.load_case(Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml",
                        overrides=["tissue.n_tets=2000", f"tissue.skin_spacing={value}"])
    with pytest.raises(et.CaseError, match=r"tissue.skin_spacing = .*between a quarter of and twice .*n_tets = 2000"):
        et.build(case)


def test_bone_sample_ratio_scales_the_bone_spacing_with_the_edge():
    """``tissue.bone_sample_ratio`` sets the bone samples' spacing to that fraction of the
    target edge: the same mesh as the spacing given in metres, more than twice the samples
    at half the edge, and refused together with an explicit spacing."""
    import exutorso as et
    from exutorso.geometry.mesh import edge_for_tets
    from exutorso.model import build_model

    case = Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml"
    base = ["tissue.n_tets=4000", "sensitivity.enabled=false"]
    m1 = build_model(et.load_case(case, overrides=base)).tissue.mesh
    half = build_model(et.load_case(case, overrides=base + ["tissue.bone_sample_ratio=0.5"]))
    edge = edge_for_tets(float(half.tissue.skin.volume), 4000)
    m_abs = build_model(et.load_case(case, overrides=base + [f"tissue.bone_sample_spacing={0.5 * edge!r}"])).tissue.mesh
    m2 = half.tissue.mesh
    assert np.array_equal(m2.nodes, m_abs.nodes) and np.array_equal(m2.tets, m_abs.tets)
    # four times the samples on the large bones; the small ones keep their minimum of six
    assert 2.0 < m2.quality["n_bone_samples_in"] / m1.quality["n_bone_samples_in"] < 4.5
    with pytest.raises(et.CaseError, match="both set the bone samples' spacing"):
        et.load_case(case, overrides=base + ["tissue.bone_sample_ratio=0.5", "tissue.bone_sample_spacing=0.01"])


def test_the_embedded_mesh_cache_gives_the_mesh_it_stored(tmp_path, monkeypatch):
    """A second build of the same subject at the same settings loads the embedded mesh from
    the cache, array for array the mesh the mesher made; other settings are another key; a
    damaged entry is meshed again, never used; ``EXUTORSO_MESH_CACHE=off`` keeps none."""
    import json

    import exutorso as et
    from exutorso.geometry import mesh_cache

    monkeypatch.setenv("EXUTORSO_MESH_CACHE", str(tmp_path / "cache"))
    case = et.load_case(Path(__file__).resolve().parents[2] / "cases" / "scoliosis_pads.toml",
                        overrides=["tissue.n_tets=2000"])
    a = et.build(case).tissue.mesh
    b = et.build(case).tissue.mesh
    assert a.quality["cache"]["hit"] is False and b.quality["cache"]["hit"] is True
    for f in ("nodes", "tets", "bone", "skin_faces", "sample_node"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and np.array_equal(x, y), f
    strip = lambda q: json.dumps({k: v for k, v in q.items() if k != "cache"}, sort_keys=True)  # noqa: E731
    assert strip(a.quality) == strip(b.quality)
    c = et.build(case.with_overrides({"tissue.mesh_seed": 1})).tissue.mesh
    assert c.quality["cache"]["hit"] is False and c.quality["cache"]["key"] != a.quality["cache"]["key"]
    Path(a.quality["cache"]["path"]).write_bytes(b"not an npz")
    d = et.build(case).tissue.mesh
    assert d.quality["cache"]["hit"] is False and np.array_equal(d.nodes, a.nodes)
    monkeypatch.setenv("EXUTORSO_MESH_CACHE", "off")
    e = et.build(case).tissue.mesh
    assert e.quality["cache"] == {"hit": False, "key": None, "path": None, "make_s": e.quality["cache"]["make_s"]}
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == sorted(
        Path(m.quality["cache"]["path"]).name for m in (a, c))
