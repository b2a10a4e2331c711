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

from .tet_geometry import (  # noqa: F401  (the element geometry, importable from here as before)
    _TET_FACES, TET10_EDGES, _dihedral_angles, _orient_tets, _tet_geometry, surface_targets, tet10_connectivity,
)

RADIUS_RATIO_FLOOR = 0.1
"""Default lower bound of the radius ratio 3 r_in / R_circ of every final tet."""
DEGENERATE_RADIUS_RATIO = 1e-3
"""A tet with radius ratio below this is counted as degenerate by :func:`mesh_quality`."""
TETS_PER_EDGE_CUBE = 9.6
"""Calibration of :func:`edge_for_tets`: n_tets ~ TETS_PER_EDGE_CUBE * skin volume / h^3, with bone
samples at spacing h. Measured 10.6-11.2 without ``bone_meshes`` and 8.1-9.0 with them (stand-in
and exutorso.geometry.anatomy torsos, 5k-100k tets); 9.6 keeps both within about 15 %. An ideal BCC fill
alone gives 12 / h^3."""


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
    triangle normals, normalised), areas (s,) [m^2] that sum to the total skin area. For
    3-node skin faces each corner gets 1/3 of the face area. A 6-node face of a quadratic
    mesh (:func:`quadratic_mesh`) is lumped as its four linear sub-triangles (corner,
    mid, mid and the middle one), each a third to its nodes: for a straight-sided face
    1/12 of the face area to each corner and 1/4 to each mid-edge node; a curved face's
    sub-triangles have their own areas and normals. (The integrals of the quadratic shape
    functions, 0 at the corners and 1/3 at the mid-edge nodes, leave the corner nodes
    unloaded; under the brace pads that dimpled the skin: smallest principal stretch 0.08
    against 0.49 with tet4 and 186 Newton iterations at 5k tets.)
    """
    x = np.asarray(mesh.nodes, dtype=float)
    tri = linear_skin_faces(mesh.skin_faces, "skin_nodes_and_normals")
    n2 = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])  # 2 * area * unit normal
    ids = np.unique(tri)
    nn = np.zeros((len(x), 3))
    for k in range(3):
        np.add.at(nn, tri[:, k], n2)
    a = lumped_skin_areas(x, mesh.skin_faces)
    nn = nn[ids]
    nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-300)
    return ids, nn, a[ids]


#: The four linear sub-triangles of a 6-node skin face (corners 0-2, then the mid-edge
#: nodes of the edges 0-1, 1-2, 2-0), each wound as the face.
SKIN6_SUBTRIANGLES = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])


def linear_skin_faces(skin_faces: np.ndarray, who: str = "skin faces") -> np.ndarray:
    """Skin faces as 3-node triangles: ``(f, 3)`` as they are, 6-node faces as their four
    sub-triangles :data:`SKIN6_SUBTRIANGLES` ``(4f, 3)``, the split by which the solver
    lumps their area."""
    f = np.asarray(skin_faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] not in (3, 6):
        raise ValueError(f"{who}: skin_faces must be (f, 3) or (f, 6), got {f.shape}")
    return f if f.shape[1] == 3 else f[:, SKIN6_SUBTRIANGLES].reshape(-1, 3)


def lumped_skin_areas(nodes: np.ndarray, skin_faces: np.ndarray) -> np.ndarray:
    """``(n_nodes,)`` each node's lumped share of the skin faces' area [m^2] (zero off the
    skin): a third of each 3-node face; a 6-node face (corners, then the mid-edge nodes
    of the edges 0-1, 1-2, 2-0) is lumped as its four linear sub-triangles
    (:data:`SKIN6_SUBTRIANGLES`), a third of each to its nodes (straight-sided: 1/12 of
    the face to each corner, 1/4 to each mid-edge node; see :func:`skin_nodes_and_normals`)."""
    x = np.asarray(nodes, dtype=float)
    tri = linear_skin_faces(skin_faces, "lumped_skin_areas")
    area = 0.5 * np.linalg.norm(np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]]), axis=1)
    return np.bincount(tri.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(x))


#: Barycentric coordinates ``(4, 4)`` and weights ``(4,)`` (fractions of the element volume)
#: of the 4-point Gauss rule for tetrahedra, exact for polynomials of degree 2.
_QA, _QB = 0.5854101966249685, 0.1381966011250105
TET10_QUAD_POINTS = np.full((4, 4), _QB) + np.eye(4) * (_QA - _QB)
TET10_QUAD_WEIGHTS = np.full(4, 0.25)


def tet10_shape(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic shape functions at barycentric points ``L : (q, 4)``.

    ``N_a = L_a (2 L_a - 1)`` for the corners ``a = 0..3`` and ``N = 4 L_a L_b`` for the
    mid-edge node of edge ``(a, b)`` (:data:`TET10_EDGES`). Returns ``N : (q, 10)`` and
    ``dN/dL : (q, 10, 4)`` (derivatives in the four barycentric coordinates).
    """
    L = np.asarray(L, dtype=float)
    q = L.shape[0]
    N = np.empty((q, 10))
    dN = np.zeros((q, 10, 4))
    for a in range(4):
        N[:, a] = L[:, a] * (2.0 * L[:, a] - 1.0)
        dN[:, a, a] = 4.0 * L[:, a] - 1.0
    for e, (a, b) in enumerate(TET10_EDGES):
        N[:, 4 + e] = 4.0 * L[:, a] * L[:, b]
        dN[:, 4 + e, a] = 4.0 * L[:, b]
        dN[:, 4 + e, b] = 4.0 * L[:, a]
    return N, dN


#: Where :func:`quadratic_mesh` checks a curved element's Jacobian: its 10 nodes, its
#: centroid and the Gauss points (barycentric, ``(15, 4)``).
TET10_CHECK_POINTS = np.concatenate([np.eye(4), 0.5 * (np.eye(4)[TET10_EDGES[:, 0]] + np.eye(4)[TET10_EDGES[:, 1]]),
                                     np.full((1, 4), 0.25), TET10_QUAD_POINTS])


def tet10_jacobians(X: np.ndarray, tets10: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest Jacobians of 10-node tets at barycentric points ``L : (q, 4)``.

    With the natural coordinates ``xi_k = L_k`` (``k = 1..3``, ``L_0 = 1 - sum xi``),
    ``J_iK = sum_a X_ai dN_a/dxi_K``. Returns ``J : (m, q, 3, 3)`` and ``dN/dxi : (q, 10, 3)``.
    For a straight-sided element ``det J = 6 V`` at every point; ``det J > 0`` everywhere is
    what a valid curved element needs.
    """
    _, dNdL = tet10_shape(L)
    dNdxi = dNdL[:, :, 1:] - dNdL[:, :, :1]                                   # (q, 10, 3)
    Xe = np.asarray(X, dtype=float)[np.asarray(tets10)]                      # (m, 10, 3)
    J = np.einsum("mai,qaK->mqiK", Xe, dNdxi)
    return J, dNdxi


def tet10_scaled_jacobians(X: np.ndarray, tets10: np.ndarray) -> np.ndarray:
    """``(m, 15)`` scaled Jacobians of 10-node tets at :data:`TET10_CHECK_POINTS`: ``det J``
    over the corner tet's signed ``6 V`` (1 everywhere for a straight-sided element, of
    either orientation; a valid curved element is positive everywhere)."""
    X = np.asarray(X, dtype=float)
    p = X[np.asarray(tets10)[:, :4]]
    v6 = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
    return np.linalg.det(tet10_jacobians(X, tets10, TET10_CHECK_POINTS)[0]) / v6[:, None]


#: Smallest scaled Jacobian (``det J / (6 V)`` of the corner tet) that :func:`quadratic_mesh`
#: lets a curved element have at any of :data:`TET10_CHECK_POINTS`.
CURVED_JACOBIAN_FLOOR = 0.5


def quadratic_mesh(mesh: TetMesh, *, skin=None, bone_meshes=None,
                   jacobian_floor: float = CURVED_JACOBIAN_FLOOR) -> TetMesh:
    """The 10-node version of a linear tet mesh: straight-sided, or curved onto the true
    surfaces.

    One new node per mesh edge (numbered after the corner nodes); ``tets`` becomes
    ``(m, 10)`` (corners, then the edges :data:`TET10_EDGES`), ``skin_faces`` ``(f, 6)``
    (corners, then the mid-edge nodes of the edges 0-1, 1-2, 2-0). A mid-edge node between
    two nodes of the same bone is attached to that bone (the edge moves rigidly with it);
    every other new node is free.

    Without ``skin`` and ``bone_meshes`` every new node is at its edge midpoint. With them
    (``trimesh`` surfaces, as for :func:`exutorso.geometry.refine.refine_uniform`), the
    mid-edge node of a skin edge moves to the closest point of the skin, and that of a bone
    cavity edge to the bone's surface: isoparametric elements whose boundary is a
    quadratic interpolation of the true surface (O(h^3) geometric error instead of the
    chords' O(h^2)), and whose skin nodes all lie on the skin, so no mid-edge skin node
    starts outside the skin where it is concave. Where moving a node all the way would
    bring an element's scaled Jacobian ``det J / (6 V)`` below ``jacobian_floor`` at one
    of :data:`TET10_CHECK_POINTS`, it is moved part of the way (1/2, 1/4, ...) or not at
    all. ``quality`` is the corner mesh's, with ``element = "tet10"``,
    ``n_nodes_tet10``, ``curved`` (bool), ``curved_moved`` (mid-edge nodes moved),
    ``curved_unsnapped`` (of those, moved only part of the way or not at all),
    ``curved_max_move_m`` and ``curved_min_scaled_jacobian``.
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
    if not 0.0 < jacobian_floor < 1.0:
        raise ValueError(f"quadratic_mesh: jacobian_floor must be in (0, 1), got {jacobian_floor!r}")
    b = mesh.bone
    same = (b[edges[:, 0]] == b[edges[:, 1]]) & (b[edges[:, 0]] >= 0)
    mid = 0.5 * (mesh.nodes[edges[:, 0]] + mesh.nodes[edges[:, 1]])
    nodes = np.concatenate([mesh.nodes, mid])
    curved = skin is not None or bone_meshes is not None
    info: dict[str, Any] = {"curved": bool(curved), "curved_moved": 0, "curved_unsnapped": 0,
                            "curved_max_move_m": 0.0, "curved_min_scaled_jacobian": 1.0}
    if curved:
        target = surface_targets(mesh, edges, skin=skin, bone_meshes=bone_meshes)
        moved = np.flatnonzero(np.any(target != mid, axis=1))
        if len(moved):
            d_full = target[moved] - mid[moved]
            # the elements of the nodes that move
            is_moved = np.zeros(len(nodes), dtype=bool)
            is_moved[n + moved] = True
            el = np.flatnonzero(is_moved[tets10].any(axis=1))
            t_el = tets10[el]
            frac = np.ones(len(moved))
            owner = np.full(len(nodes), -1)
            owner[n + moved] = np.arange(len(moved))
            for it in range(10):  # 1, 1/2, 1/4, 1/8, 1/16, then 0: a straight element has det J = 6 V
                xs = nodes.copy()
                d = frac[:, None] * d_full
                xs[n + moved] += d
                sj = tet10_scaled_jacobians(xs, t_el)
                bad = sj.min(axis=1) < jacobian_floor
                if not bad.any():
                    break
                if it == 9:
                    raise ValueError(f"quadratic_mesh: {int(bad.sum())} element(s) keep a scaled Jacobian below "
                                     f"{jacobian_floor} (min {sj.min():.3g}) with their mid-edge nodes at the "
                                     "midpoints (the corner mesh is degenerate)")
                own = owner[t_el[bad]]
                hit = np.unique(own[own >= 0])
                frac[hit] = np.where(frac[hit] > 0.1, 0.5 * frac[hit], 0.0)
            nodes = xs
            info.update(curved_moved=int(len(moved)), curved_unsnapped=int(np.sum(frac < 1.0)),
                        curved_max_move_m=float(np.max(frac * np.linalg.norm(d_full, axis=1))),
                        curved_min_scaled_jacobian=float(sj.min()))
    bone = np.concatenate([b, np.where(same, b[edges[:, 0]], -1)]).astype(np.int64)
    quality = dict(mesh.quality, element="tet10", n_nodes_tet10=int(len(nodes)), **info)
    return TetMesh(nodes=nodes, tets=tets10, bone=bone, skin_faces=np.concatenate([f, n + pos], axis=1),
                   quality=quality, sample_node=mesh.sample_node)
