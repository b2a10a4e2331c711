"""Torso skin surface: the synthetic skin of a subject, or a user's skin mesh.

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
    depth profiles (hip, waist, chest, shoulders; adolescent defaults of docs/anatomy.md,
    "Trunk dimensions and skin profiles") are enlarged per level until every dense bone
    surface sample of the slab around the level lies at least ``margin`` (radially)
    inside the section, then smoothed as an upper envelope. Rings are re-sampled at equal
    arc length, so the side surface is a regular quad strip split into triangles. Where the
    bones leave room, a section keeps its nominal breadth and depth (shifted as little as
    needed); where they do not, it is as tight as the bones plus the margin allow.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator
from scipy.spatial import cKDTree

from .surface import _check_closed, _check_not_self_intersecting, _dense_surface_sample, _InsideTest

log = logging.getLogger(__name__)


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
