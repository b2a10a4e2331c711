"""A 3-point brace as pressure pads on the skin (the paper's loading, docs/theory.md, "Loads and supports").

Three pads placed in anatomical terms on the skin of the tissue mesh
(:mod:`exutorso.geometry.skinmap`: vertebral level and angle around the trunk):

* main pad: at the apex of the main curve (``main_offset`` levels caudal), on its convex
  side, turned ``main_angle_deg`` from lateral towards posterior (over the rib hump);
* upper counter pad at level ``upper_level`` and lower counter pad at ``lower_level``, on
  the concave side.

The default design follows the subject's main curve, as the contact brace's does
(``contact_brace.main_curve``: the curve of the largest frontal Cobb angle at rest, its
end vertebrae, apex and convex side), so a thoracolumbar/lumbar subject (Lenke 5) gets its
main pad at its lumbar apex, not on its compensating thoracic curve:

* ``apex = ""``: for a thoracic main curve, the thoracic vertebra farthest laterally
  from the T1-T12 chord and its side (the rule of version 0.1, kept so that thoracic cases
  keep their pads; it can differ by one level from the apex measured from the chord of
  the end vertebrae); for a thoracolumbar/lumbar main curve, that curve's apex and convex
  side. ``apex`` may name any vertebra T1-L5: the model's skin covers every level (about
  -3 to 23) and the pad scenario has no trim lines. (A real TLSO reaches about T6-T7;
  a higher apex needs a superstructure. That is a design choice, not checked here.)
* ``upper_level = 0`` / ``lower_level = 0`` (the defaults): ``upper_offset`` levels above
  the main curve's upper end vertebra and ``lower_offset`` levels below its lower end
  vertebra (-2 and +3, as the contact brace), kept in levels [1, 18] (T1 to the top of the
  pelvis). For the Lenke-1 subject (T5-T12) that is levels 3 and 15, the fixed defaults
  of version 0.1; for Lenke 5 (T10-L3), levels 8 and 18 (over the iliac crest, where a
  Boston brace takes its lower counter force for a lumbar curve). A non-zero level is
  used as given (in [0.5, 20]: the skin reaches about level 23, and 19-20 is
  the trochanteric region of a Boston brace's pelvic section).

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

from exutorso.contracts import Configurable, Option
from exutorso.mechanics.loads import LinearInParameters, LoadContext, Loads
from exutorso.geometry.skinmap import mean_level_spacing, skin_coordinates
from exutorso.geometry.subject import VERTEBRAE

from .bone_pads import spine_curve_side
from .contact_brace import main_curve

#: levels a counter pad may take when placed from the curve: T1 to the top of the pelvis
COUNTER_LEVELS = (1.0, 18.0)


def _size(pad: str, default: list[float]) -> Option:
    return Option(default, f"{pad} pad size [height, width]", unit="m", length=2, range=(0.0, None), bounds="()")


def _level(pad: str) -> Option:
    return Option(0.0, f"vertebral level of the {pad} pad (1 = T1, 17 = L5, about 18.5 the pelvis): 0 places it "
                  f"from the main curve's {pad} end vertebra, else a level in [0.5, 20]", unit="level")


def _offset(pad: str, default: float) -> Option:
    return Option(default, f"with {pad}_level = 0: the {pad} pad's level relative to the main curve's {pad} end "
                  "vertebra (positive: caudal; kept in levels [1, 18])", unit="level", range=(-8.0, 8.0))


def _angle(pad: str, side: str) -> Option:
    return Option(0.0, f"{pad} pad ({side} side) turned from lateral towards posterior", unit="deg")


class SkinThreePointBrace(LinearInParameters, Configurable):
    kind = "load"
    name = "three_point_brace"
    version = "0.2.0"
    options = {
        "total_N": Option(250.0, "total brace force, the sum of the pad resultants", unit="N", range=(0.0, None)),
        "ratio": Option([2.0, 1.0, 1.0], "pad resultants main : upper : lower (with balance = 'lateral' only "
                        "upper : lower is kept)", unit="-", length=3, range=(0.0, None), bounds="()"),
        "apex": Option("", "vertebra of the main pad ('': the main curve's apex)", choices=("",) + tuple(VERTEBRAE)),
        "side": Option("auto", "convex side of the main curve, where the main pad pushes ('auto': the main "
                       "curve's)", choices=("auto", "left", "right")),
        "main_offset": Option(0.0, "main pad's level relative to the apex (positive: caudal)", unit="level"),
        "main_angle_deg": _angle("main", "convex"),
        "main_size_m": _size("main", [0.10, 0.12]),
        "upper_level": _level("upper"),
        "upper_offset": _offset("upper", -2.0),
        "upper_angle_deg": _angle("upper", "concave"),
        "upper_size_m": _size("upper", [0.08, 0.10]),
        "lower_level": _level("lower"),
        "lower_offset": _offset("lower", 3.0),
        "lower_angle_deg": _angle("lower", "concave"),
        "lower_size_m": _size("lower", [0.10, 0.12]),
        "balance": Option("lateral", "'lateral': the main pad's share makes the brace's lateral resultant vanish; "
                          "'none': the shares of ratio", choices=("lateral", "none")),
    }
    parameters = {"total_N": options["total_N"].parameter(range=(0.0, 1e4))}
    parameter_attributes = {"total_N": "total"}

    def configure(self, total_N, ratio, apex, side, main_offset, main_angle_deg, main_size_m, upper_level,
                  upper_offset, upper_angle_deg, upper_size_m, lower_level, lower_offset, lower_angle_deg,
                  lower_size_m, balance):
        ratio = np.asarray(ratio, dtype=float)
        for nm, lv in (("upper_level", upper_level), ("lower_level", lower_level)):
            if not (lv == 0.0 or 0.5 <= lv <= 20.0):
                raise ValueError(f"three_point_brace: {nm} = {lv} must be a vertebral level in [0.5, 20] "
                                 "(1 = T1, 17 = L5, about 18.5 the pelvis), or 0 to place it from the main curve")
        self.counter = {"upper": (float(upper_level), float(upper_offset)),
                        "lower": (float(lower_level), float(lower_offset))}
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
        curve = main_curve(context)
        if curve["type"] == "thoracic":
            apex_auto, side_auto = spine_curve_side(context)
        else:
            apex_auto, side_auto = curve["apex"], curve["convex_side"]
        apex = self.apex or apex_auto
        ends = {"upper": VERTEBRAE.index(curve["upper_end"]) + 1, "lower": VERTEBRAE.index(curve["lower_end"]) + 1}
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
            elif lv == 0.0:  # placed from the main curve's end vertebra
                lv = float(np.clip(ends[pad] + self.counter[pad][1], *COUNTER_LEVELS))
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
        info = {"apex": apex, "convex_side": convex, "pads": info_pads,
                "curve": {k: curve[k] for k in ("type", "upper_end", "lower_end", "apex", "convex_side", "cobb_deg")}, "total_N": float(mags.sum()),
                "shares": (mags / max(mags.sum(), 1e-300)).tolist()}
        return Loads(node_force=node_force, groups=groups, info=info)
