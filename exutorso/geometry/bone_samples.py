"""Bone surface samples: the nodes of the tissue mesh that move with the bones.

Bone samples (:func:`sample_bones`)
    Dense random surface sample of each bone (seeded), thinned to a Poisson-disk set of
    radius ``0.78*spacing`` (greedy maximal independent set in random priority order,
    which gives a mean neighbour distance of about ``spacing``); small bones get at least
    ``min_per_bone`` samples by farthest-point sampling. Samples closer than
    ``min_sep*spacing`` to a sample of another bone are dropped (the sample of the bone
    with more samples goes), so no tiny tissue element joins nearly touching bones.

Cavity bond (:func:`bond_cavity_nodes`)
    After meshing, every node of a bone cavity's faces moves with the nearest bone, moved
    onto its surface as far as the element quality allows: the tissue is bonded to the
    bone over the cavity surface, which has a limit under refinement, not only at the
    samples, which has none (see the function).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from .surface import _dense_surface_sample, _farthest_points, _poisson_select

log = logging.getLogger(__name__)

_POISSON_FACTOR = 0.78  # Poisson-disk radius / target spacing (maximal 2-D packing -> mean edge ~ h)


def sample_bones(
    subject,
    spacing: float,
    *,
    seed: int = 0,
    min_per_bone: int = 6,
    min_sep: float = 0.3,
    report: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples of every bone at about ``spacing`` [m].

    Returns ``points (k, 3) [m]`` and ``bone_index (k,) int`` (index into ``subject.bones``).
    Every bone keeps at least ``min(min_per_bone, ...)`` samples; samples closer than
    ``min_sep * spacing`` to a sample of another bone are dropped. If ``report`` is a dict it
    receives ``n_dropped`` (cross-bone conflicts) and ``per_bone`` (name -> count).
    """
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"sample_bones: spacing must be a positive length in metres, got {spacing!r}")
    rng = np.random.default_rng(seed)
    P, I, D = [], [], []
    for bi, b in enumerate(subject.bones):
        mesh = b.mesh
        if len(mesh.faces) == 0 or mesh.area <= 0:
            raise ValueError(f"sample_bones: bone {b.name!r} has an empty mesh")
        h_dense = spacing / 5
        dense = _dense_surface_sample(mesh, h_dense, seed=int(rng.integers(2**31)))
        dense = np.vstack([dense, np.asarray(mesh.vertices, dtype=float)])
        keep = _poisson_select(dense, _POISSON_FACTOR * spacing, rng.random(len(dense)))
        if len(keep) < min_per_bone:
            keep = _farthest_points(dense, min_per_bone)
        P.append(dense[keep])
        I.append(np.full(len(keep), bi, dtype=np.int64))
        D.append(dense)
    pts, idx = np.vstack(P), np.concatenate(I)
    # cross-bone conflicts: keep the sample of the bone with fewer samples
    count = np.bincount(idx, minlength=len(subject.bones))
    pairs = cKDTree(pts).query_pairs(min_sep * spacing, output_type="ndarray")
    pairs = pairs[idx[pairs[:, 0]] != idx[pairs[:, 1]]]
    drop = np.zeros(len(pts), dtype=bool)
    if len(pairs):
        # deterministic greedy: process conflicts, dropping the sample of the larger bone
        key = count[idx]
        for a, b in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]:
            if drop[a] or drop[b]:
                continue
            loser = a if (key[a], a) > (key[b], b) else b
            drop[loser] = True
    pts, idx = pts[~drop], idx[~drop]
    # top up bones that fell below min_per_bone: farthest-point additions from their dense sample,
    # away from the other bones' samples
    cnt = np.bincount(idx, minlength=len(subject.bones))
    for k in np.flatnonzero(cnt < min_per_bone):
        others = pts[idx != k]
        cand = D[k]
        if len(others):
            cand = cand[cKDTree(others).query(cand)[0] >= min_sep * spacing]
        if len(cand) == 0:
            continue
        own = pts[idx == k]
        d = cKDTree(own).query(cand)[0] if len(own) else np.full(len(cand), np.inf)
        add = []
        for _ in range(min_per_bone - cnt[k]):
            j = int(np.argmax(d))
            if d[j] <= 0:
                break
            add.append(j)
            d = np.minimum(d, np.linalg.norm(cand - cand[j], axis=1))
        if add:
            pts = np.vstack([pts, cand[add]])
            idx = np.concatenate([idx, np.full(len(add), k, dtype=np.int64)])
    order = np.argsort(idx, kind="stable")
    pts, idx = pts[order], idx[order]
    per_bone = {b.name: int(n) for b, n in zip(subject.bones, np.bincount(idx, minlength=len(subject.bones)))}
    empty = [n for n, c in per_bone.items() if c == 0]
    if empty:
        raise ValueError(f"sample_bones: bones {empty} lost all samples to nearby bones; use a smaller spacing")
    if drop.any():
        log.info("sample_bones: dropped %d samples closer than %.4f m to another bone", drop.sum(), min_sep * spacing)
    if report is not None:
        report.update(n_dropped=int(drop.sum()), per_bone=per_bone)
    return pts, idx


#: Values of ``tissue.bone_bond`` (:func:`bond_cavity_nodes`).
BONE_BONDS = ("cavity",)


def bond_cavity_nodes(mesh, bone_meshes, *, snap: bool = True):
    """The tissue bonded to the bones over the whole cavity surface, not only at the samples.

    Why. The mesher makes the bone samples nodes and leaves out the tets inside the bones,
    so each bone sits in a cavity of the tissue mesh. The cavity's faces join bone samples
    and fill nodes: fill points keep half an edge off the bone surface, and where the
    Delaunay tets between them and the samples have their centroids inside the bone, a
    fill node becomes a corner of the cavity. Left free, it lets the tissue slide over
    the bone between the samples: at the default mesh 27 % of the cavity's nodes were
    free and only 28 % of its area moved with a bone. That bond has no limit under
    refinement: at a fixed sample spacing the bonded share falls as the fill refines
    (59 %, 36 %, 14 % of the area at 5k, 15k, 30k tets with samples at 23.6 mm), and in
    3-D a set of bonded points carries no force in the continuum limit, so the tissue
    comes loose from the spine and the maximum vertebra displacement of the contact case
    fell with every refinement (2.67, 2.58, 2.30 mm on curved quadratic tets). Bonding
    every node of a cavity face makes the bond the cavity surface itself, which converges
    to the bone surface, as in a mesh made with the bones as boundaries.

    What. Every node on a boundary face that is not a skin face (a cavity face) and is not
    a skin node or already on a bone moves with the bone whose surface is nearest. With
    ``snap``, it is first moved onto that closest surface point, as far as the element
    quality allows (all the way, else 1/2, 1/4, ... or not at all: no incident tet may end
    below the mesh's worst radius ratio), as :mod:`.refine` does for
    its cavity mid-edge nodes. Returns a new :class:`~exutorso.geometry.tetmesh.TetMesh`
    (same nodes, tets and numbering) whose quality gains ``bond_nodes``,
    ``bond_max_distance_m`` (largest node-to-bone distance before the move),
    ``bond_unsnapped`` and ``bond_cavity_area_bonded`` (share of the cavity area whose
    three corners lie on one bone, after bonding).
    """
    from .tet_geometry import _signed_volumes, _tet_geometry
    from .tetmesh import TetMesh, mesh_quality

    x = np.asarray(mesh.nodes, dtype=float).copy()
    tets = np.asarray(mesh.tets, dtype=np.int64)
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"bond_cavity_nodes: needs a linear (4-node) tet mesh, got tets of shape {tets.shape}; "
                         "bond first, then refine or make the mesh quadratic")
    bone = np.asarray(mesh.bone, dtype=np.int64).copy()
    if len(bone_meshes) <= int(bone.max(initial=-1)):
        raise ValueError(f"bond_cavity_nodes: {len(bone_meshes)} bone meshes for bone indices up to {bone.max()}")
    n = len(x)
    skin_faces = np.asarray(mesh.skin_faces, dtype=np.int64)
    cav = _cavity_faces(tets, skin_faces, n)
    skin_node = np.zeros(n, dtype=bool)
    skin_node[skin_faces[:, :3].ravel()] = True
    cand = np.unique(cav.ravel())
    cand = cand[(bone[cand] < 0) & ~skin_node[cand]]
    q = dict(mesh.quality)
    q.update(bond_nodes=int(len(cand)), bond_max_distance_m=0.0, bond_unsnapped=0)
    if len(cand):
        target, dist, owner = _closest_on_bones(x[cand], bone_meshes)
        bone[cand] = owner
        q["bond_max_distance_m"] = float(np.max(dist))
    # a tet whose four nodes now move with one bone is part of it: it is left out (no
    # strain, and its shape does not matter, so it does not hold a node back from the bone)
    b4 = bone[tets]
    rigid = (b4[:, 0] >= 0) & (b4 == b4[:, :1]).all(axis=1)
    if len(cand) and snap:
        loc = np.flatnonzero(np.isin(tets, cand).any(axis=1) & ~rigid)   # the tets a move can spoil
        T = tets[loc]
        # no tet may end below the mesh's worst: allowing half a tet's own radius ratio
        # as well took the 100k-400k meshes from the mesher's 0.100 to 0.068-0.074
        floor = _tet_geometry(x, tets[~rigid])[1].min(initial=1.0)
        start = x[cand].copy()
        frac = np.ones(len(cand))
        rnd = 0
        while True:  # halve the moves of a bad tet's nodes, then (round 8 on, or below 1/5) withdraw them;
            # this ends: a tet with all its nodes back where they were is good, so a bad one
            # always has a move left to withdraw
            x[cand] = start + frac[:, None] * (target - start)
            bad = (_tet_geometry(x, T)[1] < floor) | (_signed_volumes(x, T) <= 0)
            if not bad.any():
                break
            hit = np.isin(cand, np.unique(T[bad]))
            frac[hit] = np.where((frac[hit] > 0.2) & (rnd < 8), 0.5 * frac[hit], 0.0)
            rnd += 1
        q["bond_unsnapped"] = int(np.sum(frac < 1.0))
    # leave out the rigid tets and the nodes only they used; renumber
    tets = tets[~rigid]
    used = np.zeros(n, dtype=bool)
    used[tets.ravel()] = True
    new_id = np.full(n, -1, dtype=np.int64)
    new_id[used] = np.arange(used.sum())
    x, bone, skin_node = x[used], bone[used], skin_node[used]
    tets, skin_faces = new_id[tets], new_id[skin_faces]
    sample_node = np.asarray(mesh.sample_node, dtype=np.int64)
    sample_node = np.where(sample_node >= 0, new_id[np.maximum(sample_node, 0)], -1)
    cav = _cavity_faces(tets, skin_faces, len(x))
    b3 = bone[cav]
    one = (b3[:, 0] >= 0) & (b3 == b3[:, :1]).all(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(x[cav[:, 1]] - x[cav[:, 0]], x[cav[:, 2]] - x[cav[:, 0]]), axis=1)
    q.update(bond_rigid_tets=int(rigid.sum()), bond_cavity_area_bonded=float(area[one].sum() / area.sum())
             if len(cav) else 1.0, n_bone_nodes=int(np.sum(bone >= 0)),
             n_free_nodes=int(np.sum((bone < 0) & ~skin_node)))
    q.update(mesh_quality(x, tets, q.get("skin_volume")))
    return TetMesh(nodes=x, tets=tets, bone=bone, skin_faces=skin_faces, quality=q, sample_node=sample_node)


def _closest_on_bones(points: np.ndarray, bone_meshes, k: int = 16):
    """Closest points of the bone surfaces to ``points`` (n, 3): ``(target (n, 3), distance
    (n,), bone (n,))``, over the ``k`` triangles of all bones whose centroids are nearest to
    each point (the triangles are small against the distances that matter here: a cavity
    node lies within about an edge of a bone)."""
    from trimesh.triangles import closest_point as closest_on_triangles

    tri = np.concatenate([np.asarray(m.vertices, dtype=float)[np.asarray(m.faces)] for m in bone_meshes])
    owner = np.repeat(np.arange(len(bone_meshes)), [len(m.faces) for m in bone_meshes])
    k = min(k, len(tri))
    _, near = cKDTree(tri.mean(axis=1)).query(points, k=k)
    near = near.reshape(len(points), k)
    q = closest_on_triangles(tri[near.ravel()], np.repeat(points, k, axis=0)).reshape(len(points), k, 3)
    d = np.linalg.norm(q - points[:, None, :], axis=2)
    j = d.argmin(axis=1)
    rows = np.arange(len(points))
    return q[rows, j], d[rows, j], owner[near[rows, j]]


def _cavity_faces(tets: np.ndarray, skin_faces: np.ndarray, n: int) -> np.ndarray:
    """``(f, 3)`` the boundary faces of the tets that are not skin faces (sorted corners)."""
    faces = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    key = (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]
    k, cnt = np.unique(key, return_counts=True)
    bnd = k[cnt == 1]
    sf = np.sort(np.asarray(skin_faces, dtype=np.int64)[:, :3], axis=1)
    sk = (sf[:, 0] * n + sf[:, 1]) * n + sf[:, 2]
    bnd = bnd[~np.isin(bnd, sk)]
    return np.stack([bnd // (n * n), (bnd // n) % n, bnd % n], axis=1)
