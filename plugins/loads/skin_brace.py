"""A 3-point brace as pressure pads on the skin (the paper's loading, METHOD.md section 5).

Three pads placed in anatomical terms on the skin of the tissue mesh
(:mod:`exutorso.geometry.skinmap`: vertebral level and angle around the trunk):

* main pad: at the apex of the main thoracic curve (``main_offset`` levels caudal),
  on its convex side, turned ``main_angle_deg`` from lateral towards posterior (over the
  rib hump);
* upper counter pad (axillary) at level ``upper_level`` and lower counter pad (lumbar)
  at ``lower_level``, on the concave side.

Each pad has a smooth, compactly supported pressure profile
``p = p0 cos^2(pi r / 2)`` for ``r < 1`` with
``r^2 = (dy / (h/2))^2 + (ds / (w/2))^2`` (``dy`` height and ``ds`` arc length from the
pad centre, ``(h, w)`` its size), directed along the inward skin normal; nodal forces
are ``p a (-n)`` with the lumped nodal areas ``a``. The pad resultants are in the ratio
``ratio`` (main : upper : lower) and their magnitudes add up to ``total_N``. With
``balance = "lateral"`` the main pad's share is instead chosen so that the lateral
(X) resultant of the brace vanishes (a brace is a free body), keeping the upper:lower
ratio and the total; the shares used are reported.

Sensitivity parameter: ``total_N`` (``load.total_N`` in a case: how accurately must the
brace force be known). Every pad force is proportional to it (also with ``balance =
"lateral"``, a linear system in the total), so its exact derivative is the field of a 1 N
brace. The pad positions and sizes change which nodes are loaded and are design variables
(``exutorso design``), not sensitivity parameters.
"""

from __future__ import annotations

import numpy as np

from exutorso.mechanics.loads import LinearInParameters, LoadContext, Loads
from exutorso.geometry.skinmap import mean_level_spacing, skin_coordinates
from exutorso.geometry.subject import VERTEBRAE

from .bone_pads import spine_curve_side


class SkinThreePointBrace(LinearInParameters):
    name = "three_point_brace"
    version = "0.1.1"
    parameters = {"total_N": {"unit": "N", "default": 250.0, "range": [0.0, 1e4],
                              "description": "total brace force, the sum of the pad resultants"}}
    parameter_attributes = {"total_N": "total"}
    options = {
        "total_N": 250.0,
        "ratio": [2.0, 1.0, 1.0],
        "apex": "",
        "side": "auto",
        "main_offset": 0.0,
        "main_angle_deg": 0.0,
        "main_size_m": [0.10, 0.12],
        "upper_level": 3.0,
        "upper_angle_deg": 0.0,
        "upper_size_m": [0.08, 0.10],
        "lower_level": 15.0,
        "lower_angle_deg": 0.0,
        "lower_size_m": [0.10, 0.12],
        "balance": "lateral",
    }

    def __init__(self, total_N=250.0, ratio=(2.0, 1.0, 1.0), apex="", side="auto", main_offset=0.0,
                 main_angle_deg=0.0, main_size_m=(0.10, 0.12), upper_level=3.0, upper_angle_deg=0.0,
                 upper_size_m=(0.08, 0.10), lower_level=15.0, lower_angle_deg=0.0, lower_size_m=(0.10, 0.12),
                 balance="lateral"):
        if total_N < 0:
            raise ValueError(f"three_point_brace: total_N = {total_N} must be >= 0")
        ratio = np.asarray(ratio, dtype=float)
        if ratio.shape != (3,) or np.any(ratio <= 0):
            raise ValueError(f"three_point_brace: ratio = {list(ratio)} must be three positive numbers")
        if side not in ("auto", "left", "right"):
            raise ValueError(f"three_point_brace: side = {side!r}; valid: 'auto', 'left', 'right'")
        if apex and apex not in VERTEBRAE[:12]:
            raise ValueError(f"three_point_brace: apex = {apex!r}; give T1..T12 or '' for automatic")
        if balance not in ("lateral", "none"):
            raise ValueError(f"three_point_brace: balance = {balance!r}; valid: 'lateral', 'none'")
        for nm, sz in (("main_size_m", main_size_m), ("upper_size_m", upper_size_m), ("lower_size_m", lower_size_m)):
            if len(sz) != 2 or min(sz) <= 0:
                raise ValueError(f"three_point_brace: {nm} = {list(sz)} must be [height, width] > 0 in metres")
        for nm, lv in (("upper_level", upper_level), ("lower_level", lower_level)):
            if not 0.0 <= lv <= 18.0:
                raise ValueError(f"three_point_brace: {nm} = {lv} must be a vertebral level in [0, 18] (1 = T1, 17 = L5)")
        self.total, self.ratio, self.apex, self.side, self.balance = float(total_N), ratio, apex, side, balance
        self.pads = {
            "main": (float(main_offset), np.radians(main_angle_deg), tuple(map(float, main_size_m))),
            "upper": (float(upper_level), np.radians(upper_angle_deg), tuple(map(float, upper_size_m))),
            "lower": (float(lower_level), np.radians(lower_angle_deg), tuple(map(float, lower_size_m))),
        }

    def build(self, context: LoadContext) -> Loads:
        if context.skin is None:
            raise ValueError("three_point_brace loads the skin: enable the soft tissue (tissue.enabled = true)")
        sk = context.skin
        apex_auto, side_auto = spine_curve_side(context)
        apex = self.apex or apex_auto
        convex = side_auto if self.side == "auto" else self.side
        concave = "left" if convex == "right" else "right"
        level, angle = skin_coordinates(sk.points, context.bone_names, context.com)
        spacing = mean_level_spacing(context.bone_names, context.com)
        my_c = sk.points[:, [0, 2]]
        unit_f, nodes_of, info_pads = [], [], []
        for pad, side in (("main", convex), ("upper", concave), ("lower", concave)):
            lv, ang, (h, w) = self.pads[pad]
            if pad == "main":
                lv = VERTEBRAE.index(apex) + 1 + lv
            base = 0.0 if side == "left" else np.pi
            theta = base - ang if side == "left" else base + ang  # towards posterior from lateral
            dl = (level - lv) * spacing
            da = np.angle(np.exp(1j * (angle - theta)))
            # arc length about the local ring centre: radius from the nodes of this height band
            band = np.abs(dl) < h
            if band.sum() < 3:
                raise ValueError(f"three_point_brace: no skin at the {pad} pad's level {lv:.2f}; "
                                 f"the skin spans levels {level.min():.2f}..{level.max():.2f}")
            # the band's centre weighted smoothly by height (a plain mean jumps when a node enters
            # or leaves the band, which made the pad forces discontinuous in the pad's level)
            wb = np.clip(1.0 - (dl / h) ** 2, 0.0, None) ** 2
            centre = (wb[:, None] * my_c).sum(axis=0) / wb.sum()
            radius = np.linalg.norm(my_c - centre, axis=1)
            ds = da * radius
            r = np.sqrt((dl / (h / 2)) ** 2 + (ds / (w / 2)) ** 2)
            p = np.where(r < 1, np.cos(0.5 * np.pi * r) ** 2, 0.0)
            if np.count_nonzero(p) < 3:
                raise ValueError(f"three_point_brace: the {pad} pad ({h} x {w} m) covers fewer than 3 skin nodes; "
                                 "enlarge it or refine the mesh")
            f = -(p * sk.areas)[:, None] * sk.normals
            res = f.sum(axis=0)
            mag = np.linalg.norm(res)
            unit_f.append(f / mag)
            nodes_of.append(np.flatnonzero(p))
            info_pads.append({"pad": pad, "side": side, "level": float(lv), "angle_deg": float(np.degrees(ang)),
                              "size_m": [h, w], "n_nodes": int(np.count_nonzero(p)),
                              "area_m2": float(sk.areas[p > 0].sum()),
                              "centre": sk.points[np.argmax(p)].tolist(), "_unit_resultant": res / mag,
                              "_peak_per_N": float(p.max() / mag)})
        e = np.array([d["_unit_resultant"] for d in info_pads])
        share = self.ratio / self.ratio.sum()
        if self.balance == "lateral":
            r2, r3 = self.ratio[1], self.ratio[2]
            A = np.array([[e[0, 0], r2 * e[1, 0] + r3 * e[2, 0]], [1.0, r2 + r3]])
            m1, c = np.linalg.solve(A, [0.0, self.total])
            mags = np.array([m1, c * r2, c * r3])
            if np.any(mags < 0):
                raise ValueError("three_point_brace: the pads cannot balance laterally with these positions "
                                 f"(magnitudes {mags}); move the pads or use balance = 'none'")
        else:
            mags = self.total * share
        node_force = np.zeros((context.n_nodes, 3))
        groups = {}
        for k, d in enumerate(info_pads):
            node_force[sk.node_ids] += mags[k] * unit_f[k]
            groups[d["pad"]] = sk.node_ids[nodes_of[k]]
            d["force_N"] = float(mags[k])
            d["resultant_N"] = (mags[k] * e[k]).tolist()
            d["peak_pressure_kPa"] = float(mags[k] * d.pop("_peak_per_N") * 1e-3)
            d.pop("_unit_resultant")
        info = {"apex": apex, "convex_side": convex, "pads": info_pads, "total_N": float(mags.sum()),
                "shares": (mags / max(mags.sum(), 1e-300)).tolist()}
        return Loads(node_force=node_force, groups=groups, info=info)
