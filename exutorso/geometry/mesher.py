"""The tet mesher: a Delaunay mesh of the volume inside the skin with the bone samples as
nodes and (optionally) the bones as cavities.

Tetrahedra (:func:`tetrahedralize`)
    1. Nodes: skin samples (Poisson disk of radius ``0.78*h`` on the skin, plus samples
       on sharp feature edges; then ``skin_relax`` Lloyd iterations on a dense surface
       cloud, which even out the Poisson set's gaps and clusters, see :data:`SKIN_RELAX`;
       spacing ``skin_spacing`` instead of ``h`` on request), interior fill on a body-centred-cubic lattice of constant
       ``h = target_edge`` (bulk edges 0.87 h and h, radius ratio 0.87), bone samples. Fill
       points closer than ``0.55 h`` to the skin or ``0.5 h`` to a bone sample (or inside /
       near a bone mesh when ``bone_meshes`` is given) are dropped.
    2. ``scipy.spatial.Delaunay``; a tet is *tissue* if its centroid is inside the skin
       (exact ray-parity test on the skin triangles), its four nodes do not all lie on one
       bone (such a tet moves rigidly) and its centroid is not inside a bone mesh.
    3. ``n_smooth`` rounds of optimal-Delaunay-triangulation (ODT) smoothing of the free
       (fill) nodes, x_i <- sum_T |T| c_T / sum_T |T| over the incident tissue tets (c_T
       circumcentre; step capped at 0.3 h), each followed by a new Delaunay.
    4. Repair until clean: a fill or bone node on the outer boundary is removed (the
       outer boundary must consist of skin nodes only); tets below the radius-ratio floor
       that touch the outer boundary and have only skin nodes are peeled off; tets below
       the floor that touch a bone cavity with only bone nodes are peeled into it; any
       other bad tet loses its free nodes (or, if it has none, one bone node) and the
       point set is triangulated again. From repair round ``_JIGGLE_FROM_ROUND`` on, a bad
       tet's free nodes are moved instead (a seeded random step of ``_JIGGLE * h``, kept
       inside the skin and 0.3 h off it; at most ``_MAX_JIGGLES`` times per node, then
       deleted): on the largest meshes deleting the four free nodes of an interior sliver
       leaves a hole whose new tets hold another sliver, and the repair cycled (400k tets:
       3-12 slivers a round for 30 rounds); moving them does not thin the mesh.
       Bad tets are handled in the order of their sorted node numbers. After the first
       round the triangulation is updated locally around the deleted and moved nodes
       (:mod:`~exutorso.geometry.local_delaunay`), not made afresh, and a repair that used
       local updates ends with a full triangulation, on which it goes on if that is not
       clean (a near-cospherical point set can be triangulated in more than one way), so
       the mesh is always the full point set's Delaunay triangulation.
    5. Unused nodes are removed and indices compacted; tets are oriented (det > 0).

Everything is deterministic: random numbers come from ``np.random.default_rng(seed)`` and
Qhull is deterministic for a given point array.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh
from scipy.spatial import Delaunay, cKDTree

from .local_delaunay import retriangulate
from .surface import _check_closed, _dense_surface_sample, _InsideTest, _poisson_select, _UnionInsideTest
from .tet_geometry import _TET_FACES, _orient_tets
from .tetmesh import RADIUS_RATIO_FLOOR, TetMesh, mesh_quality

log = logging.getLogger(__name__)

_POISSON_FACTOR = 0.78  # Poisson-disk radius / target spacing (as for the bone samples)
_FILL_SKIN_GAP = 0.55  # fill points closer than this * h to the skin are dropped
_FILL_BONE_GAP = 0.5  # fill points closer than this * h to a bone sample are dropped
_KIND_SKIN, _KIND_FREE, _KIND_BONE = 0, 1, 2


class MeshingError(RuntimeError):
    """The mesher cannot make a mesh of the requested size and spacings (its repair runs
    away or does not converge): a property of the tissue options, which the message names,
    not a bug. A ``RuntimeError``, so code that catches those goes on catching it."""
SKIN_SPACING_RANGE = (0.25, 2.0)
"""``skin_spacing`` from ``0.25 h`` (at 1 mm for 2000 tets, about 600k skin nodes) to ``2 h``."""
SKIN_RELAX = 0
"""Default Lloyd iterations of the skin nodes (0: the raw Poisson-disk skin). The raw set
leaves gaps and clusters of nodes; under the brace pads they decide how the contact force
divides between the pads. Five realisations of the shipped contact case (mesher seeds 0-4,
19k tets, measured with the former bond at the bone samples, ``tissue.bone_bond = "samples"``):
the maximum vertebra displacement's sd 3.2 % raw, 1.1 % after 8 iterations; the
peak pressure's 40 % and 13 %; the loaded Cobb angle's 0.056 and 0.020 deg. Not the default:
with it the mesh of the nested convergence sequence's base (4000 tets, bone samples at
23.6 mm) does not build (the repair runs away)."""
_JIGGLE_FROM_ROUND = 6  # repair rounds that delete before free nodes of bad tets are moved instead
_JIGGLE = 0.2  # step of a moved free node / h
_MAX_JIGGLES = 4  # moves of one node before it is deleted


def _skin_samples(skin: trimesh.Trimesh, h: float, rng, relax: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poisson-disk skin nodes (sharp-edge samples first), Lloyd-relaxed ``relax`` times on
    the surface, and a dense skin cloud for distances."""
    dense = _dense_surface_sample(skin, h / 6, seed=int(rng.integers(2**31)), cap=2_000_000)
    # sharp feature edges (dihedral > 40 deg) get samples along them, which are preferred
    ang = skin.face_adjacency_angles
    sharp = skin.face_adjacency_edges[ang > np.radians(40)]
    feat = [np.zeros((0, 3))]
    for a, b in sharp:
        pa, pb = skin.vertices[a], skin.vertices[b]
        n = max(2, int(np.ceil(np.linalg.norm(pb - pa) / (h / 6))) + 1)
        feat.append(pa + np.linspace(0, 1, n)[:, None] * (pb - pa))
    feat = np.vstack(feat)
    cand = np.vstack([feat, dense])
    prio = rng.random(len(cand))
    prio[: len(feat)] += 1.0
    keep = _poisson_select(cand, _POISSON_FACTOR * h, prio)
    nodes = cand[keep]
    if relax:
        nodes = _relax_on_surface(skin, nodes, keep < len(feat), dense, relax)
    return nodes, dense


def _relax_on_surface(skin: trimesh.Trimesh, nodes: np.ndarray, fixed: np.ndarray, cloud: np.ndarray,
                      iterations: int) -> np.ndarray:
    """Lloyd relaxation of surface nodes: each node not ``fixed`` moves to the centroid of
    the dense surface-cloud points nearest to it (its Voronoi cell on the surface),
    projected back onto the surface (its closest point). ``iterations`` rounds;
    sharp-feature nodes stay."""
    nodes = nodes.copy()
    move = ~fixed
    for _ in range(iterations):
        _, owner = cKDTree(nodes).query(cloud)
        cnt = np.bincount(owner, minlength=len(nodes)).astype(float)
        cen = np.stack([np.bincount(owner, weights=cloud[:, k], minlength=len(nodes)) for k in range(3)], axis=1)
        ok = move & (cnt > 0)
        nodes[ok] = trimesh.proximity.closest_point(skin, cen[ok] / cnt[ok, None])[0]
    return nodes


def _bcc_lattice(lo: np.ndarray, hi: np.ndarray, a: float) -> np.ndarray:
    n = np.ceil((hi - lo) / a).astype(int) + 1
    g = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), axis=-1).reshape(-1, 3) * a + lo
    return np.vstack([g, g + 0.5 * a])


def _nonmanifold_outer_edges(simp: np.ndarray, label: np.ndarray, nb_lab: np.ndarray):
    """Outer-boundary edges shared by more than two outer faces (two sheets touching).

    Returns (tissue tets that own such an outer face, outside tets that contain such an edge,
    the edges (e, 2))."""
    outer = (label == 1)[:, None] & (nb_lab == 0)
    tet_of = np.repeat(np.arange(len(simp))[:, None], 4, axis=1)[outer]
    f = simp[:, _TET_FACES][outer]  # (o, 3)
    K = int(simp.max()) + 1
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key = e[:, 0] * K + e[:, 1]
    u, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    bad_e = cnt[inv] > 2
    if not bad_e.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 2), dtype=np.int64)
    kept = np.unique(np.tile(tet_of, 3)[bad_e])
    out_t = np.flatnonzero(label == 0)
    te = np.sort(simp[out_t][:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]], axis=2)
    tkey = te[..., 0] * K + te[..., 1]
    bad_u = u[cnt > 2]
    hit = np.isin(tkey, bad_u).any(axis=1)
    return kept, out_t[hit], np.stack([bad_u // K, bad_u % K], axis=1)


def _faces_of(tets: np.ndarray) -> np.ndarray:
    return tets[:, _TET_FACES]  # (m, 4, 3)


def _check_input(skin, bone_points, bone_index, h: float, target_edge) -> tuple[float, np.ndarray, np.ndarray]:
    """Validated skin volume [m^3], bone points (k, 3) and bone indices (k,) int64."""
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"tetrahedralize: target_edge must be a positive length in metres, got {target_edge!r}")
    if not isinstance(skin, trimesh.Trimesh):
        raise ValueError(f"tetrahedralize: skin must be a trimesh.Trimesh, got {type(skin).__name__}")
    _check_closed(skin, "tetrahedralize: skin")
    skin_vol = float(skin.volume)
    if skin_vol <= 0:
        raise ValueError("tetrahedralize: skin normals point inward (negative volume); call skin.invert()")
    if skin_vol / h**3 > 3e6:
        raise ValueError(f"tetrahedralize: target_edge {h} m is too small for a {skin_vol:.4g} m^3 skin "
                         f"(~{12 * skin_vol / h**3:.3g} tets)")
    bp = np.asarray(bone_points, dtype=float)
    bi = np.asarray(bone_index)
    if bp.ndim != 2 or bp.shape[1] != 3 or not np.all(np.isfinite(bp)):
        raise ValueError(f"tetrahedralize: bone_points must be a finite (k, 3) array, got shape {bp.shape}")
    if bi.shape != (len(bp),) or (len(bi) and (not np.issubdtype(bi.dtype, np.integer) or bi.min() < 0)):
        raise ValueError(f"tetrahedralize: bone_index must be (k,) = ({len(bp)},) non-negative ints, got "
                         f"shape {bi.shape} dtype {bi.dtype}")
    return skin_vol, bp, bi.astype(np.int64)


def _fill_points(skin, bp: np.ndarray, h: float, inside, skin_tree, bone_meshes):
    """Step 1, interior: the BCC fill points away from skin and bones, and a test
    ``bone_inside(x) -> (n,) bool`` when ``bone_meshes`` are given (else None)."""
    lo, hi = skin.bounds
    fill = _bcc_lattice(lo - 0.5 * h, hi + 0.5 * h, h)
    fill = fill[inside(fill)]
    fill = fill[skin_tree.query(fill, distance_upper_bound=_FILL_SKIN_GAP * h)[0] > _FILL_SKIN_GAP * h]
    if len(bp):
        d = cKDTree(bp).query(fill, distance_upper_bound=_FILL_BONE_GAP * h)[0]
        fill = fill[d > _FILL_BONE_GAP * h]
    if bone_meshes is None:
        return fill, None
    bone_inside = _UnionInsideTest(bone_meshes)
    bcloud = np.vstack([_dense_surface_sample(m, h / 6, seed=7) for m in bone_meshes])
    far = cKDTree(bcloud).query(fill, distance_upper_bound=_FILL_BONE_GAP * h)[0] > _FILL_BONE_GAP * h
    far &= ~bone_inside(fill)
    return fill[far], bone_inside


def _triangulate(pts: np.ndarray, bone: np.ndarray, inside, bone_inside):
    """Delaunay of ``pts`` with positively oriented tets and their labels.

    Returns ``simp (m, 4)``, ``nb (m, 4)`` (neighbour opposite each vertex, -1 outside),
    ``vol``, ``rho``, ``cc`` (volume, radius ratio, circumcentre) and ``label (m,)``:
    0 outside the skin, 1 tissue, 2 bone interior (all four nodes on one bone, or the
    centroid inside a bone mesh)."""
    tri = Delaunay(pts)
    simp = tri.simplices.astype(np.int64)
    nb = tri.neighbors.astype(np.int64)
    vol, rho, cc = _orient_tets(pts, simp, nb)
    return simp, nb, vol, rho, cc, _labels(pts, simp, bone, inside, bone_inside)


def _labels(pts: np.ndarray, simp: np.ndarray, bone: np.ndarray, inside, bone_inside) -> np.ndarray:
    """(m,) int8 label of each tet (see :func:`_triangulate`)."""
    cen = pts[simp].mean(axis=1)
    label = np.zeros(len(simp), dtype=np.int8)
    ins = inside(cen)
    b4 = bone[simp]
    same = (b4[:, 0] >= 0) & (b4 == b4[:, :1]).all(axis=1)
    label[ins] = 1
    label[ins & same] = 2
    if bone_inside is not None:
        cand = np.flatnonzero(label == 1)
        label[cand[bone_inside(cen[cand])]] = 2
    return label


def _clear_of_skin(x: np.ndarray, h: float, inside, skin_tree) -> np.ndarray:
    """(n,) bool: where a free node may move to, inside the skin and at least 0.3 h off it."""
    return inside(x) & (skin_tree.query(x, distance_upper_bound=0.3 * h)[0] > 0.3 * h)


def _odt_step(pts: np.ndarray, kind: np.ndarray, h: float, tri, inside, skin_tree) -> None:
    """Step 3, one round of ODT smoothing of the free nodes, in place: each moves towards
    the volume-weighted mean circumcentre of its tissue tets (step capped at 0.3 h), and
    only if it stays inside the skin and 0.3 h off it."""
    simp, nb, vol, rho, cc, label = tri
    t = label == 1
    T, w, c = simp[t], vol[t], cc[t]
    ok = rho[t] > 1e-6
    T, w, c = T[ok], w[ok], c[ok]
    wsum = np.bincount(T.ravel(), weights=np.repeat(w, 4), minlength=len(pts))
    acc = np.stack([np.bincount(T.ravel(), weights=np.repeat(w * c[:, k], 4), minlength=len(pts))
                    for k in range(3)], axis=1)
    free = (kind == _KIND_FREE) & (wsum > 0)
    target = acc[free] / wsum[free, None]
    step = target - pts[free]
    sl = np.linalg.norm(step, axis=1, keepdims=True)
    step *= np.minimum(1.0, 0.3 * h / np.maximum(sl, 1e-300))
    newp = pts[free] + step
    okm = _clear_of_skin(newp, h, inside, skin_tree)
    idx = np.flatnonzero(free)[okm]
    pts[idx] = newp[okm]


@dataclass
class _RepairStats:
    """Counts of what the repair did (reported in the mesh quality)."""

    dropped_bone_boundary: int = 0
    dropped_bone_quality: int = 0
    deleted_free: int = 0
    deleted_skin: int = 0
    peeled: int = 0
    filled: int = 0
    jiggled: int = 0


def _peel(tri, kind: np.ndarray, quality_floor: float, delete: np.ndarray, stats: _RepairStats) -> None:
    """Step 4b, in place on the labels: peel bad tets off the outer boundary (skin nodes
    only) and into bone cavities (bone nodes only), until none is left; then make the outer
    boundary a 2-manifold (fill the outside wedges at an edge shared by more than two outer
    faces, else mark one end of that edge in ``delete``)."""
    simp, nb, vol, rho, cc, label = tri
    bad = (label == 1) & (rho < quality_floor)
    stats.peeled = stats.filled = 0
    peeled = np.zeros(len(simp), dtype=bool)
    allskin = (kind[simp] == _KIND_SKIN).all(axis=1)
    allbone = (kind[simp] == _KIND_BONE).all(axis=1)
    for _ in range(50):
        nb_lab = np.where(nb >= 0, label[np.maximum(nb, 0)], 0)
        on_outer = (nb_lab == 0).any(axis=1)
        on_cav = (nb_lab == 2).any(axis=1)
        p_out = bad & (label == 1) & on_outer & allskin
        p_cav = bad & (label == 1) & on_cav & allbone & ~p_out
        if not (p_out.any() or p_cav.any()):
            nm, fillable, edges = _nonmanifold_outer_edges(simp, label, nb_lab)
            if len(nm) == 0:
                return
            # first choice: fill the outside wedges at the edge (skin nodes only, good shape,
            # not peeled in this round); else delete one end of the edge (Delaunay is redone)
            fillable = fillable[allskin[fillable] & (rho[fillable] >= quality_floor) & ~peeled[fillable]]
            if len(fillable):
                label[fillable] = 1
                stats.filled += len(fillable)
                continue
            for e0, e1 in edges:  # removing one end of the edge resolves it for good
                if not (delete[e0] or delete[e1]):
                    delete[max(e0, e1)] = True
                    stats.deleted_skin += 1
            return
        label[p_out] = 0
        label[p_cav] = 2
        peeled |= p_out
        stats.peeled += int(p_out.sum() + p_cav.sum())


def _delete_for_bad_tets(simp: np.ndarray, kind: np.ndarray, remaining: np.ndarray, delete: np.ndarray,
                         stats: _RepairStats) -> None:
    """Step 4c: a bad tet left after peeling loses its free nodes, else one bone node, else
    (an interior sliver of skin nodes) one skin node."""
    for t_id in remaining:
        v = simp[t_id]
        k = kind[v]
        if (k == _KIND_FREE).any():
            delete[v[k == _KIND_FREE]] = True
        elif (k == _KIND_BONE).any():
            cand = v[k == _KIND_BONE]
            if not delete[cand].any():
                delete[cand[np.argmax(cand)]] = True
        elif not delete[v].any():
            delete[v.max()] = True
            stats.deleted_skin += 1


def _jiggle_free_nodes(pts: np.ndarray, kind: np.ndarray, simp: np.ndarray, remaining: np.ndarray, h: float,
                       rng, inside, skin_tree, moves: np.ndarray, stats: _RepairStats) -> np.ndarray:
    """Step 4c, late rounds: move the free nodes of each bad tet by a random step of
    ``_JIGGLE * h`` (in place on ``pts``; ``moves`` counts per node). Returns the bad tets
    left to :func:`_delete_for_bad_tets`: those without free nodes, with a node moved
    ``_MAX_JIGGLES`` times already, or whose moved nodes would leave the skin or come within
    0.3 h of it."""
    left = []
    for t_id in remaining:
        v = simp[t_id]
        f = v[kind[v] == _KIND_FREE]
        if len(f) == 0 or (moves[f] >= _MAX_JIGGLES).any():
            left.append(t_id)
            continue
        step = rng.normal(size=(len(f), 3))
        step *= _JIGGLE * h / np.linalg.norm(step, axis=1, keepdims=True)
        newp = pts[f] + step
        if not _clear_of_skin(newp, h, inside, skin_tree).all():
            left.append(t_id)
            continue
        pts[f] = newp
        moves[f] += 1
        stats.jiggled += len(f)
    return np.asarray(left, dtype=np.int64)


def _compact(pts, kind, bone, sample_id, tri, n_samples: int, skin_vol: float) -> tuple[TetMesh, np.ndarray]:
    """Step 5: the tissue tets and skin faces on the used nodes, renumbered; returns the
    mesh (quality without the meshing statistics) and the used-node mask."""
    simp, nb, vol, rho, cc, label = tri
    T = simp[label == 1]
    nb_lab = np.where(nb >= 0, label[np.maximum(nb, 0)], 0)
    outer = (label == 1)[:, None] & (nb_lab == 0)
    SF = _faces_of(simp)[outer]
    used = np.zeros(len(pts), dtype=bool)
    used[T.ravel()] = True
    new_id = np.full(len(pts), -1, dtype=np.int64)
    new_id[used] = np.arange(used.sum())
    nodes = pts[used]
    sample_node = np.full(n_samples, -1, dtype=np.int64)
    sid = sample_id[used]
    sample_node[sid[sid >= 0]] = np.flatnonzero(sid >= 0)
    q = mesh_quality(nodes, new_id[T], skin_volume=skin_vol)
    mesh = TetMesh(nodes=nodes, tets=new_id[T], bone=bone[used].astype(np.int64), skin_faces=new_id[SF],
                   quality=q, sample_node=sample_node)
    return mesh, used


def tetrahedralize(
    skin: trimesh.Trimesh,
    bone_points: np.ndarray,
    bone_index: np.ndarray,
    *,
    target_edge: float,
    bone_meshes: Sequence[trimesh.Trimesh] | None = None,
    seed: int = 0,
    n_smooth: int = 3,
    quality_floor: float = RADIUS_RATIO_FLOOR,
    max_repair: int = 30,
    skin_spacing: float | None = None,
    skin_relax: int = SKIN_RELAX,
) -> TetMesh:
    """Delaunay tet mesh of the volume inside ``skin`` with the bone samples as nodes.

    skin        : closed, outward-oriented surface [m]
    bone_points : (k, 3) bone surface samples [m]; bone_index : (k,) int bone of each sample
    target_edge : BCC lattice constant h [m] of the interior fill; skin sampled at ~h
    skin_spacing : the skin nodes' spacing instead [m] (finer: a mesh graded towards the skin)
    skin_relax  : Lloyd iterations of the skin nodes on the surface (0: the raw Poisson-disk set)
    bone_meshes : optional closed bone surfaces (index = bone_index); when given, fill points
                  inside or within 0.5 h of a bone are dropped and tets whose centroid lies
                  inside a bone are excluded (no tissue inside bones)
    quality_floor : minimum radius ratio of every final tet
    Raises ValueError for bad input, :class:`MeshingError` if the repair runs away or does not converge.
    See the module docstring for the algorithm.
    """
    import time

    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    h = float(target_edge)
    skin_vol, bp, bi = _check_input(skin, bone_points, bone_index, h, target_edge)
    inside = _InsideTest(skin.vertices, skin.faces)
    out = ~inside(bp)
    if out.any():
        raise ValueError(f"tetrahedralize: {int(out.sum())} bone samples lie outside the skin (bones "
                         f"{sorted(set(bi[out].tolist()))}); every bone must be inside the skin")
    rng = np.random.default_rng(seed)

    # 1. points
    h_skin = h if skin_spacing is None else float(skin_spacing)
    lo, hi = SKIN_SPACING_RANGE
    if not (np.isfinite(h_skin) and lo * h <= h_skin <= hi * h):
        raise ValueError(f"tetrahedralize: skin_spacing = {skin_spacing!r} must lie between {lo:g} and {hi:g} times "
                         f"the target edge ({h:.4g} m)")
    if isinstance(skin_relax, bool) or not isinstance(skin_relax, (int, np.integer)) or skin_relax < 0:
        raise ValueError(f"tetrahedralize: skin_relax = {skin_relax!r} must be an integer >= 0")
    skin_pts, dense = _skin_samples(skin, h_skin, rng, int(skin_relax))
    skin_tree = cKDTree(dense)
    fill, bone_inside = _fill_points(skin, bp, h, inside, skin_tree, bone_meshes)
    timing["points"] = time.perf_counter() - t0
    n_s, n_f = len(skin_pts), len(fill)
    pts = np.vstack([skin_pts, fill, bp])
    kind = np.concatenate([np.full(n_s, _KIND_SKIN), np.full(n_f, _KIND_FREE), np.full(len(bp), _KIND_BONE)])
    bone = np.concatenate([np.full(n_s + n_f, -1), bi])
    sample_id = np.concatenate([np.full(n_s + n_f, -1), np.arange(len(bp))])

    # 2-3. Delaunay + ODT smoothing of the free nodes
    for _ in range(n_smooth):
        _odt_step(pts, kind, h, _triangulate(pts, bone, inside, bone_inside), inside, skin_tree)
    timing["smooth"] = time.perf_counter() - t0 - sum(timing.values())

    # 4. repair, until no node has to go
    stats = _RepairStats()
    moves = np.zeros(len(pts), dtype=np.int64)
    converged = False
    tri = _triangulate(pts, bone, inside, bone_inside)
    local, n_local, n_local_refused = False, 0, 0  # the current tri comes from a local update
    for it in range(max_repair):
        simp, nb, vol, rho, cc, label = tri
        delete = np.zeros(len(pts), dtype=bool)
        # (a) the outer boundary must be skin nodes only
        nb_lab = np.where(nb >= 0, label[np.maximum(nb, 0)], 0)
        outer = (label == 1)[:, None] & (nb_lab == 0)  # (m,4) face j of tet is on the outer boundary
        bad_face_nodes = _faces_of(simp)[outer].ravel()
        bad_face_nodes = bad_face_nodes[kind[bad_face_nodes] != _KIND_SKIN]
        delete[bad_face_nodes] = True
        # (b) peel bad boundary tets (without re-triangulating), (c) delete nodes of the rest
        fresh = label.copy()  # the labels before peeling, which a local update carries on
        _peel(tri, kind, quality_floor, delete, stats)
        remaining = np.flatnonzero((label == 1) & (rho < quality_floor))
        # in the order of their sorted nodes, so that what is deleted or moved does not depend
        # on the order of the tets (a local re-triangulation numbers them otherwise)
        key = np.sort(simp[remaining], axis=1)
        remaining = remaining[np.lexsort(key.T[::-1])]
        n_bad = len(remaining)
        jiggled = stats.jiggled
        before = pts.copy()
        if it >= _JIGGLE_FROM_ROUND:
            remaining = _jiggle_free_nodes(pts, kind, simp, remaining, h, rng, inside, skin_tree, moves, stats)
        _delete_for_bad_tets(simp, kind, remaining, delete, stats)
        log.debug("repair round %d: %d boundary nodes, %d bad tets left, %d peeled, %d nodes deleted, %d moved",
                  it, len(bad_face_nodes), n_bad, stats.peeled, int(delete.sum()), stats.jiggled - jiggled)
        if not delete.any() and stats.jiggled == jiggled:
            if local:  # the end is checked on the full triangulation (see local_delaunay)
                tri, local = _triangulate(pts, bone, inside, bone_inside), False
                continue
            converged = True
            break
        nb_del = delete & (kind == _KIND_BONE)
        stats.dropped_bone_boundary += int(np.sum(nb_del[bad_face_nodes])) if len(bad_face_nodes) else 0
        stats.dropped_bone_quality += int(nb_del.sum())
        stats.deleted_free += int(np.sum(delete & (kind == _KIND_FREE)))
        keep = ~delete
        changed = delete | (pts != before).any(axis=1)
        new_tri = retriangulate(before, pts, keep, changed, (simp, nb, vol, rho, cc, fresh),
                                lambda t, p=pts, b=bone: _labels(p, t, b, inside, bone_inside))
        pts, kind, bone, sample_id, moves = pts[keep], kind[keep], bone[keep], sample_id[keep], moves[keep]
        if new_tri is None:
            tri, local = _triangulate(pts, bone, inside, bone_inside), False
            n_local_refused += 1
        else:
            tri, local = new_tri, True
            n_local += 1
        if stats.deleted_free > 0.1 * n_f + 10 or stats.dropped_bone_quality > 0.05 * len(bp) + 2:
            raise MeshingError(
                f"tetrahedralize: mesh repair is running away ({stats.deleted_free} of {n_f} fill nodes and "
                f"{stats.dropped_bone_quality} of {len(bp)} bone samples deleted after {it + 1} rounds); lower "
                f"quality_floor (now {quality_floor}) or change target_edge / the bone sample spacing"
            )
    if not converged:
        raise MeshingError(f"tetrahedralize: mesh repair did not converge in {max_repair} rounds "
                           f"({n_bad} tets below radius ratio {quality_floor}); try another target_edge")
    timing["repair"] = time.perf_counter() - t0 - sum(timing.values())

    # 5. compact
    mesh, used = _compact(pts, kind, bone, sample_id, tri, len(bp), skin_vol)
    mesh.quality.update(
        target_edge=h,
        quality_floor=quality_floor,
        n_skin_nodes=int(np.sum(used & (kind == _KIND_SKIN))),
        n_free_nodes=int(np.sum(used & (kind == _KIND_FREE))),
        n_bone_nodes=int(np.sum(used & (kind == _KIND_BONE))),
        n_bone_samples_in=int(len(bp)),
        n_bone_samples_dropped=int(len(bp) - np.sum(mesh.sample_node >= 0)),
        n_bone_samples_dropped_boundary=stats.dropped_bone_boundary,
        n_bone_samples_dropped_quality=stats.dropped_bone_quality - stats.dropped_bone_boundary,
        n_bone_samples_unused=int(np.sum((kind == _KIND_BONE) & ~used)),
        n_free_nodes_deleted=stats.deleted_free,
        n_skin_nodes_deleted=stats.deleted_skin,
        n_tets_peeled=stats.peeled,
        n_tets_filled=stats.filled,
        n_free_nodes_moved=stats.jiggled,
        n_local_retriangulations=n_local,
        n_local_retriangulations_refused=n_local_refused,
        repair_rounds=it + 1,
        time_s=dict(timing, total=time.perf_counter() - t0),
    )
    return mesh
