"""The repair and checks of a user's surface meshes (exutorso/geometry/repair.py) and the
candidate search and crossing tests they use (exutorso/validation.py), on small meshes."""

import numpy as np
import pytest
import trimesh

from exutorso.geometry.repair import MAX_HOLE_AREA_FRACTION, check_bones_in_skin, read_surface
from exutorso.validation import box_pairs, self_intersections, surfaces_cross


def _write(mesh: trimesh.Trimesh, path, fmt="obj"):
    data = mesh.export(file_type=fmt)
    (path.write_text if isinstance(data, str) else path.write_bytes)(data)
    return path


def _sphere(sub=2, r=0.05):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)


def _u_prism() -> trimesh.Trimesh:
    """A closed U-shaped prism (arms x in +-[0.3, 0.5], y in [-0.5, 0.5]; z in [0, 0.2])."""
    xy = np.array([(-0.5, -0.7), (0.5, -0.7), (0.5, 0.5), (0.3, 0.5), (0.3, -0.5), (-0.3, -0.5), (-0.3, 0.5),
                   (-0.5, 0.5)])
    V = np.vstack([np.c_[xy, np.zeros(8)], np.c_[xy, np.full(8, 0.2)]])
    cap = np.array([(0, 1, 4), (0, 4, 5), (1, 2, 3), (1, 3, 4), (0, 5, 6), (0, 6, 7)])
    i = np.arange(8)
    j = (i + 1) % 8
    side = np.vstack([np.c_[i, j, j + 8], np.c_[i, j + 8, i + 8]])
    m = trimesh.Trimesh(V, np.vstack([cap[:, ::-1], cap + 8, side]), process=False)
    assert m.is_watertight and m.volume > 0
    return m


def test_box_pairs_equal_brute_force(rng):
    lo_a = rng.uniform(0, 1, (300, 3))
    hi_a = lo_a + rng.uniform(0, 0.15, (300, 3)) * np.array([1, 3, 1])  # boxes longer along y
    lo_b = rng.uniform(0, 1, (200, 3))
    hi_b = lo_b + rng.uniform(0, 0.15, (200, 3))
    i, j = box_pairs(lo_a, hi_a, lo_b, hi_b)
    ov = np.all((lo_a[:, None] <= hi_b[None]) & (lo_b[None] <= hi_a[:, None]), axis=2)
    bi, bj = np.nonzero(ov)
    assert len(bi) > 100
    np.testing.assert_array_equal(i, bi)  # each pair once, sorted by i then j
    np.testing.assert_array_equal(j, bj)


def test_surfaces_cross():
    a = _sphere(2)
    b = _sphere(2, r=0.03)
    assert surfaces_cross(a.vertices, a.faces, b.vertices, b.faces) == []  # nested: no crossing
    c = b.copy()
    c.apply_translation([0.04, 0, 0])  # half out of the larger sphere
    pairs = surfaces_cross(a.vertices, a.faces, c.vertices, c.faces, limit=None)
    assert pairs and all(0 <= i < len(a.faces) and 0 <= j < len(c.faces) for i, j in pairs)
    assert pairs == sorted(pairs)


def test_clean_surface_needs_no_repair(tmp_path):
    m, rec = read_surface(_write(_sphere(), tmp_path / "s.stl", "stl"), 1.0, "t")
    assert rec == {}  # an STL's corners stored apart are not a repair
    assert m.is_watertight and m.volume > 0 and len(m.faces) == 320


def test_small_defects_repaired_and_recorded(tmp_path):
    s = _sphere()
    V, F = np.asarray(s.vertices), np.asarray(s.faces).copy()
    # one triangle missing (a small hole), one face twice, three faces turned over, a
    # duplicate of vertex 0 used by one face (a crack), a collapsed face
    user = F[F[:, 0] == 5][0]
    hole = np.flatnonzero((F == user).all(axis=1))[0]
    F2 = np.delete(F, hole, axis=0)
    crack = np.flatnonzero((F2 == 0).any(axis=1))[0]
    V2 = np.vstack([V, V[0]])
    F2[crack][F2[crack] == 0] = len(V)
    F2 = np.vstack([F2, F2[40], [1, 1, 2]])
    F2[[100, 150, 200]] = F2[[100, 150, 200]][:, ::-1]
    m, rec = read_surface(_write(trimesh.Trimesh(V2, F2, process=False), tmp_path / "d.obj"), 1e-3, "t")
    assert rec["duplicate_vertices_merged"] == 1
    assert rec["degenerate_faces_removed"] == 1 and rec["duplicate_faces_removed"] == 1
    assert rec["faces_reoriented"] == 3
    assert [h["edges"] for h in rec["holes_filled"]] == [3]
    assert rec["repair_s"] > 0 and rec["check_s"] > 0
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume == pytest.approx(s.volume * 1e-9, rel=0.01)  # mm read as such, the hole filled flat


def test_inverted_surface_turned_outward(tmp_path):
    s = _sphere()
    s.invert()
    m, rec = read_surface(_write(s, tmp_path / "i.stl", "stl"), 1.0, "t")
    assert rec["faces_reoriented"] == len(s.faces) and m.volume > 0


def test_large_hole_refused(tmp_path):
    s = _sphere()
    c = s.triangles_center
    keep = c[:, 2] < 0.045  # a cap of about 5 % of the area
    m = trimesh.Trimesh(s.vertices, s.faces[keep], process=False)
    m.remove_unreferenced_vertices()
    with pytest.raises(ValueError, match=r"cap.obj.*open surface.*too large.*at most 1 %"):
        read_surface(_write(m, tmp_path / "cap.obj"), 1.0, "skin")
    # the same hole is filled when the limit allows it
    _, rec = read_surface(tmp_path / "cap.obj", 1.0, "skin", max_hole_fraction=0.1)
    assert len(rec["holes_filled"]) == 1 and MAX_HOLE_AREA_FRACTION < 0.1


def test_non_manifold_refused(tmp_path):
    s = _sphere()
    fin = np.array([[s.faces[0][0], s.faces[0][1], len(s.vertices)]])
    m = trimesh.Trimesh(np.vstack([s.vertices, [[0.2, 0.2, 0.2]]]), np.vstack([s.faces, fin]), process=False)
    with pytest.raises(ValueError, match=r"fin.obj.*shared by more than two faces"):
        read_surface(_write(m, tmp_path / "fin.obj"), 1.0, "t")


def test_self_intersection_refused_and_overlapping_parts_allowed(tmp_path):
    a = trimesh.creation.box([1.0, 1.0, 1.0])
    b = trimesh.creation.box([2.0, 0.5, 0.5])
    both = _write(trimesh.util.concatenate([a, b]), tmp_path / "two.stl", "stl")
    with pytest.raises(ValueError, match=r"two.stl.*self-intersecting surface"):
        read_surface(both, 1.0, "skin", one_part=True)
    m, _ = read_surface(both, 1.0, "bone")  # a bone may be overlapping closed pieces
    assert len(m.faces) == 24
    # one part that crosses itself: a sphere with a dent pushed through its far side
    s = _sphere(3)
    V = np.asarray(s.vertices).copy()
    top = V[:, 2] > 0.045
    V[top] += [0.007, 0.003, -0.12]  # off the axis: a push along it only grazes the far ring's edges
    with pytest.raises(ValueError, match=r"dent.stl.*self-intersecting surface"):
        read_surface(_write(trimesh.Trimesh(V, s.faces, process=False), tmp_path / "dent.stl", "stl"), 1.0, "bone")
    apart = _write(trimesh.util.concatenate([a, b.apply_translation([5, 0, 0])]), tmp_path / "apart.stl", "stl")
    with pytest.raises(ValueError, match=r"apart.stl.*2 separate closed parts"):
        read_surface(apart, 1.0, "skin", one_part=True)


def test_bones_in_skin():
    skin = trimesh.creation.box([1.0, 1.0, 1.0])
    inside = trimesh.creation.box([0.2, 0.2, 0.2])
    check_bones_in_skin(skin, [("in", inside)], "skin.stl")
    out = inside.copy()
    out.apply_translation([0.45, 0, 0])
    with pytest.raises(ValueError, match=r"^out: bone outside the skin: 4 of its 8 vertices.*skin.stl"):
        check_bones_in_skin(skin, [("in", inside), ("out", out)], "skin.stl")
    # a U-shaped skin and a bar whose ends lie in its two arms: every vertex inside, the bar across the gap
    skin_u = _u_prism()
    bar = trimesh.creation.box([0.7, 0.05, 0.05]).apply_translation([0, 0.2, 0.1])
    assert not self_intersections(skin_u.vertices, skin_u.faces)
    with pytest.raises(ValueError, match=r"^bar: bone crossing the skin: \d+ of its faces cross the skin"):
        check_bones_in_skin(skin_u, [("bar", bar)], "skin.stl")
