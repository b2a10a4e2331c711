"""The geometry of tetrahedra and of their edges, shared by the tet mesh
(:mod:`~exutorso.geometry.tetmesh`), its uniform refinement (:mod:`~exutorso.geometry.refine`),
the meshers (:mod:`~exutorso.geometry.mesher`, :mod:`~exutorso.geometry.local_delaunay`,
:mod:`~exutorso.geometry.carve_volume`) and the bond to the bones
(:mod:`~exutorso.geometry.bone_samples`); it imports none of them.

* per tet: signed volume, radius ratio ``rho = 3 r_in / R_circ`` and circumcentre
  (:func:`_tet_geometry`), positive orientation (:func:`_orient_tets`), dihedral angles
  (:func:`_dihedral_angles`), the outward faces :data:`_TET_FACES`;
* the edges of a linear mesh, one mid-edge node each (:func:`tet10_connectivity`, in the
  order :data:`TET10_EDGES`), which of them lie on the skin or on a bone cavity
  (:func:`boundary_edges`), and where their mid-edge nodes belong on the true surfaces
  (:func:`surface_targets`: the refined and the curved 10-node meshes both move them there).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

# face j of a positively oriented tet (v0, v1, v2, v3) is opposite vertex j, outward winding
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def _tet_geometry(nodes: np.ndarray, tets: np.ndarray):
    """Signed volume (m,), radius ratio (m,), circumcentre (m,3) of each tet (on the cores
    for many tets: :func:`exutorso.geometry.surface.split_rows`)."""
    from .surface import split_rows

    return split_rows(_tet_geometry_rows, tets, nodes)


def _tet_geometry_rows(tets: np.ndarray, nodes: np.ndarray):
    p = nodes[tets]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    det = np.einsum("ij,ij->i", e1, np.cross(e2, e3))
    vol = det / 6.0
    # face areas
    faces = p[:, _TET_FACES]  # (m,4,3,3)
    fa = 0.5 * np.linalg.norm(np.cross(faces[:, :, 1] - faces[:, :, 0], faces[:, :, 2] - faces[:, :, 0]), axis=2)
    area = fa.sum(axis=1)
    # circumcentre relative to p0: solve [e1;e2;e3] c = 0.5 |e|^2
    rhs = 0.5 * np.stack([np.einsum("ij,ij->i", e, e) for e in (e1, e2, e3)], axis=1)
    num = (rhs[:, 0:1] * np.cross(e2, e3) + rhs[:, 1:2] * np.cross(e3, e1) + rhs[:, 2:3] * np.cross(e1, e2))
    with np.errstate(divide="ignore", invalid="ignore"):
        cc_rel = num / det[:, None]
        R = np.linalg.norm(cc_rel, axis=1)
        r_in = 3.0 * np.abs(vol) / area
        rho = np.where(det != 0, 3.0 * r_in / R, 0.0)
    rho = np.where(np.isfinite(rho), rho, 0.0) * np.sign(det)
    return vol, rho, p[:, 0] + np.where(np.isfinite(cc_rel), cc_rel, 0.0)


def _orient_tets(nodes: np.ndarray, tets: np.ndarray, neighbors: np.ndarray | None = None):
    """Orient ``tets`` positively in place (swapping vertices 0 and 1 flips a tet; the
    ``neighbors``, indexed by opposite vertex, are swapped with them) and return their
    volume, radius ratio (both positive) and circumcentre."""
    vol, rho, cc = _tet_geometry(nodes, tets)
    neg = vol < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    if neighbors is not None:
        neighbors[neg] = neighbors[neg][:, [1, 0, 2, 3]]
    return np.abs(vol), np.abs(rho), cc


def _dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m, 6) interior dihedral angles [deg]."""
    p = nodes[tets]
    faces = p[:, _TET_FACES]
    n = np.cross(faces[:, :, 1] - faces[:, :, 0], faces[:, :, 2] - faces[:, :, 0])
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-300)
    out = []
    for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
        c = np.clip(-np.einsum("ij,ij->i", n[:, a], n[:, b]), -1.0, 1.0)
        out.append(np.degrees(np.arccos(c)))
    return np.stack(out, axis=1)


def _signed_volumes(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(m,)`` signed volumes of the tets ``t`` over the nodes ``x`` (positive for a
    positively oriented tet)."""
    a, b, c, d = (x[t[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


#: Corner pairs of the mid-edge nodes 4..9 of a 10-node tet (VTK / Gmsh order).
TET10_EDGES = np.array([[0, 1], [1, 2], [0, 2], [0, 3], [1, 3], [2, 3]])


def tet10_connectivity(tets: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Mid-edge nodes of a linear tet mesh.

    ``tets : (m, 4) int`` corner connectivity over ``n_nodes`` nodes. Returns
    ``(tets10, edges)``: ``tets10 : (m, 10) int`` (corners, then the mid-edge nodes of
    :data:`TET10_EDGES`), and ``edges : (n_edges, 2) int`` the corner pair of each new node
    ``n_nodes + k`` (each mesh edge once, sorted pair).
    """
    tets = np.asarray(tets, dtype=np.intp)
    pairs = np.sort(tets[:, TET10_EDGES], axis=2)                # (m, 6, 2)
    key = pairs[..., 0] * n_nodes + pairs[..., 1]
    uniq, inv = np.unique(key.ravel(), return_inverse=True)
    edges = np.stack(np.divmod(uniq, n_nodes), axis=1)
    return np.concatenate([tets, n_nodes + inv.reshape(-1, 6)], axis=1), edges


def _edge_index(keys: np.ndarray, pairs: np.ndarray, n: int, what: str) -> np.ndarray:
    p = np.sort(pairs, axis=-1)
    k = p[..., 0] * n + p[..., 1]
    pos = np.searchsorted(keys, k)
    if np.any(pos >= len(keys)) or np.any(keys[np.minimum(pos, len(keys) - 1)] != k):
        raise ValueError(f"refine: a {what} edge is not an edge of the tets (inconsistent TetMesh)")
    return pos


def _closest(surface, points: np.ndarray) -> np.ndarray:
    import trimesh

    if len(points) == 0:
        return points
    q, _, _ = trimesh.proximity.closest_point(surface, points)
    return np.asarray(q, dtype=float)


def boundary_edges(mesh, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``edges`` (sorted corner pairs, the order of :func:`tet10_connectivity`)
    of the skin edges and of the edges of the other boundary faces (bone cavities) that are
    not skin edges."""
    tets = np.asarray(mesh.tets, dtype=np.int64)[:, :4]
    n = len(mesh.nodes)
    edges = np.asarray(edges, dtype=np.int64)
    keys = edges[:, 0] * n + edges[:, 1]
    sf = np.asarray(mesh.skin_faces, dtype=np.int64)[:, :3]
    skin_e = np.unique(_edge_index(keys, sf[:, [[0, 1], [1, 2], [2, 0]]], n, "skin face"))
    faces = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    fk, cnt = np.unique(faces[:, 0] * n * n + faces[:, 1] * n + faces[:, 2], return_counts=True)
    bnd = fk[cnt == 1]
    bnd = np.stack([bnd // (n * n), (bnd // n) % n, bnd % n], axis=1)
    sk = np.sort(sf, axis=1)
    is_skin = np.isin(bnd[:, 0] * n * n + bnd[:, 1] * n + bnd[:, 2], sk[:, 0] * n * n + sk[:, 1] * n + sk[:, 2])
    cav = bnd[~is_skin]
    cav_e = np.unique(_edge_index(keys, cav[:, [[0, 1], [1, 2], [2, 0]]], n, "cavity face")) if len(cav) else \
        np.zeros(0, dtype=np.int64)
    return skin_e, np.setdiff1d(cav_e, skin_e)


def surface_targets(mesh, edges: np.ndarray, *, skin=None, bone_meshes: Sequence | None = None) -> np.ndarray:
    """``(n_edges, 3)`` where the mid-edge node of each edge of a linear ``mesh`` belongs:
    the closest point of ``skin`` for a skin edge, of its bone's surface (``bone_meshes``)
    for a bone-cavity edge (both ends on one bone, on a boundary face that is not skin),
    and the edge midpoint otherwise (or without the surfaces). ``edges`` are the sorted
    corner pairs of :func:`tet10_connectivity` (its order).
    Shared by :func:`exutorso.geometry.refine.refine_uniform` and the curved 10-node mesh
    (:func:`exutorso.geometry.tetmesh.quadratic_mesh`)."""
    x = np.asarray(mesh.nodes, dtype=float)
    edges = np.asarray(edges, dtype=np.int64)
    mid = 0.5 * (x[edges[:, 0]] + x[edges[:, 1]])
    target = mid.copy()
    if skin is None and bone_meshes is None:
        return target
    b = np.asarray(mesh.bone, dtype=np.int64)
    same = (b[edges[:, 0]] == b[edges[:, 1]]) & (b[edges[:, 0]] >= 0)
    skin_e, cav_e = boundary_edges(mesh, edges)
    cav_e = cav_e[same[cav_e]]                       # both ends on one bone
    if skin is not None:
        target[skin_e] = _closest(skin, mid[skin_e])
    if bone_meshes is not None and len(cav_e):
        owner = b[edges[cav_e, 0]]
        for k in np.unique(owner):
            sel = cav_e[owner == k]
            target[sel] = _closest(bone_meshes[int(k)], mid[sel])
    return target
