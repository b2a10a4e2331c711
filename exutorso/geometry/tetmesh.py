"""The tetrahedral tissue mesh at rest (:class:`TetMesh`), its element quality, the size of
a mesh for a target number of tets, the skin nodes with normals and areas, and the
10-node version of a linear mesh.

Quality criteria (:func:`mesh_quality`)
    radius ratio rho = 3 r_in / R_circ (1 for the regular tet). A tet is *inverted* if its
    signed volume is <= 0 and *degenerate* if rho < ``DEGENERATE_RADIUS_RATIO`` = 1e-3.
    The final mesh satisfies rho >= ``quality_floor`` (default ``RADIUS_RATIO_FLOOR`` =
    0.1) for every tet, hence no inverted or degenerate element. The mesh volume is
    smaller than the skin volume by the chord error of the surface sampling (O(h^2)) and
    the peeled boundary slivers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

RADIUS_RATIO_FLOOR = 0.1
"""Default lower bound of the radius ratio 3 r_in / R_circ of every final tet."""
DEGENERATE_RADIUS_RATIO = 1e-3
"""A tet with radius ratio below this is counted as degenerate by :func:`mesh_quality`."""
TETS_PER_EDGE_CUBE = 9.6
"""Calibration of :func:`edge_for_tets`: n_tets ~ TETS_PER_EDGE_CUBE * skin volume / h^3, with bone
samples at spacing h. Measured 10.6-11.2 without ``bone_meshes`` and 8.1-9.0 with them (stand-in
and exutorso.geometry.anatomy torsos, 5k-100k tets); 9.6 keeps both within about 15 %. An ideal BCC fill
alone gives 12 / h^3."""

# face j of a positively oriented tet (v0, v1, v2, v3) is opposite vertex j, outward winding
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def _tet_geometry(nodes: np.ndarray, tets: np.ndarray):
    """Signed volume (m,), radius ratio (m,), circumcentre (m,3) of each tet."""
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


def mesh_quality(nodes: np.ndarray, tets: np.ndarray, skin_volume: float | None = None) -> dict[str, Any]:
    """Element quality of a tet mesh.

    nodes : (n, 3) [m]; tets : (m, 4) int
    Returns n_tets, n_nodes, min/max/total volume [m^3], n_inverted (signed volume <= 0),
    n_degenerate (radius ratio < DEGENERATE_RADIUS_RATIO), min/median radius ratio
    (3 r_in / R_circ, 1 = regular, negative for inverted tets), min/max dihedral angle [deg],
    min/mean/max edge length [m] and, if ``skin_volume`` [m^3] is given, volume_ratio =
    total tet volume / skin volume.
    """
    nodes = np.asarray(nodes, dtype=float)
    tets = np.asarray(tets, dtype=np.int64)
    vol, rho, _ = _tet_geometry(nodes, tets)
    dih = _dihedral_angles(nodes, tets)
    e = nodes[tets[:, [0, 0, 0, 1, 1, 2]]] - nodes[tets[:, [1, 2, 3, 2, 3, 3]]]
    el = np.linalg.norm(e, axis=2)
    q = dict(
        n_tets=int(len(tets)),
        n_nodes=int(len(nodes)),
        min_volume=float(vol.min()),
        max_volume=float(vol.max()),
        total_volume=float(vol.sum()),
        n_inverted=int(np.sum(vol <= 0)),
        n_degenerate=int(np.sum(rho < DEGENERATE_RADIUS_RATIO)),
        degenerate_threshold=DEGENERATE_RADIUS_RATIO,
        min_radius_ratio=float(rho.min()),
        median_radius_ratio=float(np.median(rho)),
        min_dihedral_deg=float(dih.min()),
        max_dihedral_deg=float(dih.max()),
        min_edge=float(el.min()),
        mean_edge=float(el.mean()),
        max_edge=float(el.max()),
    )
    if skin_volume is not None:
        q["skin_volume"] = float(skin_volume)
        q["volume_ratio"] = float(vol.sum() / skin_volume)
    return q


# ----------------------------------------------------------------------------------------------
# tet mesh
# ----------------------------------------------------------------------------------------------


@dataclass
class TetMesh:
    """Soft-tissue tetrahedral mesh at rest.

    nodes       : (n, 3) float - rest positions [m]
    tets        : (m, 4) int - positively oriented (det[x1-x0, x2-x0, x3-x0] > 0)
    bone        : (n,) int - index into subject.bones of the bone a node is attached to, -1 free
    skin_faces  : (f, 3) int - boundary triangles on the skin, outward winding, indices into nodes
    quality     : dict - :func:`mesh_quality` plus meshing statistics and timings
    sample_node : (k,) int - node of each input bone sample, -1 if the sample was dropped
    """

    nodes: np.ndarray
    tets: np.ndarray
    bone: np.ndarray
    skin_faces: np.ndarray
    quality: dict
    sample_node: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_tets(self) -> int:
        return len(self.tets)


def edge_for_tets(volume: float, n_tets: int) -> float:
    """Target edge length [m] that gives about ``n_tets`` tets for a torso of ``volume`` [m^3]
    (bone samples at spacing = target edge); within ~30 % for 2k..200k tets."""
    if not (np.isfinite(volume) and volume > 0) or n_tets < 1:
        raise ValueError(f"edge_for_tets: need volume > 0 [m^3] and n_tets >= 1, got {volume!r}, {n_tets!r}")
    return float((TETS_PER_EDGE_CUBE * volume / n_tets) ** (1.0 / 3.0))


def skin_nodes_and_normals(mesh: TetMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skin nodes with outward unit normals and lumped areas.

    Returns node_ids (s,) int, normals (s, 3) [-] (area-weighted average of the adjacent skin
    face normals, normalised), areas (s,) [m^2] that sum to the total skin-face area. For
    3-node skin faces each corner gets 1/3 of the face area. A 6-node face of a quadratic
    mesh (:func:`quadratic_mesh`) is lumped as its four linear sub-triangles (corner,
    mid, mid and the middle one): 1/12 of the face area to each corner and 1/4 to each
    mid-edge node. (The integrals of the quadratic shape functions, 0 at the corners and
    1/3 at the mid-edge nodes, leave the corner nodes unloaded; under the brace pads that
    dimpled the skin: smallest principal stretch 0.08 against 0.49 with tet4 and 186
    Newton iterations at 5k tets.)
    """
    f = np.asarray(mesh.skin_faces, dtype=np.int64)
    x = np.asarray(mesh.nodes, dtype=float)
    if f.ndim != 2 or f.shape[1] not in (3, 6):
        raise ValueError(f"skin_nodes_and_normals: skin_faces must be (f, 3) or (f, 6), got {f.shape}")
    n2 = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])  # 2 * area * unit normal
    ids = np.unique(f)
    nn = np.zeros((len(x), 3))
    for k in range(f.shape[1]):
        np.add.at(nn, f[:, k], n2)
    a = lumped_skin_areas(x, f)
    nn = nn[ids]
    nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-300)
    return ids, nn, a[ids]


def lumped_skin_areas(nodes: np.ndarray, skin_faces: np.ndarray) -> np.ndarray:
    """``(n_nodes,)`` each node's lumped share of the skin faces' area [m^2] (zero off the
    skin): a third of each 3-node face; of a 6-node face (corners, then the mid-edge nodes
    of the edges 0-1, 1-2, 2-0), 1/12 to each corner and 1/4 to each mid-edge node, the
    lumping of its four linear sub-triangles (see :func:`skin_nodes_and_normals`)."""
    x = np.asarray(nodes, dtype=float)
    f = np.asarray(skin_faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] not in (3, 6):
        raise ValueError(f"lumped_skin_areas: skin_faces must be (f, 3) or (f, 6), got {f.shape}")
    area = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    if f.shape[1] == 3:
        return np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(x))
    w = np.array([1, 1, 1, 3, 3, 3]) / 12.0
    return np.bincount(f.ravel(), weights=(area[:, None] * w).ravel(), minlength=len(x))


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


def quadratic_mesh(mesh: TetMesh) -> TetMesh:
    """The 10-node (straight-sided) version of a linear tet mesh.

    One new node at the midpoint of every mesh edge (numbered after the corner nodes);
    ``tets`` becomes ``(m, 10)`` (corners, then the edges
    :data:`TET10_EDGES`), ``skin_faces`` ``(f, 6)`` (corners, then the
    mid-edge nodes of the edges 0-1, 1-2, 2-0). A mid-edge node between two nodes of the
    same bone is attached to that bone (the edge moves rigidly with it); every other new
    node is free. ``quality`` is the corner mesh's, with ``element = "tet10"`` and
    ``n_nodes_tet10``.
    """
    n = mesh.n_nodes
    tets10, edges = tet10_connectivity(mesh.tets, n)
    keys = edges[:, 0] * n + edges[:, 1]                           # sorted (np.unique order)
    f = np.asarray(mesh.skin_faces, dtype=np.int64)
    fe = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]], axis=2)
    fkey = fe[..., 0] * n + fe[..., 1]
    pos = np.searchsorted(keys, fkey)
    if np.any(pos >= len(keys)) or np.any(keys[np.minimum(pos, len(keys) - 1)] != fkey):
        raise ValueError("quadratic_mesh: a skin face edge is not an edge of the tets (inconsistent TetMesh)")
    b = mesh.bone
    same = (b[edges[:, 0]] == b[edges[:, 1]]) & (b[edges[:, 0]] >= 0)
    nodes = np.concatenate([mesh.nodes, 0.5 * (mesh.nodes[edges[:, 0]] + mesh.nodes[edges[:, 1]])])
    bone = np.concatenate([b, np.where(same, b[edges[:, 0]], -1)]).astype(np.int64)
    quality = dict(mesh.quality, element="tet10", n_nodes_tet10=int(len(nodes)))
    return TetMesh(nodes=nodes, tets=tets10, bone=bone, skin_faces=np.concatenate([f, n + pos], axis=1),
                   quality=quality, sample_node=mesh.sample_node)
