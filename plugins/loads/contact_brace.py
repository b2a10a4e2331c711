"""A Boston-type brace shell in frictional contact with the skin (the paper's brace, section
2.6 and 4.1): the brace is a shape, its skin forces come out of the contact solve.

The shell is generated from the subject's skin (:func:`exutorso.mechanics.brace.design_brace`) or
read from a mesh file (``mesh``), split into two rigid halves hinged at the front and
closed by straps across the posterior opening; the contact law, friction and links are in
:mod:`exutorso.mechanics.contact`. The default design follows the subject's curve as an orthotist
would: the main curve is the one of the largest Cobb angle at rest (thoracic or
thoracolumbar/lumbar); the main pad sits on its convex side at its apex, turned
``main_angle_deg`` posteriorly from lateral (over the rib hump; Chou et al. 2012 found the
best correction with the apical pad turned about 20 deg posteriorly, and 85 % of the
SOSORT experts chose a dorsolateral force vector, Rigo et al. 2006); the counter pads sit
on the concave side, ``upper_offset`` levels above the upper end vertebra and
``lower_offset`` levels below the lower end vertebra, kept inside the trim lines.

Every design value is an option (``--set load.options.<key>=...``). ``total_N`` is the
target total normal force: the strap tension is adjusted to reach it
(``adjust = "strap_tension"``, a 1-D root find around the contact solve, starting from
``strap_tension_N``; its default of 70 N is about where the default design on the shipped
subject lands, which saves re-tensioning solves), or kept as given (``adjust = "none"``).

Friction coefficient: ``friction = 0.5`` by default. Measured coefficients of skin
against prosthetic/orthotic liner materials and fabrics lie around 0.4-0.7 (Zhang and Mak
1999, Prosthet. Orthot. Int. 23:135, in-vivo skin friction against Pelite foam, nylon and
cotton sock materials; stated here from that source's abstract, not re-checked), and a
cotton undershirt is usually worn under a brace; 0.5 is the middle of that range. Sweep it.

Sensitivity parameters: none (``parameters = {}``). The brace acts through the contact
element, not through fixed external forces, so none of its values enters ``f_ext``:
under ``sensitivity.brace = "fixed_forces"`` the skin field of the contact solution is
held fixed (that is the paper's analysis), so nothing of the brace varies; under
``"in_contact"`` the brace is held where it is and only the contact stiffness enters the
tangent. Its shape, strap tension, target force and friction change the contact solution
itself; they are design variables (``exutorso design``, adjoint gradients), or swept in a
study. A magnitude ratio of the contact field is available by carrying it as a fixed field
(the ``transfer`` scenario's ``load.scale``).
"""

from __future__ import annotations

import logging

import numpy as np

from exutorso.contracts import Configurable, Option
from exutorso.mechanics.brace import BRACE_UNITS, Pad, design_brace, read_brace_radius
from exutorso.mechanics.contact import FRICTION_LAWS, BraceContact, PointLink
from exutorso.geometry.features import cobb_angle
from exutorso.mechanics.loads import LoadContext, Loads
from exutorso.geometry.skinmap import skin_coordinates
from exutorso.geometry.subject import VERTEBRAE

log = logging.getLogger(__name__)


def main_curve(context: LoadContext) -> dict:
    """The main curve at rest: end vertebrae of the largest frontal Cobb angle, its apex
    (largest lateral deviation of the centres of mass from the chord of the end vertebrae)
    and convex side ('left' = +X)."""
    sub = context.subject
    sup = np.array([sub.endplates[v][0] for v in VERTEBRAE])
    inf = np.array([sub.endplates[v][1] for v in VERTEBRAE])
    cobb, upper, lower = cobb_angle(sup, inf, VERTEBRAE)
    i0, i1 = sorted((VERTEBRAE.index(upper), VERTEBRAE.index(lower)))
    c = np.array([context.com[context.bone_names.index(v)] for v in VERTEBRAE])
    a, b = c[i0], c[i1]
    seg = np.arange(i0, i1 + 1)
    t = np.clip(((c[seg] - a) @ (b - a)) / max(np.dot(b - a, b - a), 1e-30), 0, 1)
    dev = c[seg, 0] - (a[0] + t * (b[0] - a[0]))
    k = int(np.argmax(np.abs(dev)))
    apex = VERTEBRAE[seg[k]]
    kind = "thoracic" if seg[k] <= VERTEBRAE.index("T11") else "thoracolumbar/lumbar"
    return {"cobb_deg": float(cobb), "upper_end": VERTEBRAE[i0], "lower_end": VERTEBRAE[i1], "apex": apex,
            "apex_level": float(seg[k] + 1), "convex_side": "left" if dev[k] > 0 else "right", "type": kind}


#: The largest total brace force of the published range [N] (a larger target gets a warning):
#: in-brace measurements of Boston braces gave 58 +- 18 N in all (Chase et al. 1989, Spine
#: 14:636); the modelling literature the paper cites uses 100-600 N.
PUBLISHED_MAX_N = 600.0


def _pad(pad: str, side: str, size: list[float], depth: float, angle: float = 0.0) -> dict[str, Option]:
    """The options of one pad: its turn from lateral, size and depth."""
    return {
        f"{pad}_angle_deg": Option(angle, f"{pad} pad ({side} side) turned from lateral towards posterior",
                                   unit="deg"),
        f"{pad}_size_m": Option(size, f"{pad} pad size [height, width]", unit="m", length=2, range=(0.0, None),
                                bounds="()"),
        f"{pad}_depth_m": Option(depth, f"{pad} pad depth, pushed in during the put-on", unit="m",
                                 range=(0.0, 0.08)),
        f"{pad}_plateau": Option(0.0, f"{pad} pad's flat top, a share of its size (0: the plain cos^2 bump; "
                                 "p: full depth out to p of the way to its edge, then the cos^2 rim)", unit="-",
                                 range=(0.0, 0.9)),
    }


def _positive(default: float, description: str, unit: str) -> Option:
    return Option(default, description, unit=unit, range=(0.0, None), bounds="()")


class ContactBrace(Configurable):
    """A Boston-type brace shell in frictional contact with the skin: the skin forces come from the contact solve."""

    kind = "load"
    name = "contact_brace"
    version = "0.4.0"
    parameters: dict = {}  # see the module docstring: the brace acts through the contact element
    options = {
        "total_N": _positive(250.0, "target total normal force of the brace on the skin", "N"),
        "adjust": Option("strap_tension", "how the target is reached: 'strap_tension' adjusts the strap tension, "
                         "'none' keeps strap_tension_N as given", choices=("strap_tension", "none")),
        "strap_tension_N": _positive(70.0, "strap tension (with adjust = 'strap_tension': where the adjustment "
                                     "starts)", "N"),
        "strap_tensions_N": Option([], "each strap's own tension, one per strap level ([]: every strap at "
                                   "strap_tension_N); given, it replaces strap_tension_N, and adjust = "
                                   "'strap_tension' scales the straps together, their ratios kept",
                                   unit="N", item=float, length=(0, None), range=(0.0, None), bounds="()"),
        "friction": Option(0.5, "friction coefficient of skin against the liner", unit="-", range=(0.0, 2.0)),
        "friction_law": Option("coulomb", "'coulomb': friction inside the Newton iteration, stick and slip joined "
                               "by a smooth blend; 'active_set': inside the Newton iteration, the unregularised "
                               "law (semismooth Newton, the stick/slip sets as active sets); 'tresca_rounds': the "
                               "former fixed point of Tresca problems", choices=FRICTION_LAWS),
        "mesh": Option("", "a brace shell read from this mesh file, relative to the case file ('': generated from "
                       "the skin)"),
        "mesh_units": Option("auto", "length unit of the brace mesh ('auto': from its size)", choices=BRACE_UNITS),
        "liner_gap_m": Option(0.003, "gap between the skin and the generated shell's inner surface", unit="m",
                              range=(0.0, 0.03)),
        "trim_levels": Option([2.5, 19.5], "trim lines [top, bottom] in vertebral levels (1 = T1 ... 17 = L5, "
                              "18.5 about the pelvis), top < bottom", unit="level", length=2, range=(-2.0, 22.0)),
        "grid_levels": Option([], "levels [top, bottom] the shell's grid and its contact pairs span ([]: the "
                              "trim lines); a design that moves the trim lines keeps one grid and one set of pairs",
                              unit="level", length=(0, 2), range=(-2.0, 22.0)),
        "opening_deg": Option(30.0, "width of the posterior opening", unit="deg", range=(0.0, 120.0),
                              bounds="()"),
        "opening_angle_deg": Option(-90.0, "where the opening is centred, about the trunk axis (0 left, 90 "
                                    "anterior, -90 posterior)", unit="deg"),
        "strap_levels": Option([6.0, 11.0, 16.0], "vertebral levels of the straps across the opening",
                               unit="level", length=(1, None)),
        "apex": Option("", "vertebra of the main pad ('': the main curve's apex)", choices=("",) + tuple(VERTEBRAE)),
        "side": Option("auto", "convex side of the main curve, where the main pad sits ('auto': the main curve's)",
                       choices=("auto", "left", "right")),
        "main_offset": Option(0.0, "main pad's level relative to the apex (positive: caudal)", unit="level"),
        **_pad("main", "convex", [0.14, 0.16], 0.025, angle=20.0),
        "upper_level": Option(0.0, "vertebral level of the upper pad (0: upper_offset levels from the main curve's "
                              "upper end vertebra)", unit="level"),
        "upper_offset": Option(-2.0, "with upper_level = 0: the upper pad's level relative to the main curve's upper "
                               "end vertebra (positive: caudal; kept inside the trim lines)", unit="level"),
        **_pad("upper", "concave", [0.12, 0.14], 0.015),
        "lower_level": Option(0.0, "vertebral level of the lower pad (0: lower_offset levels from the main curve's "
                              "lower end vertebra)", unit="level"),
        "lower_offset": Option(3.0, "with lower_level = 0: the lower pad's level relative to the main curve's lower "
                               "end vertebra (positive: caudal; kept inside the trim lines)", unit="level"),
        **_pad("lower", "concave", [0.12, 0.16], 0.015),
        "derotation_level": Option(0.0, "vertebral level of the derotation pad (0: derotation_offset levels from the "
                                   "main pad)", unit="level"),
        "derotation_offset": Option(2.0, "with derotation_level = 0: the derotation pad's level relative to the main "
                                    "pad (positive: caudal; kept inside the trim lines)", unit="level"),
        "derotation_angle_deg": Option(50.0, "derotation pad (concave side) turned from lateral towards anterior",
                                       unit="deg"),
        "derotation_size_m": Option([0.12, 0.14], "derotation pad size [height, width]", unit="m", length=2,
                                    range=(0.0, None), bounds="()"),
        "derotation_depth_m": Option(0.0, "derotation pad depth, pushed in during the put-on (0: no derotation pad)",
                                     unit="m", range=(0.0, 0.08)),
        "derotation_plateau": Option(0.0, "derotation pad's flat top, a share of its size (as main_plateau)",
                                     unit="-", range=(0.0, 0.9)),
        "reliefs": Option(False, "an outward relief (window) opposite each pad, relief_depth_m deep (a pad's own "
                          "<pad>_relief_depth_m, when not 0, sets its relief instead)"),
        "relief_depth_m": Option(0.03, "depth of the reliefs with reliefs = true", unit="m", range=(0.0, 0.08)),
        **{f"{k}_relief_depth_m": Option(0.0, f"depth of the relief (window, 1.2 times the pad's size) opposite "
                                         f"the {k} pad, the shell pushed out (0: none, or relief_depth_m with "
                                         "reliefs = true)", unit="m", range=(0.0, 0.08))
           for k in ("main", "upper", "lower")},
        "penalty_pa_per_m": _positive(2e7, "normal contact stiffness k_n (the compliance of the foam liner)",
                                      "Pa/m"),
        "penalty_depth_m": _positive(2e-4, "regularisation depth eps of the normal contact", "m"),
        "stick_penalty_pa_per_m": _positive(2e7, "tangential stiffness k_t of sticking pairs (the liner's "
                                            "tangential compliance)", "Pa/m"),
        "stick_floor_m": Option(1e-4, "least elastic slip s_floor before a pair slides (pre-sliding of the liner)",
                                unit="m", range=(0.0, 1e-3)),
        "hinge_stiffness_N_per_m": _positive(1e6, "stiffness of the anterior hinge joining the two halves", "N/m"),
        "positioning_stiffness_N_per_m": _positive(2e3, "stiffness of the soft springs that hold the halves in "
                                                   "place against rigid motion", "N/m"),
        "grid_dy_m": Option(0.01, "height step of the shell's radial grid", unit="m", range=(0.002, 0.05)),
        "grid_nphi": Option(120, "angular samples of the shell's radial grid", range=(24, 720)),
    }

    def configure(self, **o):
        if o["total_N"] > PUBLISHED_MAX_N:
            log.warning("contact_brace: total_N = %g N is above the published range of brace forces: Boston braces "
                        "measured 58 +- 18 N in all (Chase et al. 1989, Spine 14:636), and the modelling study this "
                        "tool follows cites 100-600 N", o["total_N"])
        tl = o["trim_levels"]
        if not tl[0] < tl[1]:
            raise ValueError(f"contact_brace: trim_levels = {list(tl)} must be [top, bottom] vertebral levels "
                             "(1 = T1 ... 17 = L5, 18.5 about the pelvis) with top < bottom")
        gl = o["grid_levels"]
        if gl and not (len(gl) == 2 and gl[0] <= tl[0] < tl[1] <= gl[1]):
            raise ValueError(f"contact_brace: grid_levels = {list(gl)} must be [top, bottom] levels spanning the "
                             f"trim lines {list(tl)} (or [] for the trim lines)")
        st = o["strap_tensions_N"]
        if len(st) not in (0, len(o["strap_levels"])):
            raise ValueError(f"contact_brace: strap_tensions_N = {list(st)} has {len(st)} tensions for "
                             f"{len(o['strap_levels'])} straps (strap_levels = {list(o['strap_levels'])}); give one "
                             "per strap, or [] for every strap at strap_tension_N")
        self.o = o

    def design(self, context: LoadContext) -> tuple[list[Pad], dict]:
        """The pads of the default (or configured) design and the main curve it follows."""
        o = self.o
        curve = main_curve(context)
        apex_level = float(VERTEBRAE.index(o["apex"]) + 1) if o["apex"] else curve["apex_level"]
        convex = curve["convex_side"] if o["side"] == "auto" else o["side"]
        concave = "left" if convex == "right" else "right"
        t0, t1 = o["trim_levels"]
        up_end = VERTEBRAE.index(curve["upper_end"]) + 1
        lo_end = VERTEBRAE.index(curve["lower_end"]) + 1
        inside = (t0 + 0.5, t1 - 0.5)
        levels = {
            "main": apex_level + o["main_offset"],
            "upper": o["upper_level"] or float(np.clip(up_end + o["upper_offset"], *inside)),
            "lower": o["lower_level"] or float(np.clip(lo_end + o["lower_offset"], *inside)),
        }
        pads = []
        for k, side in (("main", convex), ("upper", concave), ("lower", concave)):
            ang = np.radians(o[f"{k}_angle_deg"])
            theta = -ang if side == "left" else np.pi + ang  # lateral, turned towards posterior
            pads.append(Pad(k, levels[k], float(np.angle(np.exp(1j * theta))), tuple(o[f"{k}_size_m"]),
                            o[f"{k}_depth_m"], o[f"{k}_plateau"]))
            relief = o[f"{k}_relief_depth_m"] or (o["relief_depth_m"] if o["reliefs"] else 0.0)
            if relief > 0:
                pads.append(Pad(f"{k}_relief", levels[k], float(np.angle(np.exp(1j * (theta + np.pi)))),
                                tuple(1.2 * np.asarray(o[f"{k}_size_m"])), -relief))
        lv = o["derotation_level"] or float(np.clip(levels["main"] + o["derotation_offset"], *inside))
        if o["derotation_depth_m"] > 0:  # on the concave side, turned towards anterior: with the main pad
            # (convex, posterolateral) a couple about the trunk axis against the curve's rotation
            ang = np.radians(o["derotation_angle_deg"])
            theta = ang if concave == "left" else np.pi - ang
            pads.append(Pad("derotation", lv, float(np.angle(np.exp(1j * theta))), tuple(o["derotation_size_m"]),
                            o["derotation_depth_m"], o["derotation_plateau"]))
        curve.update({"brace_apex_level": apex_level, "brace_convex_side": convex, "derotation_level": lv})
        return pads, curve

    def build(self, context: LoadContext) -> Loads:
        """No dead loads: the brace acts through the contact (its description in ``info``)."""
        return self.build_with_contact(context)[0]

    def build_with_contact(self, context: LoadContext) -> tuple[Loads, BraceContact]:
        """The brace in contact with the skin (``Model.contact``) and its description."""
        o = self.o
        if context.skin is None or context.skin_surface is None:
            raise ValueError("contact_brace touches the skin: enable the soft tissue (tissue.enabled = true)")
        pads, curve = self.design(context)
        kw = dict(liner_gap=o["liner_gap_m"], trim_levels=tuple(o["trim_levels"]), opening_deg=o["opening_deg"],
                  opening_angle_deg=o["opening_angle_deg"], strap_levels=tuple(o["strap_levels"]),
                  grid_dy=o["grid_dy_m"], grid_nphi=o["grid_nphi"], grid_levels=self._grid_levels())
        inner = None
        if o["mesh"]:
            inner = read_brace_radius(context.base_dir / o["mesh"], o["mesh_units"], context.skin_surface,
                                      context.bone_names, context.com, tuple(o["trim_levels"]), o["grid_dy_m"],
                                      o["grid_nphi"], grid_levels=self._grid_levels())
            pads = [p for p in pads if False]  # a brace read from a file carries its own pads
        shape = design_brace(context.skin_surface, context.bone_names, context.com, pads, inner_radius=inner, **kw)
        sk = context.skin
        y = sk.points[:, 1]
        lo, hi = shape.span  # (with grid levels: the pairs of the grid's span, whatever the trim lines)
        near = np.flatnonzero((y > lo - 0.03) & (y < hi + 0.03))
        if len(near) == 0:
            raise ValueError("contact_brace: no skin node lies between the trim lines")
        P = len(near)
        pair_node = np.concatenate([sk.node_ids[near], sk.node_ids[near]])
        pair_half = np.repeat([0, 1], P)
        pair_area = np.concatenate([sk.areas[near], sk.areas[near]])
        c0 = []  # (over the grid's span, so that moving a trim line within grid levels does not move it)
        for h, rng in zip(shape.halves, shape.half_ranges):
            V, _ = h.mesh(0.0, shape.span, rng)
            c0.append(V.mean(axis=0))
        c0 = np.array(c0)
        links = self._links(shape, c0)
        contact = BraceContact(shape=shape, c0=c0, pair_node=pair_node, pair_half=pair_half, pair_area=pair_area,
                               k_n=o["penalty_pa_per_m"], eps=o["penalty_depth_m"], k_t=o["stick_penalty_pa_per_m"],
                               mu=o["friction"], links=links, strap_tension=self._strap_scale(),
                               law=o["friction_law"], s_floor=o["stick_floor_m"])
        # skin nodes already inside the brace when it is put on (pads not pushed in): mid-edge
        # skin nodes of 10-node tets that lie on chords (straight-sided, or moved only part of
        # the way onto the skin: quality['curved_unsnapped']) are outside the skin where it is
        # concave and can reach past the liner gap; they are recorded and logged, not dropped
        psi0 = np.max([h.level_set(sk.points[near], 0.0)[0] for h in shape.halves], axis=0)
        inside = psi0 > 0
        if inside.any():
            log.warning("contact_brace: %d skin nodes lie inside the brace at rest (up to %.1f mm past its inner "
                        "surface); they push on it from the start of the put-on", int(inside.sum()),
                        1e3 * float(psi0.max()))
        level, angle = skin_coordinates(sk.points, context.bone_names, context.com)
        info = {"brace": {**shape.info, "source": o["mesh"] or "generated", "curve": curve},
                "rest_overlap": {"n_nodes": int(inside.sum()),
                                 "max_depth_m": float(max(psi0.max(), 0.0))},
                "target_total_normal_N": o["total_N"], "adjust": o["adjust"],
                "pads": [{"pad": p.name, "level": p.level, "angle_deg": float(np.degrees(p.angle)),
                          "size_m": list(p.size), "depth_m": p.depth, "plateau": p.plateau} for p in pads],
                "skin_levels": [float(level.min()), float(level.max())]}
        return Loads(info=info), contact

    def _grid_levels(self) -> tuple[float, float] | None:
        return tuple(self.o["grid_levels"]) or None

    def _strap_scale(self) -> float:
        """The strap tension the force target adjusts [N]: strap_tension_N, or the mean of
        strap_tensions_N (each strap then at its share of it)."""
        st = self.o["strap_tensions_N"]
        return float(np.mean(st)) if len(st) else float(self.o["strap_tension_N"])

    def _links(self, shape, c0) -> PointLink:
        o = self.o
        T = self._strap_scale()
        shares = np.asarray(o["strap_tensions_N"], float) / T if len(o["strap_tensions_N"]) else np.ones(
            len(shape.strap_points))
        ba, bb, Xa, Xb, kind, val, share = [], [], [], [], [], [], []
        for X in shape.hinge_points:
            ba.append(0), bb.append(1), Xa.append(X), Xb.append(X), kind.append(0), val.append(o["hinge_stiffness_N_per_m"])
            share.append(1.0)
        for (a, b), w in zip(shape.strap_points, shares):
            ba.append(0), bb.append(1), Xa.append(a), Xb.append(b), kind.append(1), val.append(w * T)
            share.append(float(w))
        for h in (0, 1):
            for off in ([0.0, 0.1, 0.0], [0.0, -0.1, 0.0], [0.05, 0.0, 0.05]):
                X = c0[h] + np.array(off)
                ba.append(h), bb.append(-1), Xa.append(X), Xb.append(X), kind.append(2)
                val.append(o["positioning_stiffness_N_per_m"])
                share.append(1.0)
        return PointLink(np.array(ba), np.array(bb), np.array(Xa), np.array(Xb), np.array(kind), np.array(val, float),
                         share=np.array(share))
