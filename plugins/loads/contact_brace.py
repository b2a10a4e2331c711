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


class ContactBrace:
    name = "contact_brace"
    version = "0.2.0"
    parameters: dict = {}  # see the module docstring: the brace acts through the contact element
    options = {
        "total_N": 250.0,
        "adjust": "strap_tension",
        "strap_tension_N": 70.0,
        "friction": 0.5,
        "friction_law": "coulomb",
        "mesh": "",
        "mesh_units": "auto",
        "liner_gap_m": 0.003,
        "trim_levels": [2.5, 19.5],
        "opening_deg": 30.0,
        "opening_angle_deg": -90.0,
        "strap_levels": [6.0, 11.0, 16.0],
        "apex": "",
        "side": "auto",
        "main_offset": 0.0,
        "main_angle_deg": 20.0,
        "main_size_m": [0.14, 0.16],
        "main_depth_m": 0.025,
        "upper_level": 0.0,
        "upper_offset": -2.0,
        "upper_angle_deg": 0.0,
        "upper_size_m": [0.12, 0.14],
        "upper_depth_m": 0.015,
        "lower_level": 0.0,
        "lower_offset": 3.0,
        "lower_angle_deg": 0.0,
        "lower_size_m": [0.12, 0.16],
        "lower_depth_m": 0.015,
        "reliefs": False,
        "relief_depth_m": 0.03,
        "penalty_pa_per_m": 2e7,
        "penalty_depth_m": 2e-4,
        "stick_penalty_pa_per_m": 2e7,
        "stick_floor_m": 1e-4,
        "hinge_stiffness_N_per_m": 1e6,
        "positioning_stiffness_N_per_m": 2e3,
        "grid_dy_m": 0.01,
        "grid_nphi": 120,
    }

    def __init__(self, **opts):
        o = dict(self.options) | opts
        checks = [
            ("total_N", o["total_N"] > 0, "must be > 0 [N]"),
            ("strap_tension_N", o["strap_tension_N"] > 0, "must be > 0 [N]"),
            ("friction", 0 <= o["friction"] <= 2, "must be in [0, 2]"),
            ("liner_gap_m", 0 <= o["liner_gap_m"] <= 0.03, "must be in [0, 0.03] m"),
            ("opening_deg", 0 < o["opening_deg"] < 120, "must be in (0, 120) deg"),
            ("penalty_pa_per_m", o["penalty_pa_per_m"] > 0, "must be > 0 [Pa/m]"),
            ("penalty_depth_m", o["penalty_depth_m"] > 0, "must be > 0 [m]"),
            ("stick_penalty_pa_per_m", o["stick_penalty_pa_per_m"] > 0, "must be > 0 [Pa/m]"),
            ("stick_floor_m", 0 <= o["stick_floor_m"] <= 1e-3, "must be in [0, 1e-3] m"),
            ("hinge_stiffness_N_per_m", o["hinge_stiffness_N_per_m"] > 0, "must be > 0 [N/m]"),
            ("positioning_stiffness_N_per_m", o["positioning_stiffness_N_per_m"] > 0, "must be > 0 [N/m]"),
            ("grid_dy_m", 0.002 <= o["grid_dy_m"] <= 0.05, "must be in [0.002, 0.05] m"),
            ("grid_nphi", isinstance(o["grid_nphi"], int) and 24 <= o["grid_nphi"] <= 720, "must be an integer in [24, 720]"),
        ]
        for key, ok, why in checks:
            if not ok:
                raise ValueError(f"contact_brace: {key} = {o[key]!r} {why}")
        if o["total_N"] > PUBLISHED_MAX_N:
            log.warning("contact_brace: total_N = %g N is above the published range of brace forces: Boston braces "
                        "measured 58 +- 18 N in all (Chase et al. 1989, Spine 14:636), and the modelling study this "
                        "tool follows cites 100-600 N", o["total_N"])
        if o["friction_law"] not in FRICTION_LAWS:
            raise ValueError(f"contact_brace: friction_law = {o['friction_law']!r}; valid: "
                             + ", ".join(repr(v) for v in FRICTION_LAWS))
        if o["adjust"] not in ("strap_tension", "none"):
            raise ValueError(f"contact_brace: adjust = {o['adjust']!r}; valid: 'strap_tension', 'none'")
        if o["side"] not in ("auto", "left", "right"):
            raise ValueError(f"contact_brace: side = {o['side']!r}; valid: 'auto', 'left', 'right'")
        if o["apex"] and o["apex"] not in VERTEBRAE:
            raise ValueError(f"contact_brace: apex = {o['apex']!r}; give T1..L5 or '' for the main curve's apex")
        if o["mesh_units"] not in BRACE_UNITS:
            raise ValueError(f"contact_brace: mesh_units = {o['mesh_units']!r}; valid: "
                             + ", ".join(repr(u) for u in BRACE_UNITS))
        tl = o["trim_levels"]
        if len(tl) != 2 or not -2.0 <= tl[0] < tl[1] <= 22.0:
            raise ValueError(f"contact_brace: trim_levels = {list(tl)} must be [top, bottom] vertebral levels "
                             "(1 = T1 ... 17 = L5, 18.5 about the pelvis) with top < bottom")
        for k in ("main", "upper", "lower"):
            sz = o[f"{k}_size_m"]
            if len(sz) != 2 or min(sz) <= 0:
                raise ValueError(f"contact_brace: {k}_size_m = {list(sz)} must be [height, width] > 0 in metres")
            if not 0 <= o[f"{k}_depth_m"] <= 0.08:
                raise ValueError(f"contact_brace: {k}_depth_m = {o[k + '_depth_m']} must be in [0, 0.08] m")
        if len(o["strap_levels"]) < 1:
            raise ValueError("contact_brace: strap_levels must name at least one strap level")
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
                            o[f"{k}_depth_m"]))
            if o["reliefs"]:
                pads.append(Pad(f"{k}_relief", levels[k], float(np.angle(np.exp(1j * (theta + np.pi)))),
                                tuple(1.2 * np.asarray(o[f"{k}_size_m"])), -o["relief_depth_m"]))
        curve.update({"brace_apex_level": apex_level, "brace_convex_side": convex})
        return pads, curve

    def build(self, context: LoadContext) -> Loads:
        o = self.o
        if context.skin is None or context.skin_surface is None:
            raise ValueError("contact_brace touches the skin: enable the soft tissue (tissue.enabled = true)")
        pads, curve = self.design(context)
        kw = dict(liner_gap=o["liner_gap_m"], trim_levels=tuple(o["trim_levels"]), opening_deg=o["opening_deg"],
                  opening_angle_deg=o["opening_angle_deg"], strap_levels=tuple(o["strap_levels"]),
                  grid_dy=o["grid_dy_m"], grid_nphi=o["grid_nphi"])
        inner = None
        if o["mesh"]:
            inner = read_brace_radius(context.base_dir / o["mesh"], o["mesh_units"], context.skin_surface,
                                      context.bone_names, context.com, tuple(o["trim_levels"]), o["grid_dy_m"],
                                      o["grid_nphi"])
            pads = [p for p in pads if False]  # a brace read from a file carries its own pads
        shape = design_brace(context.skin_surface, context.bone_names, context.com, pads, inner_radius=inner, **kw)
        sk = context.skin
        y = sk.points[:, 1]
        lo, hi = shape.y_range
        near = np.flatnonzero((y > lo - 0.03) & (y < hi + 0.03))
        if len(near) == 0:
            raise ValueError("contact_brace: no skin node lies between the trim lines")
        P = len(near)
        pair_node = np.concatenate([sk.node_ids[near], sk.node_ids[near]])
        pair_half = np.repeat([0, 1], P)
        pair_area = np.concatenate([sk.areas[near], sk.areas[near]])
        c0 = []
        for h, rng in zip(shape.halves, shape.half_ranges):
            V, _ = h.mesh(0.0, shape.y_range, rng)
            c0.append(V.mean(axis=0))
        c0 = np.array(c0)
        links = self._links(shape, c0)
        contact = BraceContact(shape=shape, c0=c0, pair_node=pair_node, pair_half=pair_half, pair_area=pair_area,
                               k_n=o["penalty_pa_per_m"], eps=o["penalty_depth_m"], k_t=o["stick_penalty_pa_per_m"],
                               mu=o["friction"], links=links, strap_tension=o["strap_tension_N"],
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
                          "size_m": list(p.size), "depth_m": p.depth} for p in pads],
                "skin_levels": [float(level.min()), float(level.max())]}
        return Loads(contact=contact, info=info)

    def _links(self, shape, c0) -> PointLink:
        o = self.o
        ba, bb, Xa, Xb, kind, val = [], [], [], [], [], []
        for X in shape.hinge_points:
            ba.append(0), bb.append(1), Xa.append(X), Xb.append(X), kind.append(0), val.append(o["hinge_stiffness_N_per_m"])
        for a, b in shape.strap_points:
            ba.append(0), bb.append(1), Xa.append(a), Xb.append(b), kind.append(1), val.append(o["strap_tension_N"])
        for h in (0, 1):
            for off in ([0.0, 0.1, 0.0], [0.0, -0.1, 0.0], [0.05, 0.0, 0.05]):
                X = c0[h] + np.array(off)
                ba.append(h), bb.append(-1), Xa.append(X), Xb.append(X), kind.append(2)
                val.append(o["positioning_stiffness_N_per_m"])
        return PointLink(np.array(ba), np.array(bb), np.array(Xa), np.array(Xb), np.array(kind), np.array(val, float))
