"""Steps 2-5 of the carved mesher (:mod:`exutorso.geometry.carve`, docs/theory.md, section "The
carved tissue mesh"): the skin surface, the volume mesh between it and the bone surfaces
(:mod:`~exutorso.geometry.carve_bones`), the boundary slivers peeled off, the TetMesh.

2. **Skin**: remeshed by Netgen's surface mesher at ``skin_m``, at ``band_skin_m``
   between the vertebral levels ``band_levels`` (a band fixed by the anatomy, not by a
   brace, so that every brace design of a subject meshes the same).
3. **Volume**: Netgen's Delaunay and advancing-front volume mesher fills the region
   between the skin (domain 1 inside) and the bone surfaces (domain 1 outside) with
   the surface triangles as they are, sizes graded from the surfaces to ``global_m``
   (``grading``), then optimised (``optsteps3d``). Where two boundaries come closer than
   the size of a surface there (two bones across their gap, a bone and the skin), the size
   at the middle of the gap is at most :data:`GAP_FILL` times their distance
   (:func:`_narrow_gaps`), so that Netgen puts nodes into the gap: without it most of the
   slivers left after optimisation had all four nodes on the two surfaces (290,252 tets
   with 354 below 10 deg at the default sizes; with it 189,792 and one).
4. **Boundary slivers**: a tet below :data:`MIN_DIHEDRAL_DEG` with a face on one
   boundary (the skin or one bone) whose nodes lie on that boundary too, or all but
   one, is peeled off; the cavity or the skin then follows its other faces (a change of
   the boundary by that tet's volume), and its free node joins the boundary.
   **Interior slivers**: a tet still below :data:`MIN_DIHEDRAL_DEG` with a node off the
   boundaries (most have an edge on one bone's surface, at the sternum's cartilages and
   the ribs) has that node moved (:func:`_smooth_slivers`) to the trial position that
   most raises the smallest dihedral angle of the tets around it, the tets kept positive;
   the boundaries do not move, so the region meshed is the same.
5. **TetMesh**: the nodes of each bone's surface move with that bone; the skin faces
   are the outward boundary triangles on the skin.

:func:`tissue_cover` measures how much of a bone's volume the tissue of a mesh covers.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import trimesh

from .carve_bones import BoneSurface, _dense
from .carve_netgen import _netgen, _step, _surface_mesh
from .carve_spec import MESHER_VERSION, CarveError, MeshSizes
from .tet_geometry import _TET_FACES, _dihedral_angles, _orient_tets, _signed_volumes
from .tetmesh import TetMesh, mesh_quality

MIN_DIHEDRAL_DEG = 10.0
"""The quality target: no tet's dihedral angle below this, after Netgen's optimisation and
the sliver peel."""


def level_heights(subject, levels) -> np.ndarray | None:
    """Cranial coordinate [m] of vertebral levels (1 = T1 ... 17 = L5), linear between the
    vertebrae's centres and extrapolated past the first and last; ``None`` for a subject
    with fewer than two of T1-L5."""
    from .subject import VERTEBRAE

    names = set(subject.names)
    have = [(k + 1.0, subject.bone(v).com[1]) for k, v in enumerate(VERTEBRAE) if v in names]
    if len(have) < 2:
        return None
    k, y = (np.array(c, dtype=float) for c in zip(*have))
    lv = np.asarray(levels, dtype=float)
    out = np.interp(lv, k, y)
    out = np.where(lv < k[0], y[0] + (lv - k[0]) * (y[1] - y[0]) / (k[1] - k[0]), out)
    return np.where(lv > k[-1], y[-1] + (lv - k[-1]) * (y[-1] - y[-2]) / (k[-1] - k[-2]), out)


def skin_surface(skin: trimesh.Trimesh, subject, sizes: MeshSizes) -> tuple[np.ndarray, np.ndarray]:
    """The skin remeshed at ``skin_m``, at ``band_skin_m`` between the levels of
    ``band_levels`` [m] (no band on a subject without a spine, :func:`level_heights`)."""
    ys = level_heights(subject, sizes.band_levels)
    pts = _dense(skin, 0.5 * sizes.band_skin_m)
    band = pts[(pts[:, 1] <= ys[0]) & (pts[:, 1] >= ys[1])] if ys is not None else pts[:0]
    P, T = _surface_mesh(np.asarray(skin.vertices) * 1e3, np.asarray(skin.faces), sizes.skin_m * 1e3,
                         f"skin (surface mesh at {sizes.skin_m * 1e3:.1f} mm)",
                         restrict=(band * 1e3, sizes.band_skin_m * 1e3) if len(band) else None)
    return P * 1e-3, T


def _peel_slivers(nodes: np.ndarray, tets: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Peel boundary slivers (module docstring, step 4): a tet below :data:`MIN_DIHEDRAL_DEG`
    with a boundary face on one surface (the skin, ``owner`` -2, or a bone), whose other
    nodes lie on that surface too, or all but one: the tet goes, and a free node of it
    joins that surface (it is now on the boundary). Returns the tets, the owners and the
    number peeled."""
    owner = owner.copy()
    peeled = 0
    big = np.iinfo(np.int64).max
    for _ in range(20):
        dmin = _dihedral_angles(nodes, tets).min(axis=1)
        bad = np.flatnonzero(dmin < MIN_DIHEDRAL_DEG)
        if not len(bad):
            break
        o = owner[tets[bad]]
        lo = np.where(o == -1, big, o).min(axis=1)
        hi = np.where(o == -1, -big, o).max(axis=1)
        cand = (lo == hi) & ((o == -1).sum(axis=1) <= 1)
        faces = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)
        _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
        boundary = (cnt[inv.ravel()] == 1).reshape(-1, 4)[bad]
        on_surface = (owner[tets[bad][:, _TET_FACES]] == lo[:, None, None]).all(axis=2)
        drop = cand & (boundary & on_surface).any(axis=1)
        if not drop.any():
            break
        gone = bad[drop]
        free = tets[gone][o[drop] == -1]
        owner[free] = np.repeat(lo[drop], (o[drop] == -1).sum(axis=1))
        keep = np.ones(len(tets), dtype=bool)
        keep[gone] = False
        tets = tets[keep]
        peeled += int(len(gone))
    return tets, owner, peeled


SMOOTH_ROUNDS = 8
"""Rounds of :func:`_smooth_slivers` at most (each moves every free node of every sliver once)."""


def _smooth_slivers(nodes: np.ndarray, tets: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, int]:
    """Move the free nodes (``owner`` -1) of the tets below :data:`MIN_DIHEDRAL_DEG` (module
    docstring, step 4): each in turn to the best of a fixed set of trial positions (towards
    the centroid of its neighbours, and along the 26 directions to a cube's neighbours, by
    fractions of its shortest edge) by the smallest dihedral angle over the tets that share it, if that beats
    where it is and keeps every one of them positive. Deterministic. Returns the nodes and
    the number of moves."""
    nodes = nodes.copy()
    order = np.argsort(tets.ravel(), kind="stable")
    starts = np.searchsorted(tets.ravel()[order], np.arange(len(nodes) + 1))
    fracs = np.array([1.0, 0.5, 0.25])
    steps = np.array([0.4, 0.2, 0.1, 0.05])
    g = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float)
    dirs = g / np.linalg.norm(g, axis=1, keepdims=True)  # the 26 directions of a cube's neighbours
    moves = 0
    for _ in range(SMOOTH_ROUNDS):
        dmin = _dihedral_angles(nodes, tets).min(axis=1)
        bad = np.flatnonzero(dmin < MIN_DIHEDRAL_DEG)
        free = np.unique(tets[bad][owner[tets[bad]] == -1])
        if not len(free):
            break
        moved = 0
        for v in free:
            star = tets[order[starts[v]:starts[v + 1]] // 4]
            others = np.unique(star[star != v])
            x0 = nodes[v].copy()
            edge = np.linalg.norm(nodes[others] - x0, axis=1).min()
            c = nodes[others].mean(axis=0)
            trial = [x0 + f * (c - x0) for f in fracs]
            trial += [x0 + st * edge * d for st in steps for d in dirs]

            def score(x):
                nodes[v] = x
                if (_signed_volumes(nodes, star) <= 0).any():
                    return -1.0
                return float(_dihedral_angles(nodes, star).min())

            best, best_x = score(x0), x0
            for x in trial:
                q = score(x)
                if q > best + 1e-9:
                    best, best_x = q, x
            nodes[v] = best_x
            moved += int(best_x is not x0)
        moves += moved
        if not moved:
            break
    return nodes, moves


GAP_FILL = 0.5
"""Where two boundaries (two bones, or a bone and the skin) come closer than the size of a
surface there, the volume's size is at most this times their distance, at the middle of the
gap (step 3): Netgen then puts nodes inside the gap, instead of tets between the two
surfaces' triangles that are flat."""


def _narrow_gaps(pts: list[np.ndarray], owner: np.ndarray, sizes: MeshSizes, surfaces: list[BoneSurface]):
    """The points [mm] in narrow gaps between two boundaries and the volume sizes there [mm]
    (:data:`GAP_FILL`): for each boundary's nodes, the nearest node of another boundary, if
    nearer than that boundary's size."""
    from scipy.spatial import cKDTree

    X = np.vstack(pts)
    h_of = np.concatenate([np.full(len(pts[0]), sizes.skin_m)] + [np.full(len(s.vertices), s.size_m) for s in surfaces])
    out_x, out_h = [], []
    for lab in np.unique(owner):
        mine, other = owner == lab, owner != lab
        if not other.any():
            continue
        d, j = cKDTree(X[other]).query(X[mine], k=1, distance_upper_bound=float(h_of[mine].max()))
        ok = np.isfinite(d) & (d < h_of[mine])
        if ok.any():
            out_x.append(0.5 * (X[mine][ok] + X[other][j[ok]]))
            out_h.append(GAP_FILL * d[ok])
    if not out_x:
        return np.zeros((0, 3)), np.zeros(0)
    return np.vstack(out_x) * 1e3, np.concatenate(out_h) * 1e3


def volume_mesh(Ps: np.ndarray, Ts: np.ndarray, surfaces: list[BoneSurface], sizes: MeshSizes, *,
                skin_volume: float | None = None):
    """Steps 3-5 of the module docstring: the tets between the skin ``(Ps, Ts)`` [m,
    outward] and the bone ``surfaces``, as a TetMesh."""
    from .surface import _InsideTest

    nm = _netgen()
    inside_skin = _InsideTest(Ps, Ts)
    for s in surfaces:
        out = ~inside_skin(s.vertices)
        if out.any():
            raise CarveError(f"bone {s.name!r}: {int(out.sum())} of its surface's vertices lie outside the skin; "
                             "every bone must lie inside the skin")
    pts = [Ps] + [s.vertices for s in surfaces]
    owner = np.concatenate([np.full(len(Ps), -2)] + [np.full(len(s.vertices), s.index) for s in surfaces])
    off = np.cumsum([0] + [len(p) for p in pts])
    X = np.vstack(pts) * 1e3
    mesh = nm.Mesh(dim=3)
    mesh.AddPoints(np.ascontiguousarray(X))
    fd = mesh.Add(nm.FaceDescriptor(bc=1, domin=1, domout=0, surfnr=1))
    mesh.AddElements(dim=2, index=fd, data=np.ascontiguousarray(Ts + off[0], dtype=np.int32), base=0)
    for k, s in enumerate(surfaces):
        fdk = mesh.Add(nm.FaceDescriptor(bc=k + 2, domin=0, domout=1, surfnr=k + 2))
        mesh.AddElements(dim=2, index=fdk, data=np.ascontiguousarray(s.faces + off[k + 1], dtype=np.int32), base=0)
    mp = nm.MeshingParameters(maxh=sizes.global_m * 1e3, grading=sizes.grading, optsteps3d=int(sizes.optsteps3d))
    gx, gh = _narrow_gaps(pts, owner, sizes, surfaces)
    if len(gx):
        mesh.CalcLocalH(float(sizes.grading), 1)  # the surfaces' sizes, graded; then the gaps' restricted
        for x, h in zip(gx, gh):
            mesh.RestrictLocalH(nm.Pnt(float(x[0]), float(x[1]), float(x[2])), float(h))
    with _step("tissue volume"):
        mesh.GenerateVolumeMesh(mp)
    nodes = np.array(mesh.Coordinates(), dtype=float) * 1e-3
    if not np.allclose(nodes[: len(X)] * 1e3, X, atol=1e-9):
        raise CarveError("tissue volume: Netgen moved surface nodes")
    tets = np.array([[v.nr - 1 for v in e.vertices] for e in mesh.Elements3D()], dtype=np.int64).reshape(-1, 4)
    if len(tets) == 0:
        raise CarveError("tissue volume: Netgen made no tets (is the skin closed and outward, are the bones inside it?)")
    owner = np.concatenate([owner, np.full(len(nodes) - len(owner), -1)])
    _orient_tets(nodes, tets)
    tets, owner, peeled = _peel_slivers(nodes, tets, owner)
    nodes, smoothed = _smooth_slivers(nodes, tets, owner)
    used = np.zeros(len(nodes), dtype=bool)
    used[tets.ravel()] = True
    new = np.full(len(nodes), -1, dtype=np.int64)
    new[used] = np.arange(used.sum())
    nodes, owner, tets = nodes[used], owner[used], new[tets]
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    bface = faces[cnt[inv.ravel()] == 1]  # outward: positive tets, _TET_FACES wind outward
    on_skin = (owner[bface] == -2).all(axis=1)
    skin_faces, cav = bface[on_skin], bface[~on_skin]
    bone = np.where(owner >= 0, owner, -1)
    if (bone[cav] < 0).any():
        raise CarveError(f"tissue volume: {int((bone[cav] < 0).any(axis=1).sum())} boundary faces lie on neither "
                         "the skin nor a bone (the volume mesh has a hole)")
    dih = _dihedral_angles(nodes, tets).min(axis=1)
    q = mesh_quality(nodes, tets, skin_volume)
    hist, edges = np.histogram(dih, bins=[0, 5, 10, 15, 20, 30, 40, 50, 60, 70.6])
    q.update(
        mesher="carved", mesher_version=MESHER_VERSION, sizes=asdict(sizes),
        n_tets_below_min_dihedral=int(np.sum(dih < MIN_DIHEDRAL_DEG)), n_slivers_peeled=peeled, n_sliver_node_moves=smoothed,
        dihedral_histogram={"edges_deg": edges.tolist(), "counts": hist.astype(int).tolist(),
                            "of": "the smallest dihedral angle of each tet"},
        bone_surfaces={s.name: {"n_triangles": int(len(s.faces)), "time_s": round(s.time_s, 2), "passes": s.passes,
                                "size_m": s.size_m,
                                "volume_ratio": None if not np.isfinite(s.volume_ratio) else round(s.volume_ratio, 4)}
                       for s in surfaces},
        n_skin_triangles=int(len(skin_faces)), n_bone_nodes=int(np.sum(bone >= 0)),
        n_skin_nodes=int(np.sum(owner == -2)), n_free_nodes=int(np.sum(owner == -1)),
    )
    return TetMesh(nodes=nodes, tets=tets, bone=bone, skin_faces=skin_faces, quality=q)


def tissue_cover(mesh, points: np.ndarray) -> np.ndarray:
    """Which ``points`` (n, 3) [m] lie in the tissue of ``mesh``: inside its skin faces and
    outside its cavities (the boundary faces on the bones, per bone), by exact ray parity;
    for a carved or an embedded mesh alike. Used to measure how much of a bone's volume the
    tissue covers (0 for a carved-out bone)."""
    from .bone_samples import _cavity_faces
    from .surface import _InsideTest, _UnionInsideTest

    x = np.asarray(mesh.nodes, dtype=float)
    tets = np.asarray(mesh.tets, dtype=np.int64)[:, :4]
    sf = np.asarray(mesh.skin_faces, dtype=np.int64)[:, :3]
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    inside = _InsideTest(x, sf)(pts)
    cav = _cavity_faces(tets, sf, len(x))
    if len(cav):
        owner = np.asarray(mesh.bone)[cav].max(axis=1)
        groups = [trimesh.Trimesh(x, cav[owner == b], process=False) for b in np.unique(owner)]
        inside &= ~_UnionInsideTest(groups)(pts)
    return inside
