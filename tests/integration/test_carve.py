"""The carved tissue mesh (exutorso/geometry/carve.py) and its cache, on a small torso-like
subject that meshes in seconds: a box-shaped skin around three bones, one of two overlapping
pieces (as the synthetic vertebrae are), one touching it (as L4 and L5 do) and a thin tube
(a rib)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

pytest.importorskip("netgen")
pytest.importorskip("skimage")
pytest.importorskip("gpytoolbox")

from exutorso.geometry import carve  # noqa: E402
from exutorso.geometry import mesh_cache  # noqa: E402
from exutorso.geometry.subject import Bone, Subject  # noqa: E402
from exutorso.geometry.surface import _UnionInsideTest  # noqa: E402

SIZES = carve.MeshSizes(global_m=0.02, skin_m=0.02, band_skin_m=0.02, rib_m=0.002, vertebra_m=0.006,
                        sternum_m=0.006, pelvis_m=0.008, grading=0.4)


def _subject() -> tuple[trimesh.Trimesh, Subject]:
    body = trimesh.creation.icosphere(subdivisions=3, radius=0.012)
    proc = trimesh.creation.capsule(height=0.02, radius=0.005)
    proc.apply_translation((0.0, 0.0, -0.012))  # overlaps the body: two closed pieces
    v1 = trimesh.util.concatenate([body, proc])
    v1.apply_translation((0.0, 0.03, 0.0))
    v2 = trimesh.creation.icosphere(subdivisions=3, radius=0.014)
    v2.apply_translation((0.0, 0.03 - 0.012 - 0.014, 0.0))  # touches v1's lowest point
    rib = trimesh.creation.cylinder(radius=0.003, height=0.06, sections=16)
    rib.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    rib.apply_translation((0.0, 0.075, 0.0))
    bones = [Bone("T1", "vertebra", v1, np.asarray(v1.centroid)), Bone("T2", "vertebra", v2, np.asarray(v2.centroid)),
             Bone("rib_L1", "rib", rib, np.asarray(rib.centroid))]
    skin = trimesh.creation.box(extents=(0.12, 0.16, 0.1))
    skin.apply_translation((0.0, 0.03, 0.0))
    return skin, Subject("small", bones, {}, {}, {})


@pytest.fixture(scope="module")
def carved():
    skin, subject = _subject()
    mesh, surfaces = carve.carved_mesh(skin, subject, SIZES)
    return skin, subject, mesh, surfaces


@pytest.fixture(scope="module")
def carved_again(tmp_path_factory):
    """The same subject carved a second time, through the cache on an empty folder (a miss:
    the mesher runs again, on a new copy of the inputs): ``(cache folder, mesh, bone
    surfaces, cache record)``. test_deterministic compares it with :func:`carved`;
    test_cache_round_trip reads it back from the cache."""
    skin, subject = _subject()
    folder = tmp_path_factory.mktemp("carve-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("EXUTORSO_MESH_CACHE", str(folder))
        mesh, surfaces, rec = mesh_cache.carved_mesh_cached(skin, subject, SIZES)
    return folder, mesh, surfaces, rec


def _union_volume(mesh, n=200_000, seed=0) -> float:
    rng = np.random.default_rng(seed)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    x = rng.uniform(lo, hi, (n, 3))
    return float(_UnionInsideTest(carve._pieces(mesh))(x).mean() * np.prod(hi - lo))


def _tet_volume(mesh) -> float:
    p = mesh.nodes[mesh.tets]
    return float(np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])).sum() / 6)


def _farther_than(mesh, x, gap) -> np.ndarray:
    """``|signed distance of x to mesh| > gap``, computed only for the points within ``gap``
    of the mesh's bounding box (a point farther from the box is farther from the mesh)."""
    lo, hi = mesh.bounds
    far = np.linalg.norm(np.maximum(0.0, np.maximum(lo - x, x - hi)), axis=1) > gap
    near = np.flatnonzero(~far)
    if len(near):
        far[near] = np.abs(trimesh.proximity.signed_distance(mesh, x[near])) > gap
    return far


def test_grid_occupancy_matches_the_exact_inside_test():
    _, subject = _subject()
    m = subject.bones[0].mesh
    p = 0.000973  # no grid point on a face of the boxes (there the two tests may differ)
    lo = m.vertices.min(axis=0) - 0.00211
    shape = tuple(np.ceil((m.vertices.max(axis=0) + 0.002 - lo) / p).astype(int) + 1)
    occ = carve.grid_occupancy(carve._pieces(m), lo, shape, p)
    ax = [lo[k] + p * np.arange(shape[k]) for k in range(3)]
    x = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
    ref = _UnionInsideTest(carve._pieces(m))(x).reshape(shape)
    assert occ.sum() > 1000
    assert np.array_equal(occ, ref)


def test_region_volume_is_skin_minus_bones(carved):
    skin, subject, mesh, surfaces = carved
    # exactly the region between the mesher's surfaces (less the peeled boundary slivers)
    skin_surf = trimesh.Trimesh(mesh.nodes, mesh.skin_faces, process=False)
    between = skin_surf.volume - sum(trimesh.Trimesh(s.vertices, s.faces).volume for s in surfaces)
    assert _tet_volume(mesh) == pytest.approx(between, rel=1e-3)
    # and the input's skin volume minus the union of its bones, to the surfaces' accuracy
    expected = skin.volume - sum(_union_volume(b.mesh) for b in subject.bones)
    assert _tet_volume(mesh) == pytest.approx(expected, rel=0.01)


def test_no_tissue_inside_the_bones(carved):
    skin, subject, mesh, surfaces = carved
    c = mesh.nodes[mesh.tets].mean(axis=1)
    inside_mesher_bones = _UnionInsideTest([trimesh.Trimesh(s.vertices, s.faces) for s in surfaces])(c)
    assert not inside_mesher_bones.any()
    # the input bones: the share of their volume covered by tissue tets, sampled, is small
    # away from the gap that keeps a touching pair apart (there the tissue is on purpose)
    for i, b in enumerate(subject.bones):
        rng = np.random.default_rng(1)
        lo, hi = b.mesh.vertices.min(axis=0), b.mesh.vertices.max(axis=0)
        x = rng.uniform(lo, hi, (20000, 3))
        x = x[_UnionInsideTest(carve._pieces(b.mesh))(x)]
        for j, other in enumerate(subject.bones):
            if j != i:
                x = x[_farther_than(other.mesh, x, carve.GAP_M)]
        covered = carve.tissue_cover(mesh, x)
        assert covered.mean() < 0.05, (b.name, covered.mean())


def test_every_bone_surface_node_moves_with_its_bone(carved):
    _, subject, mesh, surfaces = carved
    from exutorso.geometry.bone_samples import _cavity_faces

    cav = _cavity_faces(mesh.tets, mesh.skin_faces, len(mesh.nodes))
    b = mesh.bone[cav]
    assert (b >= 0).all() and (b == b[:, :1]).all()  # every cavity face on one bone
    for s in surfaces:
        ids = np.flatnonzero(mesh.bone == s.index)
        d = trimesh.proximity.ProximityQuery(trimesh.Trimesh(s.vertices, s.faces)).signed_distance(mesh.nodes[ids])
        assert np.abs(d).max() < 1e-9
    skin_nodes = np.unique(mesh.skin_faces)
    assert (mesh.bone[skin_nodes] == -1).all()
    # the touching pair is kept apart by the gap
    d = trimesh.proximity.closest_point(trimesh.Trimesh(surfaces[1].vertices, surfaces[1].faces),
                                        surfaces[0].vertices)[1].min()
    assert d > 0.5 * carve.GAP_M


def test_quality_and_histogram(carved):
    mesh = carved[2]
    q = mesh.quality
    assert q["n_inverted"] == 0
    assert q["min_dihedral_deg"] >= carve.MIN_DIHEDRAL_DEG
    assert sum(q["dihedral_histogram"]["counts"]) == mesh.n_tets
    assert set(q["bone_surfaces"]) == {"T1", "T2", "rib_L1"}


def test_deterministic(carved, carved_again):
    mesh = carved[2]
    _, again, _, rec = carved_again
    assert not rec["hit"]  # made again by the mesher, not read from a cache
    for name in ("nodes", "tets", "bone", "skin_faces"):
        assert np.array_equal(getattr(mesh, name), getattr(again, name)), name


def test_cache_key_changes_with_every_input(monkeypatch):
    skin, subject = _subject()
    base = mesh_cache.cache_key(skin, subject, SIZES)
    assert mesh_cache.cache_key(skin, subject, SIZES) == base
    s2 = skin.copy()
    s2.vertices[0, 0] += 1e-12
    assert mesh_cache.cache_key(s2, subject, SIZES) != base
    _, sub2 = _subject()
    sub2.bones[2].mesh.vertices[3, 1] += 1e-12
    assert mesh_cache.cache_key(skin, sub2, SIZES) != base
    _, sub3 = _subject()
    sub3.bones[0] = dataclasses.replace(sub3.bones[0], name="T3")
    assert mesh_cache.cache_key(skin, sub3, SIZES) != base
    assert mesh_cache.cache_key(skin, subject, SIZES.scaled(0.9)) != base
    assert mesh_cache.cache_key(skin, subject, dataclasses.replace(SIZES, grading=0.5)) != base
    assert mesh_cache.cache_key(skin, subject, SIZES, gap=0.003) != base
    libs = mesh_cache.library_versions()
    monkeypatch.setattr(mesh_cache, "library_versions", lambda: dict(libs, **{"netgen-mesher": "0.0"}))
    assert mesh_cache.cache_key(skin, subject, SIZES) != base


def test_cache_round_trip(tmp_path, monkeypatch, carved, carved_again):
    import shutil

    skin, subject, mesh, _ = carved
    # the first call (the fixture: a miss on an empty folder, the mesher run) and its entry
    folder, m1, s1, r1 = carved_again
    shutil.copytree(folder, tmp_path, dirs_exist_ok=True)
    monkeypatch.setenv("EXUTORSO_MESH_CACHE", str(tmp_path))
    m2, s2, r2 = mesh_cache.carved_mesh_cached(skin, subject, SIZES)
    assert not r1["hit"] and r2["hit"] and r2["load_s"] < 1.0
    assert len(list(tmp_path.glob("*.npz"))) == 1
    for name in ("nodes", "tets", "bone", "skin_faces"):
        assert np.array_equal(getattr(m1, name), getattr(m2, name))
        assert np.array_equal(getattr(m1, name), getattr(mesh, name))
    assert [len(s.faces) for s in s1] == [len(s.faces) for s in s2]
    assert m2.quality["n_tets"] == m1.quality["n_tets"]
    # a damaged entry is made again, not used
    path = next(tmp_path.glob("*.npz"))
    path.write_bytes(b"not a mesh")
    _, _, r3 = mesh_cache.carved_mesh_cached(skin, subject, SIZES)
    assert not r3["hit"]


def test_bone_outside_the_skin_is_refused():
    skin, subject = _subject()
    subject.bones[2].mesh.apply_translation((0.0, 0.08, 0.0))  # the rib through the top of the skin
    with pytest.raises(carve.CarveError, match="rib_L1"):
        carve.carved_mesh(skin, subject, SIZES)


def test_mesh_sizes_are_checked():
    with pytest.raises(ValueError, match="rib_m"):
        dataclasses.replace(SIZES, rib_m=-1.0).check("tissue.mesh_sizes")
    with pytest.raises(ValueError, match="grading"):
        dataclasses.replace(SIZES, grading=3.0).check("tissue.mesh_sizes")


def test_case_keys_of_the_carved_mesh():
    from exutorso.case import CaseError, carved_sizes, validate

    base = {"tissue": {"enabled": True, "bones": "carved"}}
    t = validate(base, "case.toml").data["tissue"]
    assert carved_sizes(t) == carve.SIZE_TIERS["default"]
    t = validate({"tissue": {"bones": "carved", "size": "coarse", "size_scale": 0.9,
                             "mesh_sizes": {"rib_m": 0.003}}}, "case.toml").data["tissue"]
    assert carved_sizes(t).rib_m == pytest.approx(0.0027)
    assert carved_sizes(t).global_m == pytest.approx(0.9 * carve.SIZE_TIERS["coarse"].global_m)
    t = validate({"tissue": {"bones": "carved", "n_tets": 160000}}, "case.toml").data["tissue"]
    assert carved_sizes(t).vertebra_m == pytest.approx(0.5 * carve.SIZE_TIERS["default"].vertebra_m)
    bad = [
        ({"bones": "carved", "bone_sample_ratio": 0.5}, "tissue.bone_sample_ratio.*mesh_sizes"),
        ({"bones": "carved", "mesh_seed": 2}, "tissue.mesh_seed.*size_scale = 0.9"),
        ({"bones": "carved", "skin_relax": 3}, "tissue.skin_relax"),
        ({"bones": "carved", "mesh_sizes": {"ribs": 0.003}}, "unknown key tissue.mesh_sizes.ribs"),
        ({"bones": "carved", "mesh_sizes": {"rib_m": -1.0}}, "rib_m"),
        ({"bones": "carved", "size": "huge"}, "tissue.size = 'huge'"),
        ({"bones": "carved", "size_scale": 0.0}, "tissue.size_scale"),
        ({"bones": "glued"}, "tissue.bones = 'glued'"),
        ({"size": "coarse"}, "set tissue.bones = 'carved'"),
        ({"mesh_sizes": {"rib_m": 0.003}}, "set tissue.bones = 'carved'"),
    ]
    for tissue, msg in bad:
        with pytest.raises(CaseError, match=msg):
            validate({"tissue": tissue}, "case.toml")


def test_a_mesh_the_mesher_cannot_make_is_bad_input(monkeypatch):
    """A carved mesh that cannot be made is a CaseError (exit 2) naming the case file."""
    from exutorso import model
    from exutorso.case import CaseError, validate

    def fail(*a, **k):
        raise carve.CarveError("bone 'T1' (surface mesh at 5.00 mm): Netgen aborted")

    monkeypatch.setattr("exutorso.geometry.mesh_cache.carved_mesh_cached", fail)
    from pathlib import Path

    case = validate({"tissue": {"enabled": True, "bones": "carved"}}, "my_case.toml", Path("my_case.toml"))
    skin, subject = _subject()
    with pytest.raises(CaseError, match="my_case.toml.*T1"):
        model._carved_mesh(case, subject, skin)


def test_refinement_and_tet10_work_on_a_carved_mesh(carved):
    from exutorso.geometry.refine import refine
    from exutorso.geometry.tetmesh import mesh_quality, quadratic_mesh

    skin, _, mesh, surfaces = carved
    bones = [trimesh.Trimesh(s.vertices, s.faces, process=False) for s in surfaces]
    fine = refine(mesh, 1, skin=skin, bone_meshes=bones)
    assert fine.n_tets == 8 * mesh.n_tets
    assert mesh_quality(fine.nodes, fine.tets)["n_inverted"] == 0
    assert _tet_volume(fine) == pytest.approx(_tet_volume(mesh), rel=0.01)
    quad = quadratic_mesh(mesh, skin=skin)
    assert quad.tets.shape[1] == 10 and quad.skin_faces.shape[1] == 6
    # a mid-edge node between two nodes of one bone moves with that bone
    e = quad.tets[:, [4]].ravel()
    a, b = quad.tets[:, 0], quad.tets[:, 1]
    same = (quad.bone[a] >= 0) & (quad.bone[a] == quad.bone[b])
    assert (quad.bone[e[same]] == quad.bone[a[same]]).all()


def test_memory_is_checked_on_the_carved_mesh_itself(monkeypatch, carved):
    """tissue.n_tets does not count a carved mesh's tets: the memory check uses the mesh made."""
    from pathlib import Path

    from exutorso import model, validation
    from exutorso.case import CaseError, validate

    skin, subject, mesh, surfaces = carved
    monkeypatch.setattr("exutorso.geometry.mesh_cache.carved_mesh_cached",
                        lambda *a, **k: (mesh, surfaces, {"hit": True}))
    monkeypatch.setattr(validation, "available_memory_mib", lambda: validation.estimate_memory_mib(mesh.n_tets) / 2)
    case = validate({"tissue": {"enabled": True, "bones": "carved", "skin": ""}}, "my_case.toml", Path("my_case.toml"))
    monkeypatch.setattr(subject, "skin", skin)
    with pytest.raises(CaseError, match=f"the carved mesh has {mesh.n_tets} tets"):
        model.build_tissue(case, subject, None)


def test_bone_surfaces_follow_their_sizes():
    """The bone surfaces are meshed at the asked size and no finer: edges about the size, the
    triangles about the area over sqrt(3) h^2 / 4, and a scaled size field scales them by the
    scale to the power -2 (a refinement family; Netgen's STL mesher gave the same triangles
    at 5 and 8 mm)."""
    _, subject = _subject()
    sizes = dataclasses.replace(SIZES, rib_m=0.003, vertebra_m=0.004)
    counts = {}
    for sc in (1.0, 0.8):
        surfaces = carve.bone_surfaces(subject, sizes.scaled(sc))
        for s in surfaces:
            h = sizes.scaled(sc).of_kind(s.kind)
            m = trimesh.Trimesh(s.vertices, s.faces, process=False)
            assert np.median(m.edges_unique_length) == pytest.approx(h, rel=0.15), (s.name, sc)
            assert len(s.faces) == pytest.approx(m.area / (np.sqrt(3) / 4 * h * h), rel=0.25), (s.name, sc)
            counts[s.name, sc] = len(s.faces)
    for name in ("T1", "T2", "rib_L1"):
        assert counts[name, 0.8] / counts[name, 1.0] == pytest.approx(0.8 ** -2, rel=0.15), name


def test_a_rib_is_meshed_no_coarser_than_its_thickness():
    """A rib asked at a size above its thickness (the small rib: 6 mm across) is meshed at its
    thickness at most, and keeps its volume (at 15 mm its surface would be a sheet)."""
    _, subject = _subject()
    sizes = dataclasses.replace(SIZES, rib_m=0.015)
    (rib,) = [s for s in carve.bone_surfaces(subject, sizes) if s.kind == "rib"]
    assert 0.004 <= rib.size_m <= 0.0061
    assert rib.volume_ratio == pytest.approx(1.0, abs=0.1)


def test_a_collapsed_bone_surface_is_made_finer(monkeypatch):
    """Without the rib's cap, its surface at 15 mm encloses less than half the rib: it is
    refused and made again finer until it holds the volume (or a CarveError names the bone)."""
    from exutorso.geometry import carve_bones

    _, subject = _subject()
    monkeypatch.setattr(carve_bones, "RIB_SIZE_OF_THICKNESS", 100.0)
    sizes = dataclasses.replace(SIZES, rib_m=0.015)
    rib = carve_bones._one_bone(subject, 2, sizes, carve.GAP_M, [])
    assert rib.size_m < 0.015 and rib.volume_ratio >= carve_bones.MIN_VOLUME_RATIO
    monkeypatch.setattr(carve_bones, "COLLAPSE_TRIES", 0)
    with pytest.raises(carve.CarveError, match="bone 'rib_L1': its surface at .* encloses"):
        carve_bones._one_bone(subject, 2, sizes, carve.GAP_M, [])


def test_interior_slivers_are_smoothed_away():
    """A free node pushed near the boundary of its star (an octahedron around it) makes
    slivers; :func:`_smooth_slivers` moves it back and the boundary nodes stay."""
    from exutorso.geometry import carve_volume
    from exutorso.geometry.tet_geometry import _dihedral_angles, _orient_tets

    ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=float)
    nodes = np.vstack([ring, [[0, 0, 1], [0, 0, -1], [0.02, 0.01, 0.93]]])
    tets = np.array([[i, (i + 1) % 4, pole, 6] for pole in (4, 5) for i in range(4)])
    _orient_tets(nodes, tets)
    owner = np.array([-2] * 6 + [-1])
    assert _dihedral_angles(nodes, tets).min() < carve_volume.MIN_DIHEDRAL_DEG
    moved, n = carve_volume._smooth_slivers(nodes, tets, owner)
    assert n >= 1
    assert np.array_equal(moved[:6], nodes[:6])
    assert _dihedral_angles(moved, tets).min() >= carve_volume.MIN_DIHEDRAL_DEG
