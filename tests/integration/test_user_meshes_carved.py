"""A user's damaged skin and bone files, repaired as they are read (exutorso/geometry/repair.py),
go through the carved mesher as clean ones do: on a small torso-like subject that meshes in
seconds (a box skin around a bone of two overlapping pieces and a second bone)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

pytest.importorskip("netgen")
pytest.importorskip("skimage")
pytest.importorskip("gpytoolbox")

from exutorso.geometry import carve  # noqa: E402
from exutorso.geometry.repair import read_surface  # noqa: E402
from exutorso.geometry.subject import Bone, Subject  # noqa: E402
from exutorso.geometry.surface import _UnionInsideTest  # noqa: E402

SIZES = carve.MeshSizes(global_m=0.02, skin_m=0.02, band_skin_m=0.02, rib_m=0.002, vertebra_m=0.006,
                        sternum_m=0.006, pelvis_m=0.008, grading=0.4)


def _export_mm(mesh: trimesh.Trimesh, faces: np.ndarray, path) -> None:
    trimesh.Trimesh(np.asarray(mesh.vertices) * 1e3, faces, process=False).export(path)


def test_repaired_user_surfaces_are_carved(tmp_path):
    skin = trimesh.creation.box(extents=(0.12, 0.16, 0.1)).subdivide().subdivide()  # 192 faces
    body = trimesh.creation.icosphere(subdivisions=3, radius=0.012)
    proc = trimesh.creation.capsule(height=0.02, radius=0.005)
    proc.apply_translation((0.0, 0.0, -0.012))
    v1 = trimesh.util.concatenate([body, proc])  # two overlapping closed pieces
    v1.apply_translation((0.0, 0.02, 0.0))
    v2 = trimesh.creation.icosphere(subdivisions=3, radius=0.012)
    v2.apply_translation((0.0, -0.03, 0.0))
    # the files as a user might have them: a triangle of the skin missing, faces of a bone
    # turned over, a face of the other given twice; in millimetres
    _export_mm(skin, np.delete(skin.faces, 7, axis=0), tmp_path / "skin.stl")
    f1 = np.asarray(v1.faces).copy()
    f1[:5] = f1[:5, ::-1]
    _export_mm(v1, f1, tmp_path / "T1.stl")
    _export_mm(v2, np.vstack([v2.faces, v2.faces[3]]), tmp_path / "T2.ply")
    user_skin, rec = read_surface(tmp_path / "skin.stl", 1e-3, "skin", one_part=True)
    assert [h["edges"] for h in rec["holes_filled"]] == [3]
    b1, rec1 = read_surface(tmp_path / "T1.stl", 1e-3, "T1")
    b2, rec2 = read_surface(tmp_path / "T2.ply", 1e-3, "T2")
    assert rec1["faces_reoriented"] == 5 and rec2["duplicate_faces_removed"] == 1
    assert user_skin.volume == pytest.approx(skin.volume, rel=1e-6)  # the flat hole filled flat
    bones = [Bone("T1", "vertebra", b1, np.asarray(b1.center_mass)), Bone("T2", "vertebra", b2, np.asarray(b2.center_mass))]
    mesh, _ = carve.carved_mesh(user_skin, Subject("user", bones, {}, {}, {}), SIZES)
    assert {int(b) for b in np.unique(mesh.bone[mesh.bone >= 0])} == {0, 1}
    p = mesh.nodes[mesh.tets]
    vol = float(np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])).sum() / 6)
    rng = np.random.default_rng(0)
    lo, hi = b1.vertices.min(axis=0), b1.vertices.max(axis=0)
    x = rng.uniform(lo, hi, (200_000, 3))
    union1 = float(_UnionInsideTest(carve._pieces(b1))(x).mean() * np.prod(hi - lo))
    assert vol == pytest.approx(skin.volume - union1 - b2.volume, rel=0.01)  # skin less the bones
