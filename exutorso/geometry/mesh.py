"""Torso skin surface and the tetrahedral soft-tissue mesh with embedded bone nodes.

Data path: ``Subject`` -> :func:`synthetic_skin` (or :func:`load_skin`) -> :func:`sample_bones`
-> :func:`tetrahedralize` -> :class:`TetMesh`. Global frame X = subject's left, Y = cranial,
Z = anterior; every length is in metres. No engine code is imported here.

Skin (:func:`synthetic_skin`)
    A stack of ``n_levels`` horizontal cross-sections from just below the lowest bone
    (the pelvis) to just above the highest one (T1 / first ribs), closed by flat caps with
    rounded rims (radius ``rim_radius``, so that the surface has no sharp edge).
    Each section is a four-quadrant super-ellipse in the section frame: lateral semi-axes
    ``a_left``, ``a_right``, anterior / posterior semi-depths ``c_ant``, ``c_post``,
    exponent 2.2 anteriorly (round) and 3.2 posteriorly (flat back); the quadrant curves
    meet with a common tangent (G1). The centre follows the spine (vertebral centres of
    mass, monotone cubic interpolation in Y), the section rotates about Y with
    ``rotation_follow`` x the axial rotation of the vertebral frames. Nominal breadth /
    depth profiles (hip, waist, chest, shoulders; adolescent defaults of
    anatomy-and-braces.md section 4.5) are enlarged per level until every dense bone
    surface sample of the slab around the level lies at least ``margin`` (radially)
    inside the section, then smoothed as an upper envelope. Rings are re-sampled at equal
    arc length, so the side surface is a regular quad strip split into triangles. Where the
    bones leave room, a section keeps its nominal breadth and depth (shifted as little as
    needed); where they do not, it is as tight as the bones plus the margin allow.

Bone samples (:func:`sample_bones`)
    Dense random surface sample of each bone (seeded), thinned to a Poisson-disk set of
    radius ``0.78*spacing`` (greedy maximal independent set in random priority order,
    which gives a mean neighbour distance of about ``spacing``); small bones get at least
    ``min_per_bone`` samples by farthest-point sampling. Samples closer than
    ``min_sep*spacing`` to a sample of another bone are dropped (the sample of the bone
    with more samples goes), so no tiny tissue element joins nearly touching bones.

Tetrahedra (:func:`tetrahedralize`)
    1. Nodes: skin samples (Poisson disk of radius ``0.78*h`` on the skin, plus samples
       on sharp feature edges), interior fill on a body-centred-cubic lattice of constant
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
       point set is triangulated again.
    5. Unused nodes are removed and indices compacted; tets are oriented (det > 0).

Quality criteria (:func:`mesh_quality`)
    radius ratio rho = 3 r_in / R_circ (1 for the regular tet). A tet is *inverted* if its
    signed volume is <= 0 and *degenerate* if rho < ``DEGENERATE_RADIUS_RATIO`` = 1e-3.
    The final mesh satisfies rho >= ``quality_floor`` (default ``RADIUS_RATIO_FLOOR`` =
    0.1) for every tet, hence no inverted or degenerate element. The mesh volume is
    smaller than the skin volume by the chord error of the surface sampling (O(h^2)) and
    the peeled boundary slivers.

Everything is deterministic: random numbers come from ``np.random.default_rng(seed)`` and
Qhull is deterministic for a given point array.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator
from scipy.spatial import Delaunay, cKDTree

log = logging.getLogger(__name__)

RADIUS_RATIO_FLOOR = 0.1
"""Default lower bound of the radius ratio 3 r_in / R_circ of every final tet."""
DEGENERATE_RADIUS_RATIO = 1e-3
"""A tet with radius ratio below this is counted as degenerate by :func:`mesh_quality`."""
TETS_PER_EDGE_CUBE = 9.6
"""Calibration of :func:`edge_for_tets`: n_tets ~ TETS_PER_EDGE_CUBE * skin volume / h^3, with bone
samples at spacing h. Measured 10.6-11.2 without ``bone_meshes`` and 8.1-9.0 with them (stand-in
and exutorso.geometry.anatomy torsos, 5k-100k tets); 9.6 keeps both within about 15 %. An ideal BCC fill
alone gives 12 / h^3."""

_POISSON_FACTOR = 0.78  # Poisson-disk radius / target spacing (maximal 2-D packing -> mean edge ~ h)
_FILL_SKIN_GAP = 0.55  # fill points closer than this * h to the skin are dropped
_FILL_BONE_GAP = 0.5  # fill points closer than this * h to a bone sample are dropped
_KIND_SKIN, _KIND_FREE, _KIND_BONE = 0, 1, 2

# face j of a positively oriented tet (v0, v1, v2, v3) is opposite vertex j, outward winding
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


# ----------------------------------------------------------------------------------------------
# geometry helpers
# ----------------------------------------------------------------------------------------------


class _InsideTest:
    """Exact inside test for a closed triangle surface: parity of the crossings of the ray
    from each query point along +axis. Triangles are binned on a 2-D grid in the plane
    perpendicular to the ray, so a query costs O(triangles per cell). The projected query
    point is shifted by a tiny fixed irrational offset so that a ray through a shared edge
    or vertex is not counted twice.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, axis: int = 2):
        v = np.asarray(vertices, dtype=float)
        f = np.asarray(faces, dtype=np.int64)
        self.axis = axis
        self.uv = [k for k in range(3) if k != axis]
        tri = v[f]  # (f, 3, 3)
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
            crossings += np.bincount(qi[hit], minlength=len(q))
            lo_q = hi_q
        return (crossings % 2) == 1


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


def bones_outside(skin: trimesh.Trimesh, subject, margin: float = 0.0) -> dict[str, int]:
    """Bones of ``subject`` not strictly inside ``skin``: name -> number of its mesh vertices that
    lie outside the skin or closer than ``margin`` [m] to it (margin checked against a dense
    sample of the skin, so it is approximate to ~margin/4). Empty dict when all bones are inside."""
    inside = _InsideTest(skin.vertices, skin.faces)
    tree = None
    if margin > 0:
        tree = cKDTree(_dense_surface_sample(skin, margin / 4, seed=0))
    bad = {}
    for b in subject.bones:
        v = np.asarray(b.mesh.vertices, dtype=float)
        out = ~inside(v)
        if tree is not None:
            out |= tree.query(v)[0] < margin
        if out.any():
            bad[b.name] = int(out.sum())
    return bad


# ----------------------------------------------------------------------------------------------
# skin
# ----------------------------------------------------------------------------------------------


def _bone_y(subject, name: str) -> float | None:
    try:
        return float(np.asarray(subject.bone(name).com)[1])
    except KeyError:
        return None


def _spine_curve(subject):
    """Monotone interpolants of the vertebral centres (x(y), z(y)) and axial rotation phi(y)."""
    verts = [b for b in subject.bones if b.kind == "vertebra"]
    if len(verts) < 2:
        allv = np.vstack([b.mesh.vertices for b in subject.bones])
        c = 0.5 * (allv.min(0) + allv.max(0))
        const = lambda y, v: np.full(np.shape(y), v)  # noqa: E731
        return (lambda y: const(y, c[0])), (lambda y: const(y, c[2])), (lambda y: const(y, 0.0))
    com = np.array([b.com for b in verts], dtype=float)
    phi = []
    for b in verts:
        fr = subject.frames.get(b.name) if subject.frames else None
        if fr is None:
            phi.append(0.0)
        else:
            ant = np.asarray(fr, dtype=float)[:, 2]
            phi.append(float(np.arctan2(ant[0], ant[2])))
    order = np.argsort(com[:, 1])
    y = com[order, 1]
    y, uniq = np.unique(y, return_index=True)
    sel = order[uniq]
    if len(y) < 2:
        return (lambda yy: np.full(np.shape(yy), com[0, 0])), (lambda yy: np.full(np.shape(yy), com[0, 2])), (
            lambda yy: np.zeros(np.shape(yy))
        )
    ix = PchipInterpolator(y, com[sel, 0], extrapolate=False)
    iz = PchipInterpolator(y, com[sel, 2], extrapolate=False)
    ip = PchipInterpolator(y, np.asarray(phi)[sel], extrapolate=False)

    def clamp(f):
        return lambda yy: f(np.clip(yy, y[0], y[-1]))

    return clamp(ix), clamp(iz), clamp(ip)


def _smooth_envelope(req: np.ndarray, passes: int = 4) -> np.ndarray:
    """A smooth sequence >= req along axis 0: ``passes`` rounds of [1 2 1]/4 smoothing, each
    followed by re-imposing the requirement."""
    v = req.copy()
    for _ in range(passes):
        pad = np.concatenate([v[:1], v, v[-1:]])
        v = np.maximum(0.25 * pad[:-2] + 0.5 * pad[1:-1] + 0.25 * pad[2:], req)
    return v


def _quadrant_curve(t, aL, aR, cA, cP, pA, pP):
    """Four-quadrant super-ellipse at parameters t [rad] (t=0 on +x, t=pi/2 anterior)."""
    ct, st = np.cos(t), np.sin(t)
    p = np.where(st >= 0, pA, pP)
    a = np.where(ct >= 0, aL, aR)
    c = np.where(st >= 0, cA, cP)
    x = a * np.sign(ct) * np.abs(ct) ** (2.0 / p)
    z = c * np.sign(st) * np.abs(st) ** (2.0 / p)
    return x, z


def synthetic_skin(
    subject,
    *,
    breadth: float | None = None,
    depth: float | None = None,
    waist_breadth: float = 0.23,
    waist_depth: float = 0.165,
    hip_breadth: float = 0.305,
    hip_depth: float = 0.19,
    shoulder_scale: float = 0.95,
    posterior_fraction: float = 0.42,
    exponent_anterior: float = 2.2,
    exponent_posterior: float = 3.2,
    margin: float = 0.015,
    rotation_follow: float = 0.5,
    rim_radius: float = 0.04,
    n_around: int = 48,
    n_levels: int = 40,
) -> trimesh.Trimesh:
    """Closed, outward-oriented torso skin around every bone of ``subject``.

    breadth, depth        : chest breadth / depth [m] (default 0.26 / 0.18, 14-year-old)
    waist_breadth, _depth : at L3 [m]; hip_breadth, hip_depth : at the pelvis [m]
    shoulder_scale        : breadth and depth at T1 relative to the chest [-]
    posterior_fraction    : share of the depth behind the vertebral centre [-]
    exponent_anterior / _posterior : super-ellipse exponents (>= 2; larger is flatter)
    margin                : minimum radial soft tissue beyond any bone in a section [m]
    rotation_follow       : section rotation / vertebral axial rotation [-]
    rim_radius            : radius of the rounded rims of the flat top and bottom caps [m]
                            (clipped to 0.8 x the smallest semi-axis)
    n_around, n_levels    : vertices per ring, rings between the rims
    Returns a watertight ``trimesh.Trimesh`` [m]; raises ValueError if a bone pokes out.
    """
    breadth = 0.26 if breadth is None else float(breadth)
    depth = 0.18 if depth is None else float(depth)
    for nm, val in dict(breadth=breadth, depth=depth, waist_breadth=waist_breadth, waist_depth=waist_depth,
                        hip_breadth=hip_breadth, hip_depth=hip_depth, margin=margin, rim_radius=rim_radius).items():
        if not np.isfinite(val) or val <= 0:
            raise ValueError(f"synthetic_skin: {nm} must be a positive length in metres, got {val!r}")
    if min(exponent_anterior, exponent_posterior) < 2:
        raise ValueError("synthetic_skin: super-ellipse exponents must be >= 2 (smooth, convex quadrants)")
    if n_around < 8 or n_levels < 4:
        raise ValueError(f"synthetic_skin: need n_around >= 8 and n_levels >= 4, got {n_around}, {n_levels}")
    if not subject.bones:
        raise ValueError(f"synthetic_skin: subject {subject.name!r} has no bones")

    allv = np.vstack([np.asarray(b.mesh.vertices, dtype=float) for b in subject.bones])
    ymin, ymax = float(allv[:, 1].min()), float(allv[:, 1].max())
    height = ymax - ymin
    # dense bone surface samples for the per-level enclosure
    pts = [allv]
    for i, b in enumerate(subject.bones):
        pts.append(_dense_surface_sample(b.mesh, 0.004, seed=1000 + i, cap=20000))
    bp = np.vstack(pts)

    sx, sz, sphi = _spine_curve(subject)
    # nominal profiles (y landmarks from named bones, else fractions of the skeleton height)
    y_pel = _bone_y(subject, "pelvis")
    y_pel = ymin + 0.08 * height if y_pel is None else y_pel
    y_l3 = _bone_y(subject, "L3")
    y_l3 = ymin + 0.25 * height if y_l3 is None else y_l3
    y_t7 = _bone_y(subject, "T7")
    y_t7 = ymin + 0.70 * height if y_t7 is None else y_t7
    y_t1 = _bone_y(subject, "T1")
    y_t1 = ymin + 0.95 * height if y_t1 is None else y_t1
    lm = sorted({ymin - margin: (hip_breadth, hip_depth), y_pel: (hip_breadth, hip_depth),
                 y_l3: (waist_breadth, waist_depth), y_t7: (breadth, depth),
                 max(y_t1, y_t7 + 1e-3): (shoulder_scale * breadth, shoulder_scale * depth),
                 ymax + margin + 1e-3: (shoulder_scale * breadth, shoulder_scale * depth)}.items())
    ly = np.array([k for k, _ in lm])
    keep = np.concatenate([[True], np.diff(ly) > 1e-6])
    ly = ly[keep]
    lb = np.array([v[0] for _, v in lm])[keep]
    ld = np.array([v[1] for _, v in lm])[keep]
    fb = PchipInterpolator(ly, lb, extrapolate=True)
    fd = PchipInterpolator(ly, ld, extrapolate=True)

    y0, y1 = ymin - margin, ymax + margin
    for attempt in range(4):
        m = margin * (1.0 + 0.25 * attempt)
        levels = np.linspace(y0, y1, n_levels)
        dy = levels[1] - levels[0]
        cx, cz, phi = sx(levels), sz(levels), rotation_follow * sphi(levels)
        B, D = fb(levels), fd(levels)
        req = np.stack([B / 2, B / 2, (1 - posterior_fraction) * D, posterior_fraction * D], axis=1)
        for k in range(n_levels):
            s = bp[np.abs(bp[:, 1] - levels[k]) <= 1.05 * dy]
            if len(s) == 0:
                continue
            d = np.stack([s[:, 0] - cx[k], s[:, 2] - cz[k]], axis=1)
            c, sn = np.cos(phi[k]), np.sin(phi[k])
            xl = d[:, 0] * c - d[:, 1] * sn
            zl = d[:, 0] * sn + d[:, 1] * c
            r = np.hypot(xl, zl)
            r = np.where(r < 1e-9, 1e-9, r)
            xq, zq = xl * (1 + m / r), zl * (1 + m / r)  # radially inflated by the margin
            # per direction pair: the bony extent (+ margin) is a minimum; the nominal total
            # (breadth or depth) is kept if the bones leave room, placed as near the nominal split
            # as the bones allow (so one-sided bones do not add slack on the other side)
            for i_pos, i_neg, u in ((0, 1, xq), (2, 3, zq)):
                need_p, need_n = max(u.max(), 0.0), max((-u).max(), 0.0)
                total = req[k, i_pos] + req[k, i_neg]
                slack = total - need_p - need_n
                if slack <= 0:
                    req[k, i_pos], req[k, i_neg] = need_p, need_n
                else:
                    pos = float(np.clip(req[k, i_pos], need_p, need_p + slack))
                    req[k, i_pos], req[k, i_neg] = pos, total - pos
            # corners: grow the two semi-axes of each quadrant where an inflated point pokes out
            left, ant = xq >= 0, zq >= 0
            a = np.where(left, req[k, 0], req[k, 1])
            cc = np.where(ant, req[k, 2], req[k, 3])
            p = np.where(ant, exponent_anterior, exponent_posterior)
            s_pt = (np.abs(xq / a) ** p + np.abs(zq / cc) ** p) ** (1.0 / p)
            for ql in (True, False):
                for qa in (True, False):
                    sel = (left == ql) & (ant == qa)
                    if sel.any():
                        sq = max(1.0, float(s_pt[sel].max()))
                        req[k, 0 if ql else 1] *= sq
                        req[k, 2 if qa else 3] *= sq
        ax = _smooth_envelope(req)
        rim = min(rim_radius, 0.8 * float(min(ax[0].min(), ax[-1].min())))
        mesh = _loft(levels, cx, cz, phi, ax, exponent_anterior, exponent_posterior, rim, n_around)
        bad = bones_outside(mesh, subject)
        if not bad:
            return mesh
        log.info("synthetic_skin: bones %s poke out with margin %.4f m, retrying with a larger margin", bad, m)
    raise ValueError(f"synthetic_skin: could not enclose bones {sorted(bad)} of subject {subject.name!r}")


def _loft(levels, cx, cz, phi, ax, pA, pP, rim, n_around) -> trimesh.Trimesh:
    """Rings at equal arc length (starting at the posterior midline); at each end a rounded rim
    (quarter circle of radius ``rim`` in the vertical profile: the section is offset inwards by
    rim (1 - cos theta)) and a flat cap with two inner rings and a centre vertex."""
    tt = np.linspace(-np.pi / 2, 1.5 * np.pi, 1025)[:-1]  # dense, starting posterior midline
    n_rim = 6
    th = np.linspace(0, 0.5 * np.pi, n_rim + 1)[1:]
    last = len(levels) - 1
    top_rings = [(levels[-1] + rim * np.sin(t), ax[-1] - rim * (1 - np.cos(t)), last) for t in th]
    top_rings += [(levels[-1] + rim, (ax[-1] - rim) * f, last) for f in (2 / 3, 1 / 3)]
    bot_rings = [(levels[0] - rim * np.sin(t), ax[0] - rim * (1 - np.cos(t)), 0) for t in th]
    bot_rings += [(levels[0] - rim, (ax[0] - rim) * f, 0) for f in (2 / 3, 1 / 3)]
    spec = bot_rings[::-1] + [(levels[k], ax[k], k) for k in range(len(levels))] + top_rings
    rings = []
    for y, axes, k in spec:
        x, z = _quadrant_curve(tt, *axes, pA, pP)
        seg = np.hypot(np.diff(x, append=x[0]), np.diff(z, append=z[0]))
        arc = np.concatenate([[0], np.cumsum(seg)])
        u = np.linspace(0, arc[-1], n_around + 1)[:-1]
        xc = np.interp(u, arc, np.append(x, x[0]))
        zc = np.interp(u, arc, np.append(z, z[0]))
        c, sn = np.cos(phi[k]), np.sin(phi[k])
        X = cx[k] + xc * c + zc * sn
        Z = cz[k] - xc * sn + zc * c
        rings.append(np.stack([X, np.full(n_around, y), Z], axis=1))
    nr = len(rings)
    V = np.vstack(rings + [[[cx[0], levels[0] - rim, cz[0]]], [[cx[-1], levels[-1] + rim, cz[-1]]]])
    F = []
    i = np.arange(n_around)
    i1 = (i + 1) % n_around
    for r in range(nr - 1):
        a, b = r * n_around + i, r * n_around + i1
        c, d = (r + 1) * n_around + i1, (r + 1) * n_around + i
        F.append(np.stack([a, b, c], 1))
        F.append(np.stack([a, c, d], 1))
    bot, top = nr * n_around, nr * n_around + 1
    F.append(np.stack([np.full(n_around, bot), i1, i], 1))
    F.append(np.stack([np.full(n_around, top), (nr - 1) * n_around + i, (nr - 1) * n_around + i1], 1))
    mesh = trimesh.Trimesh(V, np.vstack(F), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def load_skin(path: str | Path, units: str = "m", *, subject=None, margin: float = 0.0) -> trimesh.Trimesh:
    """Read a user skin surface (STL/OBJ/PLY/... via trimesh) and check it.

    units   : length unit of the file, 'm', 'cm' or 'mm' (scaled to metres)
    subject : if given, every bone must lie inside the skin (and ``margin`` [m] away from it)
    Raises ValueError naming the file if it cannot be read, is not watertight, has
    inconsistent winding or does not contain the bones. A closed surface with inward normals
    is inverted silently (logged).
    """
    path = Path(path)
    factors = {"m": 1.0, "cm": 0.01, "mm": 0.001}
    if units not in factors:
        raise ValueError(f"load_skin({path}): units must be one of {sorted(factors)}, got {units!r}")
    if not path.is_file():
        raise ValueError(f"load_skin: no such file {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"load_skin({path}): cannot read a triangle mesh: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"load_skin({path}): file holds no triangles")
    mesh.apply_scale(factors[units])
    _check_closed(mesh, f"load_skin({path})")
    _check_not_self_intersecting(mesh, f"load_skin({path})")
    if mesh.volume < 0:
        log.info("load_skin(%s): normals point inward, inverting", path)
        mesh.invert()
    if subject is not None:
        bad = bones_outside(mesh, subject, margin)
        if bad:
            raise ValueError(
                f"load_skin({path}): bones not inside the skin (vertices outside or within {margin} m): {bad}; "
                f"check the units ({units!r}) and the registration of skin and skeleton"
            )
    return mesh


# ----------------------------------------------------------------------------------------------
# bone samples
# ----------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------
# quality
# ----------------------------------------------------------------------------------------------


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


def _skin_samples(skin: trimesh.Trimesh, h: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Poisson-disk skin nodes (sharp-edge samples first) and a dense skin cloud for distances."""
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
    return cand[keep], dense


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
) -> TetMesh:
    """Delaunay tet mesh of the volume inside ``skin`` with the bone samples as nodes.

    skin        : closed, outward-oriented surface [m]
    bone_points : (k, 3) bone surface samples [m]; bone_index : (k,) int bone of each sample
    target_edge : BCC lattice constant h [m] of the interior fill; skin sampled at ~h
    bone_meshes : optional closed bone surfaces (index = bone_index); when given, fill points
                  inside or within 0.5 h of a bone are dropped and tets whose centroid lies
                  inside a bone are excluded (no tissue inside bones)
    quality_floor : minimum radius ratio of every final tet
    Raises ValueError for bad input, RuntimeError if the repair does not converge.
    See the module docstring for the algorithm.
    """
    import time

    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    h = float(target_edge)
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
    bi = bi.astype(np.int64)
    inside = _InsideTest(skin.vertices, skin.faces)
    out = ~inside(bp)
    if out.any():
        raise ValueError(f"tetrahedralize: {int(out.sum())} bone samples lie outside the skin (bones "
                         f"{sorted(set(bi[out].tolist()))}); every bone must be inside the skin")
    rng = np.random.default_rng(seed)

    # 1. points
    skin_pts, dense = _skin_samples(skin, h, rng)
    skin_tree = cKDTree(dense)
    lo, hi = skin.bounds
    fill = _bcc_lattice(lo - 0.5 * h, hi + 0.5 * h, h)
    fill = fill[inside(fill)]
    fill = fill[skin_tree.query(fill, distance_upper_bound=_FILL_SKIN_GAP * h)[0] > _FILL_SKIN_GAP * h]
    if len(bp):
        d = cKDTree(bp).query(fill, distance_upper_bound=_FILL_BONE_GAP * h)[0]
        fill = fill[d > _FILL_BONE_GAP * h]
    bone_inside = None
    if bone_meshes is not None:
        testers = [_InsideTest(m.vertices, m.faces) for m in bone_meshes]
        bcloud = np.vstack([_dense_surface_sample(m, h / 6, seed=7) for m in bone_meshes])
        far = cKDTree(bcloud).query(fill, distance_upper_bound=_FILL_BONE_GAP * h)[0] > _FILL_BONE_GAP * h
        for t in testers:
            far &= ~t(fill)
        fill = fill[far]

        def bone_inside(x):
            r = np.zeros(len(x), dtype=bool)
            for t in testers:
                r |= t(x)
            return r

    timing["points"] = time.perf_counter() - t0
    n_s, n_f = len(skin_pts), len(fill)
    pts = np.vstack([skin_pts, fill, bp])
    kind = np.concatenate([np.full(n_s, _KIND_SKIN), np.full(n_f, _KIND_FREE), np.full(len(bp), _KIND_BONE)])
    bone = np.concatenate([np.full(n_s + n_f, -1), bi])
    sample_id = np.concatenate([np.full(n_s + n_f, -1), np.arange(len(bp))])
    n_dropped_bone_boundary = 0
    n_dropped_bone_quality = 0
    n_deleted_free = 0
    n_deleted_skin = 0
    n_peeled = 0

    def triangulate(pts):
        tri = Delaunay(pts)
        simp = tri.simplices.astype(np.int64)
        nb = tri.neighbors.astype(np.int64)
        vol, rho, cc = _tet_geometry(pts, simp)
        neg = vol < 0
        # swapping vertices 0 and 1 flips the orientation; neighbours are opposite-vertex indexed
        simp[neg] = simp[neg][:, [1, 0, 2, 3]]
        nb[neg] = nb[neg][:, [1, 0, 2, 3]]
        vol, rho = np.abs(vol), np.abs(rho)
        cen = pts[simp].mean(axis=1)
        label = np.zeros(len(simp), dtype=np.int8)  # 0 outside, 1 tissue, 2 bone interior
        ins = inside(cen)
        b4 = bone[simp]
        same = (b4[:, 0] >= 0) & (b4 == b4[:, :1]).all(axis=1)
        label[ins] = 1
        label[ins & same] = 2
        if bone_inside is not None:
            cand = np.flatnonzero(label == 1)
            label[cand[bone_inside(cen[cand])]] = 2
        return simp, nb, vol, rho, cc, label

    # 2-3. Delaunay + ODT smoothing of the free nodes
    for it in range(n_smooth):
        simp, nb, vol, rho, cc, label = triangulate(pts)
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
        # keep smoothed free nodes inside the skin and off the skin
        okm = inside(newp) & (skin_tree.query(newp, distance_upper_bound=0.3 * h)[0] > 0.3 * h)
        idx = np.flatnonzero(free)[okm]
        pts[idx] = newp[okm]
    timing["smooth"] = time.perf_counter() - t0 - sum(timing.values())

    # 4. repair
    converged = False
    for it in range(max_repair):
        simp, nb, vol, rho, cc, label = triangulate(pts)
        delete = np.zeros(len(pts), dtype=bool)
        # (a) outer boundary must be skin nodes only
        tis = label == 1
        nb_lab = np.where(nb >= 0, label[np.maximum(nb, 0)], 0)
        outer = tis[:, None] & (nb_lab == 0)  # (m,4) face j of tet is on the outer boundary
        fnodes = _faces_of(simp)
        bad_face_nodes = fnodes[outer].ravel()
        bad_face_nodes = bad_face_nodes[kind[bad_face_nodes] != _KIND_SKIN]
        delete[bad_face_nodes] = True
        # (b) peel bad boundary tets (iteratively, without re-triangulating)
        bad = tis & (rho < quality_floor)
        n_peeled = n_filled = 0
        peeled = np.zeros(len(simp), dtype=bool)
        for _ in range(50):
            nb_lab = np.where(nb >= 0, label[np.maximum(nb, 0)], 0)
            on_outer = (nb_lab == 0).any(axis=1)
            on_cav = (nb_lab == 2).any(axis=1)
            allskin = (kind[simp] == _KIND_SKIN).all(axis=1)
            allbone = (kind[simp] == _KIND_BONE).all(axis=1)
            p_out = bad & (label == 1) & on_outer & allskin
            p_cav = bad & (label == 1) & on_cav & allbone & ~p_out
            if not (p_out.any() or p_cav.any()):
                # (b') the outer boundary must be a 2-manifold: no edge shared by more than two
                # outer faces (two sheets touching)
                nm, fillable, edges = _nonmanifold_outer_edges(simp, label, nb_lab)
                if len(nm) == 0:
                    break
                # first choice: fill the outside wedges at the edge (skin nodes only, good shape,
                # not peeled in this round); else delete one end of the edge (Delaunay is redone)
                fillable = fillable[allskin[fillable] & (rho[fillable] >= quality_floor) & ~peeled[fillable]]
                if len(fillable):
                    label[fillable] = 1
                    n_filled += len(fillable)
                    continue
                for e0, e1 in edges:  # removing one end of the edge resolves it for good
                    log.debug("non-manifold outer edge at %s", pts[[e0, e1]].mean(axis=0).round(3))
                    if not (delete[e0] or delete[e1]):
                        delete[max(e0, e1)] = True
                        n_deleted_skin += 1
                break
            label[p_out] = 0
            label[p_cav] = 2
            peeled |= p_out
            n_peeled += int(p_out.sum() + p_cav.sum())
        remaining = np.flatnonzero((label == 1) & (rho < quality_floor))
        # (c) remaining bad tets: delete their free nodes, else one bone node
        for t_id in remaining:
            v = simp[t_id]
            k = kind[v]
            if (k == _KIND_FREE).any():
                delete[v[k == _KIND_FREE]] = True
            elif (k == _KIND_BONE).any():
                cand = v[k == _KIND_BONE]
                if not delete[cand].any():
                    delete[cand[np.argmax(cand)]] = True
            else:  # interior sliver of skin nodes only (very thin region): drop one skin node
                if not delete[v].any():
                    delete[v.max()] = True
                    n_deleted_skin += 1
        log.debug("repair round %d: %d boundary nodes, %d bad tets left, %d peeled, %d nodes deleted",
                  it, len(bad_face_nodes), len(remaining), n_peeled, int(delete.sum()))
        if not delete.any():
            converged = True
            break
        nb_del = delete & (kind == _KIND_BONE)
        n_dropped_bone_boundary += int(np.sum(nb_del[bad_face_nodes])) if len(bad_face_nodes) else 0
        n_dropped_bone_quality += int(nb_del.sum())
        n_deleted_free += int(np.sum(delete & (kind == _KIND_FREE)))
        keep = ~delete
        pts, kind, bone, sample_id = pts[keep], kind[keep], bone[keep], sample_id[keep]
        if n_deleted_free > 0.1 * n_f + 10 or n_dropped_bone_quality > 0.05 * len(bp) + 2:
            raise RuntimeError(
                f"tetrahedralize: mesh repair is running away ({n_deleted_free} of {n_f} fill nodes and "
                f"{n_dropped_bone_quality} of {len(bp)} bone samples deleted after {it + 1} rounds); lower "
                f"quality_floor (now {quality_floor}) or change target_edge / the bone sample spacing"
            )
    if not converged:
        raise RuntimeError(f"tetrahedralize: mesh repair did not converge in {max_repair} rounds "
                           f"({len(remaining)} tets below radius ratio {quality_floor}); try another target_edge")
    timing["repair"] = time.perf_counter() - t0 - sum(timing.values())

    # 5. compact
    T = simp[label == 1]
    nb_lab = np.where(nb >= 0, label[np.maximum(nb, 0)], 0)
    outer = (label == 1)[:, None] & (nb_lab == 0)
    SF = _faces_of(simp)[outer]
    used = np.zeros(len(pts), dtype=bool)
    used[T.ravel()] = True
    new_id = np.full(len(pts), -1, dtype=np.int64)
    new_id[used] = np.arange(used.sum())
    nodes = pts[used]
    sample_node = np.full(len(bp), -1, dtype=np.int64)
    sid = sample_id[used]
    sample_node[sid[sid >= 0]] = np.flatnonzero(sid >= 0)
    q = mesh_quality(nodes, new_id[T], skin_volume=skin_vol)
    n_unused_bone = int(np.sum((kind == _KIND_BONE) & ~used))
    q.update(
        target_edge=h,
        quality_floor=quality_floor,
        n_skin_nodes=int(np.sum(used & (kind == _KIND_SKIN))),
        n_free_nodes=int(np.sum(used & (kind == _KIND_FREE))),
        n_bone_nodes=int(np.sum(used & (kind == _KIND_BONE))),
        n_bone_samples_in=int(len(bp)),
        n_bone_samples_dropped=int(len(bp) - np.sum(sample_node >= 0)),
        n_bone_samples_dropped_boundary=n_dropped_bone_boundary,
        n_bone_samples_dropped_quality=n_dropped_bone_quality - n_dropped_bone_boundary,
        n_bone_samples_unused=n_unused_bone,
        n_free_nodes_deleted=n_deleted_free,
        n_skin_nodes_deleted=n_deleted_skin,
        n_tets_peeled=n_peeled,
        n_tets_filled=n_filled,
        repair_rounds=it + 1,
        time_s=dict(timing, total=time.perf_counter() - t0),
    )
    return TetMesh(nodes=nodes, tets=new_id[T], bone=bone[used].astype(np.int64), skin_faces=new_id[SF],
                   quality=q, sample_node=sample_node)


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
    area = 0.5 * np.linalg.norm(n2, axis=1)
    ids = np.unique(f)
    nn = np.zeros((len(x), 3))
    for k in range(f.shape[1]):
        np.add.at(nn, f[:, k], n2)
    if f.shape[1] == 3:
        a = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(x))
    else:
        w = np.array([1, 1, 1, 3, 3, 3]) / 12.0
        a = np.bincount(f.ravel(), weights=(area[:, None] * w).ravel(), minlength=len(x))
    nn = nn[ids]
    nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-300)
    return ids, nn, a[ids]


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


def mesh_subject(
    subject,
    *,
    n_tets: int | None = 20000,
    target_edge: float | None = None,
    skin: trimesh.Trimesh | None = None,
    seed: int = 0,
) -> tuple[trimesh.Trimesh, TetMesh]:
    """Skin (``skin``, else ``subject.skin``, else :func:`synthetic_skin`), bone samples at the
    target edge and the tet mesh with ``bone_meshes`` = the subject's bones (no tissue inside
    bones). ``target_edge`` [m] wins over ``n_tets``. Returns (skin, TetMesh)."""
    if skin is None:
        skin = subject.skin if subject.skin is not None else synthetic_skin(subject)
    if target_edge is None:
        if n_tets is None:
            raise ValueError("mesh_subject: give n_tets or target_edge")
        target_edge = edge_for_tets(float(skin.volume), int(n_tets))
    bp, bi = sample_bones(subject, target_edge, seed=seed)
    tm = tetrahedralize(skin, bp, bi, target_edge=target_edge, bone_meshes=[b.mesh for b in subject.bones], seed=seed)
    return skin, tm
