"""A 3-point brace applied directly to bones: the paper's early approximation.

Three pads (docs/theory.md, "Loads and supports"):

* main pad: on the ribs of the convex side of the main thoracic curve, at the apex and
  the levels around it, pushing towards the concave side;
* upper counter pad: on the concave-side ribs of the upper thorax (axillary pad),
  pushing towards the convex side;
* lower counter pad: on the concave side of the pelvis (trochanter/iliac pad), pushing
  towards the convex side.

The pad magnitudes are in the ratio ``ratio`` (default 2:1:1) and add up to
``total_N``; the lateral components balance exactly. Each pad's force is split equally
over its bones and applied at a surface point of each bone chosen by ``contact``:

* ``"coronal"`` (default): the most lateral point on the pad's side among the bone's
  surface points within ``coronal_band_m`` of the coronal plane through the spine at
  that level (the centre of mass of the rib's vertebra; the pelvis's own), so that a
  lateral push makes no axial torque about the spine: an idealised 3-point bending
  brace;
* ``"support"``: the support point facing the pad (the surface point farthest along
  the reverse push direction), where a real pad touches first; on the rib cage, which
  lies anterior to the spine, a lateral push there also twists the trunk.
``direction_deg`` turns the push from pure lateral towards anterior in the transverse
plane (a dorsolateral-to-ventromedial push for positive values).

Sensitivity parameter: ``total_N`` (``load.total_N`` in a case); the pad forces are
proportional to it at fixed application points, so its exact derivative is the load of a
1 N brace.
"""

from __future__ import annotations

import numpy as np

from exutorso.mechanics.loads import LinearInParameters, LoadContext, Loads


def spine_curve_side(context: LoadContext) -> tuple[str, str]:
    """(apex vertebra, convex side 'left'|'right') of the main thoracic curve, from the
    lateral deviation of the thoracic centres of mass from the T1-T12 chord."""
    names = [f"T{i}" for i in range(1, 13)]
    idx = [context.bone_names.index(n) for n in names]
    c = context.com[idx]
    a, b = c[0], c[-1]
    t = np.clip(((c - a) @ (b - a)) / np.dot(b - a, b - a), 0, 1)
    dev = c[:, 0] - (a[0] + t * (b[0] - a[0]))
    k = int(np.argmax(np.abs(dev[1:-1]))) + 1
    return names[k], ("left" if dev[k] > 0 else "right")


class BonePads(LinearInParameters):
    name = "bone_pads"
    version = "0.1.0"
    parameters = {"total_N": {"unit": "N", "default": 250.0, "range": [0.0, 1e4],
                              "description": "total brace force, the sum of the pad forces"}}
    parameter_attributes = {"total_N": "total"}
    options = {
        "total_N": 250.0,
        "ratio": [2.0, 1.0, 1.0],
        "apex": "",
        "side": "auto",
        "main_offsets": [-1, 0, 1],
        "upper_ribs": [3, 4, 5],
        "direction_deg": 0.0,
        "contact": "coronal",
        "coronal_band_m": 0.01,
    }

    def __init__(self, total_N=250.0, ratio=(2.0, 1.0, 1.0), apex="", side="auto", main_offsets=(-1, 0, 1),
                 upper_ribs=(3, 4, 5), direction_deg=0.0, contact="coronal", coronal_band_m=0.01):
        if contact not in ("coronal", "support"):
            raise ValueError(f"bone_pads: contact = {contact!r}; valid: 'coronal', 'support'")
        if coronal_band_m <= 0:
            raise ValueError(f"bone_pads: coronal_band_m = {coronal_band_m} must be > 0")
        self.contact, self.band = contact, float(coronal_band_m)
        if total_N < 0:
            raise ValueError(f"bone_pads: total_N = {total_N} must be >= 0")
        ratio = np.asarray(ratio, dtype=float)
        if ratio.shape != (3,) or np.any(ratio < 0) or ratio.sum() <= 0:
            raise ValueError(f"bone_pads: ratio = {list(ratio)} must be three non-negative numbers (main, upper, lower)")
        if ratio[0] != ratio[1] + ratio[2]:
            raise ValueError(f"bone_pads: ratio = {list(ratio)}: the main pad must balance the two counter pads "
                             "(main = upper + lower)")
        if side not in ("auto", "left", "right"):
            raise ValueError(f"bone_pads: side = {side!r}; valid: 'auto', 'left', 'right'")
        if apex and apex not in [f"T{i}" for i in range(1, 13)]:
            raise ValueError(f"bone_pads: apex = {apex!r}; give a thoracic vertebra T1..T12 or '' for automatic")
        for r in upper_ribs:
            if not 1 <= int(r) <= 12:
                raise ValueError(f"bone_pads: upper_ribs {list(upper_ribs)} must be rib numbers 1..12")
        self.total, self.ratio = float(total_N), ratio
        self.apex, self.side = apex, side
        self.main_offsets, self.upper_ribs = [int(o) for o in main_offsets], [int(r) for r in upper_ribs]
        self.direction = np.radians(direction_deg)

    def build(self, context: LoadContext) -> Loads:
        apex_auto, side_auto = spine_curve_side(context)
        apex = self.apex or apex_auto
        side = side_auto if self.side == "auto" else self.side
        s = 1.0 if side == "left" else -1.0  # +X is the subject's left
        convex, concave = ("L", "R") if side == "left" else ("R", "L")
        level = int(apex[1:])
        main_ribs = [level + o for o in self.main_offsets if 1 <= level + o <= 12]
        fractions = self.ratio / self.ratio.sum()
        pads = [
            ("main", [f"rib_{convex}{i}" for i in main_ribs], s, -s, fractions[0]),
            ("upper", [f"rib_{concave}{i}" for i in self.upper_ribs], -s, s, fractions[1]),
            ("lower", ["pelvis"], -s, s, fractions[2]),
        ]
        bones, points, forces, info = [], [], [], {"apex": apex, "convex_side": side, "pads": [],
                                                   "total_N": self.total}
        for pad, names, pad_side, push, frac in pads:
            mag = self.total * frac
            d = np.array([push * np.cos(self.direction), 0.0, np.sin(self.direction)])
            for n in names:
                b = context.bone_names.index(n)
                v = context.subject.bone(n).mesh.vertices
                if n == "pelvis":  # the iliac crest region: upper half of the pelvis
                    v = v[v[:, 1] > np.median(v[:, 1])]
                if self.contact == "support":
                    p = v[np.argmax(v @ -d)]
                else:
                    ref = n if n == "pelvis" else context.subject.rib_heads.get(n, f"T{n[5:]}")
                    z0 = context.com[context.bone_names.index(ref), 2]
                    band = v[np.abs(v[:, 2] - z0) <= self.band]
                    if len(band) == 0:
                        raise ValueError(f"bone_pads: bone {n!r} has no surface point within {self.band} m of "
                                         f"the coronal plane z = {z0:.4f} m; raise coronal_band_m")
                    p = band[np.argmax(pad_side * band[:, 0])]
                bones.append(b), points.append(p), forces.append(d * mag / len(names))
            info["pads"].append({"pad": pad, "bones": names, "force_N": mag})
        return Loads(bone=np.array(bones), bone_point=np.array(points), bone_force=np.array(forces), info=info)
