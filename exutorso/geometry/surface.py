"""Closed triangle surfaces: an exact inside test, random and Poisson-disk surface sampling,
and the checks a skin or bone surface must pass (closed, consistently wound, not
self-intersecting). Used by the skin, the bone samples and the mesher. Lengths in metres.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree


#: rows from which :func:`split_rows` (the inside test, the tet geometry) splits its work over the cores
_THREADED_MIN = 50_000
_POOL: list = []


def available_cores() -> int:
    """The cores this process may use (its CPU affinity where the system tells it)."""
    import os

    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, n)


def _workers() -> int:
    """Threads for the inside test: the cores this process may use, at most 4."""
    return min(4, available_cores())


def _pool():
    """The inside test's thread pool (made once, on first use)."""
    if not _POOL:
        from concurrent.futures import ThreadPoolExecutor

        _POOL.append(ThreadPoolExecutor(max_workers=_workers(), thread_name_prefix="exutorso-inside"))
    return _POOL[0]


def split_rows(fn, rows: np.ndarray, *args, min_rows: int = _THREADED_MIN):
    """``fn(rows, *args)`` for a row-wise ``fn`` (each output row depends on its input row
    only), evaluated in parts on the cores when there are at least ``min_rows`` rows: the
    same arrays as one call, joined along the first axis (a tuple of arrays for a ``fn``
    that returns several). NumPy's kernels release the GIL, so threads suffice."""
    workers = _workers()
    if workers == 1 or len(rows) < min_rows:
        return fn(rows, *args)
    outs = list(_pool().map(lambda r: fn(r, *args), np.array_split(rows, workers)))
    if isinstance(outs[0], tuple):
        return tuple(np.concatenate(parts) for parts in zip(*outs))
    return np.concatenate(outs)


class _InsideTest:
    """Exact inside test for a closed triangle surface: parity of the crossings of the ray
    from each query point along +axis. Triangles are binned on a 2-D grid in the plane
    perpendicular to the ray, so a query costs O(triangles per cell). The projected query
    point is shifted by a tiny fixed irrational offset so that a ray through a shared edge
    or vertex is not counted twice.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, axis: int = 2, owner: np.ndarray | None = None):
        v = np.asarray(vertices, dtype=float)
        f = np.asarray(faces, dtype=np.int64)
        self.axis = axis
        # with ``owner`` (the closed surface each face belongs to), a point is inside when it
        # is inside any of the surfaces: the crossings are counted per surface
        self.owner = None if owner is None else np.asarray(owner, dtype=np.int64)
        self.n_groups = 1 if owner is None or not len(owner) else int(self.owner.max()) + 1
        self.uv = [k for k in range(3) if k != axis]
        tri = v[f]  # (f, 3, 3)
        # a point outside the surface's bounding box is outside (no crossings to count)
        self.box = (tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)) if len(f) else None
        p = tri[:, :, self.uv]  # (f, 3, 2)
        self.a, self.b, self.c = p[:, 0], p[:, 1], p[:, 2]
        self.h = tri[:, :, axis]  # (f, 3) ray coordinate of the corners
        self.det = _cross2(self.b - self.a, self.c - self.a)
        lo, hi = p.min(axis=1), p.max(axis=1)
        self.lo = lo.min(axis=0)
        span = np.maximum(hi.max(axis=0) - self.lo, 1e-12)
        self.scale = float(span.max())
        n_cells = max(1, int(np.sqrt(len(f)) * 1.5))
        self.cell = float(max(span) / n_cells)
        self.nx, self.ny = (np.floor(span / self.cell).astype(int) + 1).tolist()
        i0 = np.floor((lo - self.lo) / self.cell).astype(np.int64)
        i1 = np.floor((hi - self.lo) / self.cell).astype(np.int64)
        i0 = np.clip(i0, 0, [self.nx - 1, self.ny - 1])
        i1 = np.clip(i1, 0, [self.nx - 1, self.ny - 1])
        w = i1 - i0 + 1
        cnt = w[:, 0] * w[:, 1]
        tri_id = np.repeat(np.arange(len(f)), cnt)
        k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ix = i0[tri_id, 0] + k % w[tri_id, 0]
        iy = i0[tri_id, 1] + k // w[tri_id, 0]
        cell_id = ix * self.ny + iy
        order = np.argsort(cell_id, kind="stable")
        self.cell_tris = tri_id[order]
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(cell_id, minlength=self.nx * self.ny))])

    def __call__(self, points: np.ndarray, chunk: int = 2_000_000) -> np.ndarray:
        q = np.asarray(points, dtype=float).reshape(-1, 3)
        if self.box is not None:
            lo, hi = self.box
            near = np.flatnonzero(((q >= lo) & (q <= hi)).all(axis=1))
            if len(near) < len(q):
                out = np.zeros(len(q), dtype=bool)
                if len(near):
                    out[near] = self._threaded(q[near], chunk)
                return out
        return self._threaded(q, chunk)

    def _threaded(self, q: np.ndarray, chunk: int) -> np.ndarray:
        """:meth:`_parity` of ``q``, split over the cores for many queries: its NumPy kernels
        release the GIL, and every point's parity is its own, so the answer is the same
        (measured: the mesher labels the 260k tets of a 212k-tet mesh's triangulations in
        about 0.6 of the time on 2 cores)."""
        return split_rows(lambda x: self._parity(x, max(1, chunk // _workers())), q)

    def _parity(self, q: np.ndarray, chunk: int) -> np.ndarray:
        q2 = q[:, self.uv] + self.scale * np.array([3.14159265e-10, 2.71828183e-10])
        qh = q[:, self.axis]
        ij = np.floor((q2 - self.lo) / self.cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.nx) & (ij[:, 1] >= 0) & (ij[:, 1] < self.ny)
        cid = np.where(ok, ij[:, 0] * self.ny + ij[:, 1], 0)
        start = self.indptr[cid]
        cnt = np.where(ok, self.indptr[cid + 1] - start, 0)
        crossings = np.zeros(len(q), dtype=np.int64)
        # process queries in blocks so that the (query, triangle) pair list stays bounded
        csum = np.cumsum(cnt)
        lo_q = 0
        while lo_q < len(q):
            base = csum[lo_q - 1] if lo_q > 0 else 0
            hi_q = int(np.searchsorted(csum, base + chunk, side="right"))
            hi_q = max(hi_q, lo_q + 1)
            c = cnt[lo_q:hi_q]
            qi = np.repeat(np.arange(lo_q, hi_q), c)
            off = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
            t = self.cell_tris[np.repeat(start[lo_q:hi_q], c) + off]
            p = q2[qi]
            d = self.det[t]
            w0 = _cross2(self.c[t] - self.b[t], p - self.b[t])
            w1 = _cross2(self.a[t] - self.c[t], p - self.c[t])
            w2 = _cross2(self.b[t] - self.a[t], p - self.a[t])
            s = np.sign(d)
            inside = (d != 0) & (w0 * s > 0) & (w1 * s > 0) & (w2 * s > 0)
            hh = self.h[t]
            with np.errstate(divide="ignore", invalid="ignore"):
                z = (w0 * hh[:, 0] + w1 * hh[:, 1] + w2 * hh[:, 2]) / d
            hit = inside & (z > qh[qi])
            if self.owner is None:
                crossings += np.bincount(qi[hit], minlength=len(q))
            else:  # (query, surface) pairs crossed an odd number of times
                key, cnt_k = np.unique(qi[hit] * self.n_groups + self.owner[t[hit]], return_counts=True)
                crossings[key[cnt_k % 2 == 1] // self.n_groups] = 1
            lo_q = hi_q
        return (crossings % 2) == 1


class _UnionInsideTest:
    """Exact test for lying inside any of several closed triangle surfaces (the bones):
    one :class:`_InsideTest` over all their triangles, whose ray crossings are counted per
    surface, so a point is inside when its ray crosses some one surface an odd number of
    times (the surfaces may overlap). One test instead of one per bone: the mesher labels
    every tet of every triangulation with it (at the default mesh, 42 bone tests per
    labelling took 0.27 s of the 1.3 s mesher).
    """

    def __init__(self, meshes):
        verts, faces, owner, off = [], [], [], 0
        for k, m in enumerate(meshes):
            verts.append(np.asarray(m.vertices, dtype=float))
            faces.append(np.asarray(m.faces, dtype=np.int64) + off)
            owner.append(np.full(len(m.faces), k, dtype=np.int64))
            off += len(m.vertices)
        self.test = (_InsideTest(np.vstack(verts), np.vstack(faces), owner=np.concatenate(owner))
                     if len(meshes) else None)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        if self.test is None:
            return np.zeros(len(np.asarray(points).reshape(-1, 3)), dtype=bool)
        return self.test(points)


def _cross2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _poisson_select(points: np.ndarray, radius: float, priority: np.ndarray) -> np.ndarray:
    """Indices (sorted) of a maximal subset with pairwise distance >= radius: the greedy set in
    decreasing ``priority`` order, computed by Luby rounds (vectorised, deterministic)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    state = np.zeros(n, dtype=np.int8)  # 0 undecided, 1 selected, -1 removed
    prio = np.asarray(priority, dtype=float)
    while True:
        und = state == 0
        if not und.any():
            break
        m = und[i] & und[j]
        i, j = i[m], j[m]
        nb = np.full(n, -np.inf)
        np.maximum.at(nb, i, prio[j])
        np.maximum.at(nb, j, prio[i])
        sel = und & (prio > nb)
        state[sel] = 1
        rem = np.zeros(n, dtype=bool)
        rem[j[sel[i]]] = True
        rem[i[sel[j]]] = True
        state[rem & (state == 0)] = -1
    return np.flatnonzero(state == 1)


def _farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points chosen by farthest-point sampling (starts at index 0)."""
    k = min(k, len(points))
    chosen = [0]
    d = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(sorted(set(chosen)), dtype=np.int64)


def _dense_surface_sample(mesh: trimesh.Trimesh, spacing: float, seed: int, cap: int = 400_000) -> np.ndarray:
    """Uniform random surface points, about ``1/spacing^2`` per unit area (seeded)."""
    count = int(np.clip(mesh.area / spacing**2, 50, cap))
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts, dtype=float)


def _check_closed(mesh: trimesh.Trimesh, what: str) -> None:
    if len(mesh.faces) == 0:
        raise ValueError(f"{what}: mesh has no triangles")
    if not mesh.is_watertight:
        raise ValueError(
            f"{what}: surface is not watertight (closed); {len(mesh.faces)} faces, "
            f"{int(np.sum(np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique)) != 2))} "
            "edges not shared by exactly two faces. Repair it (e.g. trimesh.repair.fill_holes) first."
        )
    if not mesh.is_winding_consistent:
        raise ValueError(f"{what}: triangle winding is not consistent; fix the normals (trimesh.repair.fix_winding)")


def _check_not_self_intersecting(mesh: trimesh.Trimesh, what: str) -> None:
    from ..validation import self_intersections

    bad = self_intersections(mesh.vertices, mesh.faces)
    if bad:
        raise ValueError(f"{what}: the surface intersects itself (faces {', '.join(f'{i} and {j}' for i, j in bad)}"
                         f"{' ...' if len(bad) >= 5 else ''}); a skin must be one closed surface that does not "
                         "cross itself. Repair it (e.g. a boolean union of the overlapping parts) first.")
