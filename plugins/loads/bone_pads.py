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

from exutorso.contracts import Configurable, Option
from exutorso.mechanics.loads import LinearInParameters, LoadContext, Loads

THORACIC = tuple(f"T{i}" for i in range(1, 13))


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


class BonePads(LinearInParameters, Configurable):
    kind = "load"
    name = "bone_pads"
    version = "0.1.0"
    options = {
        "total_N": Option(250.0, "total brace force, the sum of the pad forces", unit="N", range=(0.0, None)),
        "ratio": Option([2.0, 1.0, 1.0], "pad forces main : upper : lower; the main pad balances the two counter "
                        "pads (main = upper + lower)", unit="-", length=3, range=(0.0, None)),
        "apex": Option("", "apical vertebra of the main thoracic curve ('': the vertebra farthest from the T1-T12 "
                       "chord)", choices=("",) + THORACIC),
        "side": Option("auto", "convex side of the main curve, where the main pad pushes ('auto': from the spine)",
                       choices=("auto", "left", "right")),
        "main_offsets": Option([-1, 0, 1], "levels of the main pad's ribs relative to the apex"),
        "upper_ribs": Option([3, 4, 5], "ribs of the upper counter pad (concave side)", range=(1, 12)),
        "direction_deg": Option(0.0, "push turned from lateral towards anterior in the transverse plane",
                                unit="deg"),
        "contact": Option("coronal", "where each pad force acts on a bone: 'coronal', the most lateral surface point "
                          "near the coronal plane through the spine (no axial torque); 'support', the surface "
                          "point facing the pad", choices=("coronal", "support")),
        "coronal_band_m": Option(0.01, "half-width of the band about the coronal plane searched for the contact "
                                 "point", unit="m", range=(0.0, None), bounds="()"),
    }
    parameters = {"total_N": options["total_N"].parameter(range=(0.0, 1e4))}
    parameter_attributes = {"total_N": "total"}

    def configure(self, total_N, ratio, apex, side, main_offsets, upper_ribs, direction_deg, contact,
                  coronal_band_m):
        self.contact, self.band = contact, float(coronal_band_m)
        ratio = np.asarray(ratio, dtype=float)
        if ratio.sum() <= 0:
            raise ValueError(f"bone_pads: ratio = {list(ratio)} must be three non-negative numbers (main, upper, lower), "
                             "not all zero")
        if ratio[0] != ratio[1] + ratio[2]:
            raise ValueError(f"bone_pads: ratio = {list(ratio)}: the main pad must balance the two counter pads "
                             "(main = upper + lower)")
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
