"""The rib cage of the synthetic skeleton (:mod:`exutorso.geometry.anatomy`): the sternum with
its costal cartilages and the 24 ribs, built on the spine (:mod:`~exutorso.geometry.anatomy_spine`).

Rib cage (docs/anatomy.md, "Rib cage" and "Trunk dimensions and skin profiles"): rib arc
lengths (adult, Cyclopaedia table [V]) 133 229 279 311 318 320 311 307 292 267 210 114 mm,
shortened for ``age_years`` with the EOS growth rates (linear growth to 20 years, 4 mm/yr
rib 1 to 10.5 mm/yr rib 10 [A]; ribs 11, 12 shortened in the same proportion as rib 10).
Chest breadth ``chest_breadth`` 0.26 m and depth ``chest_depth`` 0.18 m are skin measures
(docs/anatomy.md, "Trunk dimensions and skin profiles" [K]); the rib cage is inside them by
``lateral_tissue``/``front_tissue``/``back_tissue``. Rib i's head articulates with T_i,
posterolateral to its body (30 deg behind the lateral-most point; its surface about
``rib_head_gap`` = 2 mm from the body by construction), its neck runs in front of the
transverse process to the tubercle, then to the rib angle (the most posterior point), around
laterally and anteriorly, descending: ribs 1-7 end on the path to their sternal attachment,
ribs 8-10 at the costal margin, 11-12 float. The posterior part moves rigidly with T_i
(translation, tilt and axial rotation of the scoliotic spine); towards the front the ribs
blend smoothly into a symmetric cage whose anterior ends converge on the (midline) sternum.

Sternum (docs/anatomy.md, "Sternum and pelvis" [K]): manubrium 50, body 95, xiphoid 25 mm
long, 45/30/15 mm wide, 13 mm thick, x ``sternum_scale`` 0.88; the jugular notch at the
height of the T2/T3 disc, inclined ``sternum_inclination_deg`` (15 deg, lower end anterior
[K]), its anterior surface ``chest_depth`` - ``front_tissue`` - ``back_tissue`` in front of
the back of T5 (nipple level [K]); the resulting thoracic inlet depth (T1 body to manubrium)
is in ``meta``. Costal cartilages of ribs 1-10 are tubes (part of the bone 'sternum') from
``cartilage_gap`` (4 mm) beyond each rib's anterior end to the sternal edge (ribs 8-10 to
the lower body/xiphoid region, forming the costal margin); the rib-sternum joint sits in
that gap.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh
from scipy.interpolate import CubicSpline

from .anatomy_shells import _EX, _hull, _resample, _smoothstep, _tube, _unit
from .subject import VERTEBRAE

# --------------------------------------------------------------------------------------
# tables (adult, mm) -- docs/anatomy.md, "Rib cage" and "Sternum and pelvis"
# --------------------------------------------------------------------------------------
ADULT_RIB_ARC_MM = (133.0, 229.0, 279.0, 311.0, 318.0, 320.0, 311.0, 307.0, 292.0, 267.0, 210.0, 114.0)
# rib growth (EOS study [A]): 4 mm/yr (rib 1) .. 10.5 mm/yr (rib 10), linear to 20 years
RIB_GROWTH_MM_PER_YR = tuple(4.0 + 6.5 * (i / 9.0) for i in range(10))
# half-width of the rib cage per rib, as a fraction of the widest rib [K]
RIB_WIDTH_FRACTION = (0.45, 0.62, 0.74, 0.83, 0.90, 0.95, 0.98, 1.0, 1.0, 0.98, 0.95, 0.90)
# anterior end of the (virtual) ring of ribs 8..12 below the rib head, in vertebral levels [K]
RIB_DROP_LEVELS = (4.0, 4.0, 3.5, 2.5, 1.5)
# sternal attachments of costal cartilages 1..7: fraction along manubrium (rib 1), the
# sternal angle (rib 2), and along the body (ribs 3..7) [K]
STERNAL_BODY_ATTACH = (0.17, 0.37, 0.57, 0.75, 0.9)
# ribs 8..10: fraction along the xiphoid [K]
XIPHOID_ATTACH = (0.1, 0.5, 0.9)


# --------------------------------------------------------------------------------------
# sternum
# --------------------------------------------------------------------------------------
def _sternum_geometry(p, c0, frames0, D, disc, vmesh0) -> dict[str, Any]:
    ss = p["sternum_scale"] * 1e-3
    lm, lb, lx = 50.0 * ss, 95.0 * ss, 25.0 * ss
    wm_top, wm_bot, wb, wx = 45.0 * ss, 30.0 * ss, 30.0 * ss, 15.0 * ss
    th = 13.0 * ss
    gap = 0.001
    # jugular notch at the height of the T2/T3 disc; the sternum inclined by
    # sternum_inclination_deg (lower end anterior); its anterior surface at the height of
    # T5 (nipple level [K]) lies chest_depth - front_tissue in front of the posterior skin
    # (back_tissue behind the most posterior point of T5)
    y_top = float(0.5 * (c0[1, 1] + c0[2, 1]))
    t5 = VERTEBRAE.index("T5")
    z_skin_back = float(vmesh0["T5"].vertices[:, 2].min()) - p["back_tissue"]
    z_ant5 = z_skin_back + p["chest_depth"] - p["front_tissue"]
    y5 = float(c0[t5, 1])
    incl = math.radians(p["sternum_inclination_deg"])
    t_st = np.array([0.0, -math.cos(incl), math.sin(incl)])   # down the sternum
    n_st = np.array([0.0, math.sin(incl), math.cos(incl)])    # anterior normal
    # anterior surface point at height y5: top + s t + th n, solve s from the height
    s5 = (y_top + th * n_st[1] - y5) / math.cos(incl)
    z_top = float(z_ant5 - s5 * t_st[2] - th * n_st[2])
    inlet = z_top - float(c0[0, 2] + 0.5 * D[0])
    if inlet < 0.015:
        raise ValueError(
            f"sternum: chest_depth={p['chest_depth']} with sternum_inclination_deg="
            f"{p['sternum_inclination_deg']} puts the manubrium only {inlet * 1e3:.1f} mm in front of T1; "
            "increase chest_depth or decrease sternum_inclination_deg"
        )
    top = np.array([0.0, y_top, z_top])

    def pt(s, x, d):
        return top + s * t_st + x * _EX + d * n_st

    def plate(s0, s1, w0, w1, t):
        q = [pt(s, sx * ww / 2, dd) for (s, ww) in ((s0, w0), (s1, w1)) for sx in (-1, 1) for dd in (0, t)]
        return _hull(np.array(q))

    s_m0, s_m1 = 0.0, lm
    s_b0, s_b1 = lm + gap, lm + gap + lb
    s_x0, s_x1 = s_b1 + gap, s_b1 + gap + lx
    shells = [plate(s_m0, s_m1, wm_top, wm_bot, th), plate(s_b0, s_b1, wb, wb * 1.05, th),
              plate(s_x0, s_x1, wx, 0.4 * wx, 0.6 * th)]

    def half_width(s):
        if s <= s_m1:
            return 0.5 * (wm_top + (wm_bot - wm_top) * s / lm)
        if s <= s_b1:
            return 0.5 * wb * (1 + 0.05 * (s - s_b0) / lb)
        return 0.5 * wx * (1 - 0.6 * (s - s_x0) / lx)

    attach = []  # (s, depth) for ribs 1..10
    attach.append((0.3 * lm, 0.5 * th))
    attach.append((lm + gap / 2, 0.5 * th))
    for f in STERNAL_BODY_ATTACH:
        attach.append((s_b0 + f * lb, 0.5 * th))
    for f in XIPHOID_ATTACH:
        attach.append((s_x0 + f * lx, 0.3 * th))
    return {
        "shells": shells,
        "inclination_deg": float(math.degrees(incl)),
        "length": float(s_x1),
        "thickness": float(th),
        "jugular_notch": top.tolist(),
        "inlet_depth": float(inlet),
        "_geom": (top, t_st, n_st, half_width, attach, th),
        "posterior_skin_z_T5": z_skin_back,
    }


# --------------------------------------------------------------------------------------
# ribs
# --------------------------------------------------------------------------------------
def _rib_lengths(p) -> np.ndarray:
    yrs = max(0.0, 20.0 - p["age_years"])
    L = np.array(ADULT_RIB_ARC_MM, float)
    out = L.copy()
    out[:10] = L[:10] - np.array(RIB_GROWTH_MM_PER_YR) * yrs
    f10 = out[9] / L[9]
    out[10:] = L[10:] * f10
    return out * 1e-3


def _ribs(p, c, frames, c0, frames0, W, D, H, local_info, st, scale):
    top, t_st, n_st, half_width, attach, th = st["_geom"]
    a_max = 0.5 * p["chest_breadth"] - p["lateral_tissue"] - 0.5 * p["rib_thickness"]
    lengths = _rib_lengths(p)
    r_th, r_h = 0.5 * p["rib_thickness"], 0.5 * p["rib_height"]
    gap = p["rib_head_gap"]
    cg = p["cartilage_gap"]
    rc = p["cartilage_radius"]
    spacing = float(np.mean(-np.diff(c0[:12, 1])))
    meshes: dict[str, trimesh.Trimesh] = {}
    cart: list[trimesh.Trimesh] = []
    meta: dict[str, Any] = {"length_target": {}, "length": {}, "path_length": {}, "cartilage_length": {},
                            "clamped": []}
    paths = []
    xs_all, zs_all = [], []
    for k in range(12):  # rib k+1 at vertebra T(k+1)
        i = k
        w, d, h = W[i], D[i], H[i]
        dR = frames[i] @ frames0[i].T
        for side, s in (("L", 1.0), ("R", -1.0)):
            name = f"rib_{side}{k + 1}"
            # local head: outside the body ellipse at 40 deg posterolateral
            beta = math.radians(30.0)
            e = np.array([s * w / 2 * math.cos(beta), 0.0, -d / 2 * math.sin(beta)])
            ne = _unit(np.array([s * math.cos(beta) / (w / 2), 0.0, -math.sin(beta) / (d / 2)]))
            head_loc = e + ne * (max(r_th, r_h) + gap) + np.array([0.0, 0.2 * h, 0.0])
            tip, perp, tp_h = local_info[i]["tp_tips"][int(s)]
            tub_loc = tip + perp * (tp_h + r_th + max(gap, 0.002)) + np.array([s * 0.002, -0.15 * h, 0.0])
            head = c0[i] + frames0[i] @ head_loc
            tub = c0[i] + frames0[i] @ tub_loc
            # ring in the global horizontal plane
            a = a_max * RIB_WIDTH_FRACTION[k]
            x_ang = abs(tub[0]) + 22.0 * scale
            z_ang = tub[2] - 12.0 * scale
            y_ang = tub[1] - 0.003
            if k < 7:
                s_att, dep = attach[k]
                x_f = half_width(s_att) + 0.001
                P = top + s_att * t_st + dep * n_st
                y_f, z_f = P[1], P[2]
            else:
                y_f = head[1] - RIB_DROP_LEVELS[k - 7] * spacing
                s_f = (top[1] - y_f) / (-t_st[1])
                z_f = float((top + s_f * t_st + 0.5 * th * n_st)[2])
                x_f = 0.35 * a
            a_eff = max(a, x_ang * 1.05, x_f * 1.05)
            phi_a = math.asin(x_ang / a_eff)
            phi_f = math.pi - math.asin(x_f / a_eff)
            b = (z_f - z_ang) / (math.cos(phi_a) - math.cos(phi_f))
            zc = z_ang + b * math.cos(phi_a)
            ph = np.linspace(phi_a, phi_f, 48)
            u = (ph - phi_a) / (phi_f - phi_a)
            ring = np.stack([s * a_eff * np.sin(ph), y_ang + (y_f - y_ang) * _smoothstep(u), zc - b * np.cos(ph)], 1)
            ctrl = np.vstack([head, tub, ring])
            seg = np.linalg.norm(np.diff(ctrl, axis=0), axis=1)
            tpar = np.concatenate([[0.0], np.cumsum(np.sqrt(seg))])
            spl = CubicSpline(tpar, ctrl, axis=0, bc_type="natural")
            dense = spl(np.linspace(0, tpar[-1], 600))
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
            total = arc[-1]
            tau_ang = arc[np.argmin(np.linalg.norm(dense - ring[0], axis=1))]
            # blend: rigid with the vertebra up to the angle, into the symmetric cage at the end
            wgt = _smoothstep((arc - tau_ang) / (total - tau_ang))
            moved = c[i] + (dense - c0[i]) @ dR.T
            path = wgt[:, None] * dense + (1 - wgt[:, None]) * moved
            paths.append((k, side, s, name, path, arc, total))
    # rib length scale: the table's proportions, shortened if the sternal ribs would leave
    # less than min_cartilage_fraction of their path to the costal cartilage
    if p["rib_length_scale"] == "auto":
        lim = min((1 - p["min_cartilage_fraction"]) * tot / lengths[k] for k, _, _, _, _, _, tot in paths if k < 7)
        rscale = min(1.0, lim)
    else:
        rscale = float(p["rib_length_scale"])
    meta["length_scale"] = rscale
    for k, side, s, name, path, arc, total in paths:
        L_t = lengths[k] * rscale
        if k < 10:
            L = min(L_t, total - cg - 0.01)
        else:
            L = min(L_t, total)
        if L < L_t - 1e-12:
            meta["clamped"].append(name)
        end = int(np.searchsorted(arc, L))
        rib_path = _resample(path[: end + 1], arc[: end + 1], 0.004)
        meshes[name] = _tube(rib_path, r_th, r_h)
        meta["length_target"][name] = float(lengths[k])
        meta["length"][name] = float(arc[end])
        meta["path_length"][name] = float(total)
        xs_all.append(np.abs(path[: end + 1, 0]).max() + r_th)
        zs_all.append((path[: end + 1, 2].min() - r_h, path[: end + 1, 2].max()))
        if k < 10:
            j0 = int(np.searchsorted(arc, arc[end] + cg))
            if k < 7:
                cpath = _resample(path[j0:], arc[j0:], 0.004)
            else:
                p0 = path[j0]
                t0 = _unit(path[min(j0 + 1, len(path) - 1)] - path[j0 - 1])
                s_att, dep = attach[k]
                P1 = top + s_att * t_st + dep * n_st + s * (half_width(s_att) + rc + 0.001) * _EX
                ln = float(np.linalg.norm(P1 - p0))
                m1 = _unit(np.array([-s, 0.6, 0.0])) * ln
                uu = np.linspace(0, 1, 40)[:, None]
                h00, h10 = 2 * uu**3 - 3 * uu**2 + 1, uu**3 - 2 * uu**2 + uu
                h01, h11 = -2 * uu**3 + 3 * uu**2, uu**3 - uu**2
                cpath = h00 * p0 + h10 * (t0 * ln) + h01 * P1 + h11 * m1
            cart.append(_tube(cpath, rc, rc, n=10))
            meta["cartilage_length"][name] = float(np.sum(np.linalg.norm(np.diff(cpath, axis=0), axis=1)))
    meta["cage_breadth"] = 2 * float(max(xs_all))
    meta["cage_depth"] = float(max(z for _, z in zs_all) - min(z for z, _ in zs_all))
    return meshes, cart, meta

