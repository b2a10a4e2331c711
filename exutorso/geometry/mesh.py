"""Torso skin surface and the tetrahedral soft-tissue mesh with embedded bone nodes.

Data path: ``Subject`` -> :func:`synthetic_skin` (or :func:`load_skin`) -> :func:`sample_bones`
-> :func:`tetrahedralize` -> :func:`bond_cavity_nodes` (``tissue.bone_bond = "cavity"``) ->
:class:`TetMesh`. Global frame X = subject's left, Y = cranial,
Z = anterior; every length is in metres. No engine code is imported here.

The parts, one job each:

* :mod:`~exutorso.geometry.skin`: the skin surface (:func:`synthetic_skin`, :func:`load_skin`,
  :func:`bones_outside`);
* :mod:`~exutorso.geometry.bone_samples`: the bone nodes (:func:`sample_bones`) and the bond
  of the tissue to the bones over each bone's cavity (:func:`bond_cavity_nodes`);
* :mod:`~exutorso.geometry.mesher`: the tetrahedra (:func:`tetrahedralize`);
* :mod:`~exutorso.geometry.tetmesh`: the mesh and its quality (:class:`TetMesh`,
  :func:`mesh_quality`, :func:`edge_for_tets`, :func:`skin_nodes_and_normals`,
  :func:`quadratic_mesh`);
* :mod:`~exutorso.geometry.tet_geometry`: the geometry of tets and of their edges (volume,
  radius ratio, dihedral angles, mid-edge nodes on the true surfaces), shared by the mesh,
  the meshers and the refinement;
* :mod:`~exutorso.geometry.surface`: closed-surface helpers (inside test, sampling, checks).

This module puts them together (:func:`mesh_subject`) and keeps every name of the parts
importable from ``exutorso.geometry.mesh`` (and the old ``exutorso.mesh``).
"""

from __future__ import annotations

import trimesh

from .bone_samples import BONE_BONDS, bond_cavity_nodes, sample_bones  # noqa: F401
from .mesher import SKIN_RELAX, SKIN_SPACING_RANGE, MeshingError, tetrahedralize  # noqa: F401
from .skin import bones_outside, load_skin, synthetic_skin
from .surface import _InsideTest  # noqa: F401  (a name of the old single module)
from .tetmesh import (  # noqa: F401
    DEGENERATE_RADIUS_RATIO, RADIUS_RATIO_FLOOR, TET10_EDGES, TETS_PER_EDGE_CUBE, TetMesh, _dihedral_angles,
    _tet_geometry, edge_for_tets, mesh_quality, quadratic_mesh, skin_nodes_and_normals, tet10_connectivity,
)

__all__ = ["TetMesh", "mesh_subject", "synthetic_skin", "load_skin", "bones_outside", "sample_bones",
           "tetrahedralize", "MeshingError", "bond_cavity_nodes", "mesh_quality", "edge_for_tets", "skin_nodes_and_normals", "quadratic_mesh",
           "tet10_connectivity", "TET10_EDGES", "RADIUS_RATIO_FLOOR", "DEGENERATE_RADIUS_RATIO",
           "TETS_PER_EDGE_CUBE"]


def mesh_subject(
    subject,
    *,
    n_tets: int | None = 20000,
    target_edge: float | None = None,
    skin: trimesh.Trimesh | None = None,
    seed: int = 0,
    bone_bond: str = "cavity",
) -> tuple[trimesh.Trimesh, TetMesh]:
    """Skin (``skin``, else ``subject.skin``, else :func:`synthetic_skin`), bone samples at the
    target edge and the tet mesh with ``bone_meshes`` = the subject's bones (no tissue inside
    bones), bonded to the bones as ``bone_bond`` says (:data:`BONE_BONDS`; ``tissue.bone_bond``).
    ``target_edge`` [m] wins over ``n_tets``. Returns (skin, TetMesh)."""
    if bone_bond not in BONE_BONDS:
        raise ValueError(f"mesh_subject: bone_bond = {bone_bond!r}; valid: {', '.join(map(repr, BONE_BONDS))}")
    if skin is None:
        skin = subject.skin if subject.skin is not None else synthetic_skin(subject)
    if target_edge is None:
        if n_tets is None:
            raise ValueError("mesh_subject: give n_tets or target_edge")
        target_edge = edge_for_tets(float(skin.volume), int(n_tets))
    bp, bi = sample_bones(subject, target_edge, seed=seed)
    bones = [b.mesh for b in subject.bones]
    tm = tetrahedralize(skin, bp, bi, target_edge=target_edge, bone_meshes=bones, seed=seed)
    if bone_bond == "cavity":
        tm = bond_cavity_nodes(tm, bones)
    return skin, tm
