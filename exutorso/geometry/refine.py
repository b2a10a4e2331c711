r"""Uniform (nested) refinement of a tissue mesh: every tetrahedron into eight.

Why. Meshes generated afresh for each size are not nested: each is another random
realisation of the same target edge, and at the torso's size their answers scatter by a
few per cent between neighbouring sizes, which hides the discretisation error that a
convergence study measures. Subdividing one mesh uniformly gives a sequence
``h, h/2, h/4`` of the same mesh topology, in which the error falls off as a power of
``h`` and Richardson extrapolation applies (:mod:`exutorso.study.convergence`).

Data path: :class:`exutorso.geometry.mesh.TetMesh` (corner mesh) -> one new node per edge ->
eight tets per tet, four skin faces per skin face -> boundary mid-edge nodes moved
onto the true surfaces -> :class:`TetMesh` (``quality`` recomputed).

Subdivision (Bey 1995, "Tetrahedral grid refinement", Computing 55:355). A tet with
corners 0-3 and mid-edge nodes m01 ... m23 gives four corner tets (each corner with its
three mid-edge nodes) and an inner octahedron. The octahedron is cut along its shortest
diagonal (m01-m23, m02-m13 or m03-m12) into four tets around it; cutting along the
shortest one keeps the element quality from degrading over repeated refinement. Every
new tet is oriented positively.

Geometry. A mid-edge node of a skin edge is moved to the closest point of the skin
surface (``skin``, the surface the mesh was made from), and a mid-edge node of a bone
cavity edge (both ends on one bone, on a boundary face that is not skin) to the
closest point of that bone's surface. So the refined meshes converge to the torso's
geometry, not only to the faceted surface of the coarse mesh (the faceting error of a
linear mesh is O(h^2), the order of the discretisation error). Where moving a node
all the way would make one of its tets worse than half its radius ratio at the edge
midpoint (and worse than the worst tet of the unmoved mesh), it is moved part of the
way (1/2, 1/4, ...) or not at all; the count of nodes not moved all the way is recorded
(``quality['refine_unsnapped']``).

Bone attachment. A mid-edge node between two nodes of one bone moves with that bone,
as the midpoint of that edge already does in the coarse mesh; every other new node is
free. The bone-sample map ``sample_node`` keeps its meaning (corner nodes keep their
indices).
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from .tet_geometry import (  # noqa: F401  (boundary_edges, surface_targets: importable from here as before)
    _edge_index, _signed_volumes, _tet_geometry, boundary_edges, surface_targets, tet10_connectivity,
)
from .tetmesh import TetMesh, mesh_quality

__all__ = ["refine_uniform", "refine", "surface_targets", "boundary_edges"]

# local numbering of the mid-edge nodes: m01, m02, m03, m12, m13, m23 (nodes 4-9)
M01, M02, M03, M12, M13, M23 = range(4, 10)
# corner tets: each corner with the mid-edge nodes of its three edges
_CORNER = np.array([[0, M01, M02, M03], [M01, 1, M12, M13], [M02, M12, 2, M23], [M03, M13, M23, 3]])
# inner octahedron: per diagonal, its two ends and the cycle of the other four around it
_DIAGONALS = (
    ((M01, M23), (M02, M03, M13, M12)),
    ((M02, M13), (M01, M03, M23, M12)),
    ((M03, M12), (M01, M02, M23, M13)),
)


def _inner(diagonal: int) -> np.ndarray:
    (a, b), c = _DIAGONALS[diagonal]
    return np.array([[a, b, c[i], c[(i + 1) % 4]] for i in range(4)])


_INNER = [_inner(d) for d in range(3)]


# columns of :func:`exutorso.geometry.tet_geometry.tet10_connectivity` (corners, then the edges
# 01, 12, 02, 03, 13, 23) in the local numbering above
_FROM_TET10 = np.array([0, 1, 2, 3, 4, 6, 7, 5, 8, 9])


def refine_uniform(mesh, *, skin=None, bone_meshes: Sequence | None = None):
    """One level of uniform refinement of a linear :class:`exutorso.geometry.mesh.TetMesh`.

    ``skin`` (``trimesh``) and ``bone_meshes`` (one ``trimesh`` per bone, in the order of
    ``mesh.bone``'s indices) are the true surfaces; mid-edge nodes of skin and cavity
    edges are moved onto them (see the module docstring). Without them the new nodes stay
    at the edge midpoints. Returns the refined TetMesh (8x the tets, 4x the skin faces)."""
    t0 = time.perf_counter()
    tets = np.asarray(mesh.tets, dtype=np.int64)
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"refine: needs a linear (4-node) tet mesh, got tets of shape {tets.shape}; refine "
                         "first, then make the mesh quadratic")
    x = np.asarray(mesh.nodes, dtype=float)
    n = len(x)
    tets10, edges = tet10_connectivity(tets, n)
    nodes_of = tets10[:, _FROM_TET10]                                   # (m, 10) local numbering
    keys = edges[:, 0] * n + edges[:, 1]
    mid = 0.5 * (x[edges[:, 0]] + x[edges[:, 1]])
    b = np.asarray(mesh.bone, dtype=np.int64)
    same = (b[edges[:, 0]] == b[edges[:, 1]]) & (b[edges[:, 0]] >= 0)
    new_bone = np.where(same, b[edges[:, 0]], -1)
    sf = np.asarray(mesh.skin_faces, dtype=np.int64)
    target = surface_targets(mesh, edges, skin=skin, bone_meshes=bone_meshes)

    # the new tets: four corner tets and four around the octahedron's shortest diagonal
    xn = np.concatenate([x, mid])
    diag = np.stack([np.linalg.norm(xn[nodes_of[:, a]] - xn[nodes_of[:, c]], axis=1)
                     for (a, c), _ in _DIAGONALS], axis=1).argmin(axis=1)
    parts = [nodes_of[:, _CORNER[i]] for i in range(4)]
    inner = np.empty((len(tets), 4, 4), dtype=np.int64)
    for d in range(3):
        sel = diag == d
        inner[sel] = nodes_of[sel][:, _INNER[d]]
    T = np.concatenate([np.stack(parts, axis=1), inner], axis=1).reshape(-1, 4)
    v0 = _signed_volumes(xn, T)
    flip = v0 < 0
    T[flip] = T[flip][:, [0, 2, 1, 3]]
    v0 = np.abs(v0)

    # move the boundary mid-edge nodes onto the surfaces, as far as the element quality allows
    moved = np.flatnonzero(np.any(target != mid, axis=1))
    unsnapped = 0
    if len(moved):
        rho0 = _tet_geometry(xn, T)[1]
        floor = np.minimum(0.5 * rho0, rho0.min())       # a tet may not get worse than this
        frac = np.ones(len(moved))
        for _ in range(8):
            xs = xn.copy()
            xs[n + moved] = mid[moved] + frac[:, None] * (target[moved] - mid[moved])
            rho = _tet_geometry(xs, T)[1]
            bad = rho < floor
            if not bad.any():
                break
            hit = np.isin(n + moved, np.unique(T[bad]))
            frac[hit] = np.where(frac[hit] > 0.2, 0.5 * frac[hit], 0.0)
        else:
            frac[np.isin(n + moved, np.unique(T[bad]))] = 0.0
            xs = xn.copy()
            xs[n + moved] = mid[moved] + frac[:, None] * (target[moved] - mid[moved])
        unsnapped = int(np.sum(frac < 1.0))
        xn = xs
    if np.any(_signed_volumes(xn, T) <= 0):
        raise ValueError("refine: the subdivided mesh has an inverted tet (the input mesh is degenerate)")

    SF = np.concatenate([sf, n + _edge_index(keys, sf[:, [[0, 1], [1, 2], [2, 0]]], n, "skin face")], axis=1)
    a, bb, c, mab, mbc, mca = (SF[:, i] for i in range(6))
    SF = np.stack([np.stack([a, mab, mca], 1), np.stack([mab, bb, mbc], 1), np.stack([mca, mbc, c], 1),
                   np.stack([mab, mbc, mca], 1)], axis=1).reshape(-1, 3)
    bone = np.concatenate([b, new_bone])
    q0 = dict(mesh.quality)
    q = dict(q0, **mesh_quality(xn, T, q0.get("skin_volume")))
    q["refine_levels"] = int(q0.get("refine_levels", 0)) + 1
    q["refine_base_n_tets"] = int(q0.get("refine_base_n_tets", len(tets)))
    q["refine_unsnapped"] = int(q0.get("refine_unsnapped", 0)) + unsnapped
    q["refine_s"] = float(q0.get("refine_s", 0.0)) + time.perf_counter() - t0
    return TetMesh(nodes=xn, tets=T, bone=bone, skin_faces=SF, quality=q, sample_node=mesh.sample_node)


def refine(mesh, levels: int, *, skin=None, bone_meshes: Sequence | None = None):
    """``levels`` rounds of :func:`refine_uniform` (0: the mesh itself)."""
    if not isinstance(levels, (int, np.integer)) or isinstance(levels, bool) or levels < 0:
        raise ValueError(f"refine: levels must be an integer >= 0, got {levels!r}")
    for _ in range(int(levels)):
        mesh = refine_uniform(mesh, skin=skin, bone_meshes=bone_meshes)
    return mesh
