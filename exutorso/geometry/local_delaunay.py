"""Local update of a Delaunay tetrahedralisation after a few points are deleted or moved.

The mesher's repair (:mod:`~exutorso.geometry.mesher`) deletes or moves a handful of nodes
a round, and re-triangulating the whole point set each time was most of its cost on large
meshes (200k tets: 12 rounds of a 3 s Delaunay). Only the tets that change need to be made
again:

* the region ``R`` of old tets that change is the union of the tets incident to a deleted or
  moved point and of the old tets whose circumsphere holds a moved point's new position
  (found by a flood fill over the tet neighbours from the first set, and from the old tet
  that contains the new position; the conflict region of a point is connected);
* outside ``R`` every old tet keeps an empty circumsphere, so it is a tet of the new
  Delaunay tetrahedralisation; ``R``'s boundary faces have only unchanged points;
* inside ``R`` the new tets are those of the Delaunay tetrahedralisation of the points of
  ``R`` (a tet that is Delaunay for all points is Delaunay for a subset) whose centroid lies
  in ``R``.

The update is checked, and refused (``None``: the caller triangulates afresh) unless the new
tets' boundary faces are exactly ``R``'s and their volume is ``R``'s. Points in degenerate
(cospherical) position can be triangulated in more than one way; the mesher therefore ends
every repair that used local updates with a full triangulation and repeats the repair on it
if it differs, so the final mesh is always that of the full point set.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from .tet_geometry import _TET_FACES, _orient_tets

_MAX_POINTS = 2**20  # face keys a * N^2 + b * N + c stay below 2^63


def _face_keys(faces: np.ndarray, n: int) -> np.ndarray:
    f = np.sort(faces, axis=-1).astype(np.int64)
    return (f[..., 0] * n + f[..., 1]) * n + f[..., 2]


def _barycentric(p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
    """(4,) barycentric coordinates of the point ``q`` in the tet with corners ``p`` (4, 3),
    or None for a flat tet (Qhull keeps zero-volume tets of coplanar points)."""
    try:
        lam = np.linalg.solve((p[1:] - p[0]).T, q - p[0])
    except np.linalg.LinAlgError:
        return None
    return np.concatenate([[1.0 - lam.sum()], lam])


def _locate(pts: np.ndarray, simp: np.ndarray, nb: np.ndarray, start: int, q: np.ndarray,
            max_steps: int = 2000) -> int:
    """The tet that contains ``q``, by a visibility walk from tet ``start`` (-1 if the walk
    leaves the triangulation, meets a flat tet or does not end)."""
    t = start
    for _ in range(max_steps):
        lam = _barycentric(pts[simp[t]], q)
        if lam is None:  # no direction to walk on: the caller triangulates afresh
            return -1
        j = int(np.argmin(lam))
        if lam[j] >= -1e-12:
            return t
        t = int(nb[t, j])
        if t < 0:
            return -1
    return -1


def _in_sphere(cc: np.ndarray, r2: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(len(cc),) bool: the circumsphere (centre ``cc``, squared radius ``r2``) holds a point of ``q``."""
    d2 = ((cc[:, None, :] - q[None, :, :]) ** 2).sum(axis=2)
    return (d2 < r2[:, None] * (1 + 1e-9)).any(axis=1)


def changed_region(old_pts: np.ndarray, new_pts: np.ndarray, changed: np.ndarray, moved: np.ndarray,
                   simp: np.ndarray, nb: np.ndarray, cc: np.ndarray) -> np.ndarray | None:
    """(m,) bool mask of the old tets to re-triangulate (see the module docstring), or None
    when a moved point's new position cannot be located."""
    region = changed[simp].any(axis=1)
    if len(moved) == 0:
        return region
    q = new_pts[moved]
    frontier = set(np.flatnonzero(region).tolist())
    for i, p in zip(moved, q):  # the old tet holding the new position seeds the flood too
        star = np.flatnonzero((simp == i).any(axis=1))
        t = _locate(old_pts, simp, nb, int(star[0]), p)
        if t < 0:
            return None
        if not region[t]:
            region[t] = True
            frontier.add(t)
    r2 = ((cc - old_pts[simp[:, 0]]) ** 2).sum(axis=1)
    front = np.fromiter(frontier, dtype=np.int64)
    while len(front):
        cand = np.unique(nb[front].ravel())
        cand = cand[cand >= 0]
        cand = cand[~region[cand]]
        if len(cand) == 0:
            break
        cand = cand[_in_sphere(cc[cand], r2[cand], q)]
        region[cand] = True
        front = cand
    return region


def _inside_region(old_pts, pts, simp, r_idx, outer, b_keys, b_order, new, new_nb, n) -> np.ndarray:
    """(k,) bool: the tets ``new`` (a tetrahedralisation of the region's points, neighbours
    ``new_nb``) that lie in the region: a flood fill over ``new_nb`` that does not cross the
    region's boundary faces, seeded on each boundary face with the tet on the region's side
    (its fourth node on the same side of the face as the region tet's). A tetrahedralisation
    that does not fit the region lets the fill leak, which the caller's check refuses."""
    keys = _face_keys(new[:, _TET_FACES], n)  # (k, 4)
    on_b = np.isin(keys, b_keys)
    r_tet, r_face = np.nonzero(outer)
    t_in = simp[r_idx[r_tet]]  # (b, 4) the region tet of each boundary face
    face = np.take_along_axis(t_in, _TET_FACES[r_face], axis=1)  # (b, 3)
    opp = old_pts[t_in[np.arange(len(t_in)), r_face]]
    side_r = _orient(old_pts[face[:, 0]], old_pts[face[:, 1]], old_pts[face[:, 2]], opp)
    k_tet, k_face = np.nonzero(on_b)
    bi = b_order[np.searchsorted(b_keys[b_order], keys[k_tet, k_face])]
    f = face[bi]
    side_k = _orient(pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]], pts[new[k_tet, k_face]])
    inside = np.zeros(len(new), dtype=bool)
    front = np.unique(k_tet[np.sign(side_k) == np.sign(side_r[bi])])
    inside[front] = True
    while len(front):
        step = new_nb[front].copy()
        step[on_b[front]] = -1  # do not cross the region's boundary
        step = np.unique(step[step >= 0])
        step = step[~inside[step]]
        inside[step] = True
        front = step
    return inside


def _orient(a, b, c, d) -> np.ndarray:
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a))


def retriangulate(old_pts: np.ndarray, pts: np.ndarray, keep: np.ndarray, changed: np.ndarray, tri, labels):
    """The triangulation ``tri = (simp, nb, vol, rho, cc, label)`` of ``old_pts`` updated to
    the points ``pts[keep]`` (``pts`` holds the moved points' new positions, ``changed``
    marks the deleted and moved points), numbered as ``pts[keep]``; ``labels(simp)`` labels
    new tets (indices into ``pts``). Returns the new ``tri``, or None when the update cannot
    be made or fails its check (see the module docstring)."""
    simp, nb, vol, rho, cc, label = tri
    n = len(pts)
    if n >= _MAX_POINTS:
        return None
    moved = np.flatnonzero(changed & keep)
    region = changed_region(old_pts, pts, changed, moved, simp, nb, cc)
    if region is None:
        return None
    r_idx = np.flatnonzero(region)
    # the region's boundary faces, each with the tet outside (or -1) and that tet's face index
    nb_r = nb[r_idx]
    outer = nb_r < 0
    outer[~outer] = ~region[nb_r[~outer]]
    b_keys = _face_keys(simp[r_idx][:, _TET_FACES][outer], n)
    b_out = nb_r[outer]
    b_from = np.repeat(r_idx[:, None], 4, axis=1)[outer]
    b_face = np.full(len(b_out), -1)
    has = b_out >= 0
    b_face[has] = np.argmax(nb[b_out[has]] == b_from[has, None], axis=1)
    b_order = np.argsort(b_keys)  # the boundary faces by key
    b_sorted = b_keys[b_order]
    if np.any(b_sorted[1:] == b_sorted[:-1]):
        return None

    # the Delaunay tets of the region's points that lie in the region
    verts = np.unique(simp[r_idx])
    verts = verts[keep[verts]]
    if len(verts) < 4:
        return None
    try:
        local = Delaunay(pts[verts])
    except Exception:  # noqa: BLE001  (Qhull: a flat or too small point set)
        return None
    new = verts[local.simplices.astype(np.int64)]
    new = new[_inside_region(old_pts, pts, simp, r_idx, outer, b_keys, b_order, new, local.neighbors, n)]
    vol_n, rho_n, cc_n = _orient_tets(pts, new)

    # check: the new tets fill the region exactly (boundary faces and volume)
    keys = _face_keys(new[:, _TET_FACES], n)  # (k, 4)
    flat = keys.ravel()
    order = np.argsort(flat, kind="stable")
    sk = flat[order]
    uniq, first, cnt = np.unique(sk, return_index=True, return_counts=True)
    if cnt.max(initial=0) > 2 or not np.array_equal(uniq[cnt == 1], b_sorted):
        return None
    if not np.isclose(vol_n.sum(), vol[r_idx].sum(), rtol=1e-9, atol=0.0):
        return None

    # neighbours: inner faces pair up, boundary faces meet the tets outside the region
    k = len(new)
    kept = ~region
    n_kept = int(kept.sum())
    tmap = np.full(len(simp), -1, dtype=np.int64)
    tmap[kept] = np.arange(n_kept)
    nb_new = np.full((k, 4), -1, dtype=np.int64)
    pair = first[cnt == 2]
    a, b = order[pair], order[pair + 1]
    nb_new.flat[a] = n_kept + b // 4
    nb_new.flat[b] = n_kept + a // 4
    single = order[first[cnt == 1]]
    bi = b_order[np.searchsorted(b_sorted, flat[single])]
    u = b_out[bi]
    nb_new.flat[single] = np.where(u >= 0, tmap[np.maximum(u, 0)], -1)
    nb_old = nb[kept]
    nb_old = np.where(nb_old >= 0, tmap[np.maximum(nb_old, 0)], -1)
    ok = u >= 0
    nb_old[tmap[u[ok]], b_face[bi[ok]]] = n_kept + single[ok] // 4
    # a kept tet that pointed into the region now points to a new tet (checked)
    if np.any((nb[kept] >= 0) & (nb_old < 0)):
        return None

    pmap = np.cumsum(keep) - 1
    s_all = np.vstack([simp[kept], new])
    if np.any(~keep[s_all]):
        return None
    return (pmap[s_all], np.vstack([nb_old, nb_new]), np.concatenate([vol[kept], vol_n]),
            np.concatenate([rho[kept], rho_n]), np.vstack([cc[kept], cc_n]),
            np.concatenate([label[kept], labels(new)]))
