"""Brace design by adjoint gradients: pads and straps optimised for the 3D correction under
force and pressure limits (``exutorso design CASE --out DIR``, :func:`exutorso.api.design`).

The design ``d`` is a vector of load options of the brace scenario (pad levels, angles,
sizes, depths, force shares, the total force of the pads, the strap tension of the contact
brace). At the equilibrium ``g(x(d), d) = 0`` (``g = dPi/dx`` on the free coordinates, ``K =
dg/dx`` the engine's exact tangent) a measure ``m(x, d)`` has the total derivative

    dm/dd = dm/dd|_x - lambda^T dg/dd|_x,      K lambda = (dm/dx)^T

one adjoint solve per measure (with one factorisation of ``K`` for all of them). The
explicit partials at the fixed state are central differences of the residual and of the
measure: the loads are rebuilt at ``d +- h e_j`` (no re-solve), which for the pads changes
the dead nodal forces and for the contact brace the pads of its inner surface (and the
strap tension of its links). ``dm/dx``: complex step on the bone angles (spinal angles) and
on the local coordinates of each contact pair (contact forces and pressures).

Measures (all smooth; degrees, newtons, kilopascals):

* ``cobb``: the Cobb angle in the brace. The reported Cobb angle
  (:func:`exutorso.geometry.features.cobb_angle`) picks its end vertebrae by a maximum over all pairs,
  which is not differentiable. ``design.cobb = "soft_max"`` (default): a
  Kreisselmeier-Steinhauser soft maximum of the frontal angles of every pair (superior
  endplate of the upper vertebra, inferior endplate of the lower one; ``|.|`` smoothed),
  ``rho = cobb_rho_per_deg`` (default 2 / deg: at most ``log(136) / rho = 2.5`` deg above
  the maximum, less when one pair dominates); ``"fixed_ends"``: the angle between the **end
  vertebrae of the rest state**, signed positive at rest (``cobb_fixed_ends``, always
  reported). An optimiser can make the fixed-ends angle small by moving the curve's
  ends (measured on the pad case: 2.96 deg between T5 and T12 with the largest angle still
  26.0 deg, between T1 and L3), which is why the soft maximum is the default;
* ``apical_rotation``: the axial rotation of the rest apical vertebra (Stokes-type projected
  angle of :func:`exutorso.geometry.features.axial_rotation`), signed positive at rest;
* ``kyphosis`` (T4 superior - T12 inferior) and ``lordosis`` (L1 superior - L5 inferior):
  sagittal angles of :func:`exutorso.geometry.features.sagittal_angle`, signed positive at rest;
* ``score``: the weighted 3D correction score
  ``w_c cobb / cobb_rest + w_r rot / rot_rest + w_k ((kyph - kyph_rest) / s)^2 + w_l ((lord
  - lord_rest) / s)^2`` with ``s = sagittal_scale_deg``;
* ``sagittal``: ``(kyph - kyph_rest)^2 + (lord - lord_rest)^2`` [deg^2];
* ``total_force``: the brace's total force: the sum of the pad resultants (pads) or the total
  normal contact force (contact brace) [N];
* ``pressure_ks``: the peak skin pressure as a Kreisselmeier-Steinhauser aggregate
  ``KS = (1 / rho) log sum_i exp(rho p_i)`` of the nodal pressures (pads: ``|f_i| / a_i``;
  contact: the penalty pressure of every contact pair) [kPa]. ``KS >= max p`` and
  ``KS - max p <= log(n) / rho``, so a KS constraint is a (slightly) conservative peak
  constraint; ``rho = ks_rho_per_kPa`` (default 1 / kPa). ``peak_pressure`` (the raw
  maximum) is reported beside it.

Constraints: ``total_force <= budget_N`` (default 250 N), ``pressure_ks <=
pressure_limit_kPa``, ``|kyphosis - rest|`` and ``|lordosis - rest| <= sagittal_tolerance_deg``
(0 switches them off), and every variable within its bounds (anatomical bounds: see
:func:`default_variables`).

Default pressure limit: **30 kPa**, the upper end of the pad pressures of braces, "of the
order of 5-30 kPa" (docs/anatomy.md, "Brace forces and pressures"; tagged there as general
knowledge not re-checked against a source; the only pressure read in a source there is
7.5 kPa mean over 164 cm^2 of a 2:1:1 pad FE model). It is a case option: set
``design.pressure_limit_kPa``.

Friction (contact brace). The contact equilibrium is path dependent: the anchors of the
friction law are a history (:mod:`exutorso.mechanics.contact`). With Coulomb friction inside
Newton (the default ``friction_law``) the gradient computed here is that of the equilibrium
with the anchors it was solved from held (:func:`solved_history`, before the return mapping
moves the anchors of slipping pairs onto their slip cones): the consistent tangent of the
Coulomb law, not symmetric, so the adjoint solves with ``K^T``. With the former
``"tresca_rounds"`` law it is that of the final Tresca problem with the thresholds frozen
(sticking pairs elastic, slipping pairs at their fixed thresholds); a Coulomb re-solve
differs from it to first order by ``mu dN/dd`` on the slipping pairs, which the check
reports. Either is checked against central differences of full nonlinear solves from the
base equilibrium with the history held (``check_fd``). Without friction (``friction =
0``) the two coincide.

The optimiser (scipy ``minimize``, SLSQP by default, on the variables scaled to [0, 1])
solves each new design from the previous converged equilibrium (a warm start; for the
contact brace a re-fit of the brace already on, with its friction state, as in
:func:`exutorso.solve.fitting.put_on`). A contact brace whose warm-started re-fit fails is
re-fitted along the design step in halves (:func:`solve_by_halves`: up to two halvings,
each intermediate design a full solve, counted). A solve that still fails is not used: the point gets an
objective above every one seen and violated constraints, so the line search steps back,
and it is recorded as rejected in the history.
"""

from __future__ import annotations

import copy
import csv
import io
import math
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .mechanics.brace import cs_atan2
from .case import Case, CaseError, closest, dumps_toml
from .solve.equilibrium import SolveSettings, spine_angles, rest_state
from .mechanics.rotations import rxyz
from .geometry.subject import VERTEBRAE

#: Default peak skin pressure limit [kPa] (see the module docstring for the source).
DEFAULT_PRESSURE_LIMIT_KPA = 30.0

OBJECTIVES = ("cobb", "apical_rotation", "score", "sagittal")
SPINE_MEASURES = ("cobb", "apical_rotation", "kyphosis", "lordosis")
#: every spinal measure (the fixed-ends Cobb angle reported beside the one the design uses)
SPINE_ALL = (*SPINE_MEASURES, "cobb_fixed_ends")
SCENARIOS = ("three_point_brace", "contact_brace")

#: The ``[design]`` table: key -> default.
DEFAULTS: dict[str, Any] = {
    "objective": "cobb",
    "cobb": "soft_max",
    "cobb_rho_per_deg": 2.0,
    "weights": {"cobb": 1.0, "apical_rotation": 0.5, "kyphosis": 0.25, "lordosis": 0.25},
    "sagittal_scale_deg": 5.0,
    "budget_N": 250.0,
    "pressure_limit_kPa": DEFAULT_PRESSURE_LIMIT_KPA,
    "ks_rho_per_kPa": 1.0,
    "sagittal_tolerance_deg": 5.0,
    "method": "SLSQP",
    "max_iterations": 20,
    "tolerance": 1e-4,
    "fd_rel_step": 1e-3,
    "variables": {},
}

#: Design variables per scenario: option key (``key[i]`` an element of a list option) -> kind.
VARIABLE_KINDS: dict[str, dict[str, str]] = {
    "three_point_brace": {
        "main_offset": "level", "upper_level": "level", "lower_level": "level",
        "main_angle_deg": "angle", "upper_angle_deg": "angle", "lower_angle_deg": "angle",
        **{f"{p}_size_m[{i}]": "size" for p in ("main", "upper", "lower") for i in (0, 1)},
        **{f"ratio[{i}]": "share" for i in range(3)},
        "total_N": "force",
    },
    "contact_brace": {
        "main_offset": "level", "upper_level": "level", "lower_level": "level",
        "main_angle_deg": "angle", "upper_angle_deg": "angle", "lower_angle_deg": "angle",
        **{f"{p}_size_m[{i}]": "size" for p in ("main", "upper", "lower") for i in (0, 1)},
        **{f"{p}_depth_m": "depth" for p in ("main", "upper", "lower")},
        "strap_tension_N": "force",
    },
}

#: Variables of a case without ``design.variables``.
DEFAULT_VARIABLES = {
    "three_point_brace": ["main_offset", "main_angle_deg", "upper_level", "lower_level", "ratio[1]", "total_N"],
    "contact_brace": ["main_offset", "main_angle_deg", "main_depth_m", "upper_level", "lower_level",
                      "upper_depth_m", "lower_depth_m", "strap_tension_N"],
}


def solved_history(eq):
    """The friction history a contact equilibrium was solved with: thresholds, anchors and
    tangent planes of its last Tresca problem, before the return mapping of the anchors
    (``Equilibrium.engine["contact_fixed_point"]["solved_history"]``; else the stored
    ``contact_history``)."""
    h = eq.engine.get("contact_fixed_point", {}).get("solved_history")
    return h if h is not None else eq.engine["contact_history"]


class DesignError(CaseError):
    """An invalid ``[design]`` table or design run."""


# ------------------------------------------------------------------ the [design] table
def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def validate_table(table: dict[str, Any], scenario: str, where: str) -> dict[str, Any]:
    """The ``[design]`` table with every default filled in; :class:`DesignError` naming the
    file, the key and what would be valid otherwise."""
    if not isinstance(table, dict):
        raise DesignError(f"{where}: design must be a table")
    for k in table:
        if k not in DEFAULTS:
            raise DesignError(f"{where}: unknown key design.{k}{closest(k, DEFAULTS)}; valid keys: {sorted(DEFAULTS)}")
    out = copy.deepcopy(DEFAULTS)
    for k, v in table.items():
        if k in ("weights", "variables"):
            if not isinstance(v, dict):
                raise DesignError(f"{where}: design.{k} must be a table")
            out[k] = dict(out[k]) | dict(v) if k == "weights" else dict(v)
        else:
            out[k] = v
    if out["objective"] not in OBJECTIVES:
        raise DesignError(f"{where}: design.objective = {out['objective']!r}; valid: "
                          + ", ".join(repr(o) for o in OBJECTIVES))
    for k, v in out["weights"].items():
        if k not in SPINE_MEASURES:
            raise DesignError(f"{where}: unknown weight design.weights.{k}{closest(k, SPINE_MEASURES)}; valid: "
                              f"{list(SPINE_MEASURES)}")
        if not _num(v) or v < 0:
            raise DesignError(f"{where}: design.weights.{k} = {v!r} must be a number >= 0")
    positive = ("sagittal_scale_deg", "budget_N", "pressure_limit_kPa", "ks_rho_per_kPa", "tolerance")
    for k in positive:
        if not _num(out[k]) or out[k] <= 0:
            raise DesignError(f"{where}: design.{k} = {out[k]!r} must be a number > 0")
    if not _num(out["sagittal_tolerance_deg"]) or out["sagittal_tolerance_deg"] < 0:
        raise DesignError(f"{where}: design.sagittal_tolerance_deg = {out['sagittal_tolerance_deg']!r} must be "
                          ">= 0 (0: no sagittal constraints)")
    if not _num(out["fd_rel_step"]) or not 0 < out["fd_rel_step"] < 0.1:
        raise DesignError(f"{where}: design.fd_rel_step = {out['fd_rel_step']!r} must be in (0, 0.1) "
                          "(a fraction of each variable's range)")
    if out["cobb"] not in ("soft_max", "fixed_ends"):
        raise DesignError(f"{where}: design.cobb = {out['cobb']!r}; valid: 'soft_max' (a smooth maximum over all "
                          "pairs of vertebrae), 'fixed_ends' (between the end vertebrae of the rest state)")
    if not _num(out["cobb_rho_per_deg"]) or out["cobb_rho_per_deg"] <= 0:
        raise DesignError(f"{where}: design.cobb_rho_per_deg = {out['cobb_rho_per_deg']!r} must be a number > 0")
    out["cobb_rho_per_deg"] = float(out["cobb_rho_per_deg"])
    if out["method"] not in ("SLSQP", "trust-constr"):
        raise DesignError(f"{where}: design.method = {out['method']!r}; valid: 'SLSQP', 'trust-constr'")
    mi = out["max_iterations"]
    if not isinstance(mi, int) or isinstance(mi, bool) or mi < 1:
        raise DesignError(f"{where}: design.max_iterations = {mi!r} must be an integer >= 1")
    for k in ("sagittal_scale_deg", "budget_N", "pressure_limit_kPa", "ks_rho_per_kPa", "tolerance",
              "sagittal_tolerance_deg", "fd_rel_step"):
        out[k] = float(out[k])
    out["weights"] = {k: float(v) for k, v in out["weights"].items()}
    if scenario not in SCENARIOS:
        raise DesignError(f"{where}: design needs a brace load scenario (load.scenario = "
                          f"{' or '.join(repr(s) for s in SCENARIOS)}), not {scenario!r}")
    kinds = VARIABLE_KINDS[scenario]
    for name, b in out["variables"].items():
        if name not in kinds:
            raise DesignError(f"{where}: design.variables.{name}: not a design variable of {scenario!r}"
                              f"{closest(name, kinds)}; valid: {sorted(kinds)}")
        if not (isinstance(b, list) and len(b) == 2 and all(_num(v) for v in b) and b[0] < b[1]):
            raise DesignError(f"{where}: design.variables.{name} = {b!r} must be bounds [lower, upper] with "
                              "lower < upper")
        out["variables"][name] = [float(b[0]), float(b[1])]
    return out


def spec_of(case: Case) -> dict[str, Any]:
    """The resolved ``[design]`` table of a case (defaults when it has none)."""
    where = str(case.path) if case.path is not None else "<case>"
    return validate_table(case.data.get("design") or {}, case.data["load"]["scenario"], where)


# ------------------------------------------------------------------ variables
_IDX = re.compile(r"^(\w+)\[(\d)\]$")


def _split_name(name: str) -> tuple[str, int | None]:
    m = _IDX.match(name)
    return (m.group(1), int(m.group(2))) if m else (name, None)


def get_option(options: dict[str, Any], name: str) -> float:
    key, i = _split_name(name)
    return float(options[key] if i is None else options[key][i])


def set_option(options: dict[str, Any], name: str, value: float) -> None:
    key, i = _split_name(name)
    if i is None:
        options[key] = float(value)
    else:
        v = list(options[key])
        v[i] = float(value)
        options[key] = v


@dataclass
class Variable:
    """A design variable: load option ``name``, its ``kind``, bounds and start value."""

    name: str
    kind: str
    lower: float
    upper: float
    start: float

    @property
    def span(self) -> float:
        return self.upper - self.lower


def default_variables(scenario: str, options: dict[str, Any], loads_info: dict[str, Any],
                      start: dict[str, float]) -> dict[str, list[float]]:
    """Anatomical bounds of the default variables: pad levels within 2 vertebral levels of the
    start design and inside levels 1-18 (pads: T1 to the top of the pelvis) or the trim lines
    (contact brace), the main pad within 2 levels of the apex; angles from 10 deg anterior to 50 deg posterior of lateral;
    sizes 0.06-0.22 m; depths 5-45 mm; the shares of the counter pads 0.3-3 x the main
    pad's; total pad force 50-300 N; strap tension 10-300 N."""
    out: dict[str, list[float]] = {}
    if scenario == "contact_brace":
        t0, t1 = options["trim_levels"]
        lo_lv, hi_lv = t0 + 0.5, t1 - 0.5
    else:  # T1 to the top of the pelvis (the pad scenario's counter-pad levels)
        lo_lv, hi_lv = 1.0, 18.0
    for name in VARIABLE_KINDS[scenario]:
        kind = VARIABLE_KINDS[scenario][name]
        s = start[name]
        if name == "main_offset":
            b = [-2.0, 2.0]
        elif kind == "level":
            b = [max(lo_lv, s - 2.0), min(hi_lv, s + 2.0)]
        elif kind == "angle":
            b = [-10.0, 50.0]
        elif kind == "size":
            b = [0.06, 0.22]
        elif kind == "depth":
            b = [0.005, 0.045]
        elif kind == "share":
            b = [0.3, 3.0]
        elif name == "total_N":
            b = [50.0, 300.0]
        else:  # strap tension
            b = [10.0, 300.0]
        out[name] = b
    return out


# ------------------------------------------------------------------ measures
def spine_reference(model, spec: dict[str, Any] | None = None) -> dict[str, Any]:
    """The rest state's main curve (end vertebrae by the largest Cobb angle), apical vertebra
    and signs, which fix the spinal measures; which Cobb measure (``spec["cobb"]``)."""
    rest = rest_state(model)
    a0 = spine_angles(model, rest.rotation)
    spec = spec or DEFAULTS
    ref = {"upper_end": a0["upper_end"], "lower_end": a0["lower_end"], "apex": a0["apical_vertebra"],
           "cobb": spec["cobb"], "cobb_rho": spec["cobb_rho_per_deg"],
           "sign": {k: 1.0 for k in SPINE_MEASURES}}
    v = spine_values(model, np.zeros((model.n_bones, 3)), {**ref, "cobb": "fixed_ends"})
    ref["sign"] = {k: (1.0 if v[k] >= 0 else -1.0) for k in SPINE_MEASURES}
    v = spine_values(model, np.zeros((model.n_bones, 3)), ref)
    ref["rest"] = {k: abs(float(np.real(v[k]))) for k in (*SPINE_MEASURES, "cobb_fixed_ends")}
    return ref


def spine_values(model, angles, ref) -> dict[str, Any]:
    """Spinal measures [deg] at bone angles ``(n_bones, 3)`` (complex-step safe)."""
    R = rxyz(angles[model.vertebrae])
    sup = np.einsum("nij,nj->ni", R, model.endplate_sup)
    inf = np.einsum("nij,nj->ni", R, model.endplate_inf)
    i0, i1 = VERTEBRAE.index(ref["upper_end"]), VERTEBRAE.index(ref["lower_end"])
    deg = 180.0 / np.pi

    def tilt(n):  # frontal tilt of a cranial normal (features.frontal_tilt)
        return cs_atan2(n[0], n[1])

    def sag(n):  # features.sagittal_angle's angle
        return cs_atan2(n[2], n[1])

    frames = R @ model.vertebra_frames
    a = frames[VERTEBRAE.index(ref["apex"]), :, 2]
    s = ref["sign"]
    fixed = s["cobb"] * deg * (tilt(sup[i0]) - tilt(inf[i1]))
    if ref.get("cobb", "soft_max") == "soft_max":
        # KS soft maximum over every pair (upper i above lower j) of the frontal angle between the
        # superior endplate of i and the inferior endplate of j (smooth |.|): the Cobb angle of
        # features.cobb_angle, whose end vertebrae are picked by a max, made differentiable
        ts = tilt(sup.T)
        ti = tilt(inf.T)
        iu, ju = np.triu_indices(len(VERTEBRAE), k=1)
        d = deg * (ts[iu] - ti[ju])
        d = np.sqrt(d * d + 1e-6)
        rho = ref["cobb_rho"]
        mx = float(np.max(np.real(d)))
        cobb = mx + np.log(np.sum(np.exp(rho * (d - mx)))) / rho
    else:
        cobb = fixed
    return {
        "cobb": cobb,
        "cobb_fixed_ends": fixed,
        "apical_rotation": s["apical_rotation"] * deg * cs_atan2(a[0], a[2]),
        "kyphosis": s["kyphosis"] * deg * (sag(sup[VERTEBRAE.index("T4")]) - sag(inf[VERTEBRAE.index("T12")])),
        "lordosis": s["lordosis"] * deg * (sag(sup[VERTEBRAE.index("L1")]) - sag(inf[VERTEBRAE.index("L5")])),
    }


def ks(p: np.ndarray, rho: float) -> tuple[float, np.ndarray]:
    """Kreisselmeier-Steinhauser aggregate of ``p`` and its gradient (softmax weights)."""
    p = np.asarray(p, float)
    if len(p) == 0:
        return 0.0, p
    m = float(p.max())
    w = np.exp(rho * (p - m))
    sw = float(w.sum())
    return m + math.log(sw) / rho, w / sw


def _pair_pressure(C, loc):
    """``(P,)`` contact pressure [Pa] of each pair at local coordinates ``loc (P, 9)`` (node
    position, brace-half coordinates; complex-step safe)."""
    from .mechanics.contact import penalty

    x, qb = loc[:, :3], loc[:, 3:]
    p = C.c0[C.pair_half] + qb[:, :3]
    A = rxyz(qb[:, 3:])
    y = np.einsum("nji,nj->ni", A, x - p) + C.c0[C.pair_half]
    psi, g = C.level_set(y, 1.0)
    _, dPn = penalty(psi, C.k_n, C.eps)
    return dPn * np.sqrt(np.sum(g * g, axis=1))


def load_values(model, asm, q, rho: float, gradients: bool = True) -> dict[str, Any]:
    """``total_force`` [N], ``pressure_ks`` and ``peak_pressure`` [kPa] of the brace at ``q``,
    with ``dm/dq`` ``(ndof,)`` of each (zero for the dead loads of the pads; None without
    ``gradients``)."""
    L = model.loads
    C = L.contact
    if C is None:
        sk_ids, area = _skin(model)
        nf = L.node_force[sk_ids]
        p = np.linalg.norm(nf, axis=1) / area * 1e-3
        k, _ = ks(p, rho)
        z = np.zeros(asm.ndof)
        return {"total_force": (float(L.total()), z), "pressure_ks": (k, z), "peak_pressure": (float(p.max()), z)}
    loc = asm._pair_local(q)
    pres = _pair_pressure(C, loc)
    pk = pres * 1e-3
    k, w = ks(pk, rho)
    if not gradients:
        return {"total_force": (float(np.sum(C.pair_area * pres)), None), "pressure_ks": (k, None),
                "peak_pressure": (float(pk.max(initial=0.0)), None)}
    on = np.flatnonzero(pres > 0)
    dN = np.zeros((len(loc), 9))
    dK = np.zeros((len(loc), 9))
    h = 1e-30
    lc = loc[on].astype(complex)
    sub = _PairSubset(C, on)
    for c in range(9):
        li = lc.copy()
        li[:, c] += 1j * h
        d = _pair_pressure(sub, li).imag / h
        dN[on, c] = C.pair_area[on] * d
        dK[on, c] = w[on] * d * 1e-3
    gN = np.bincount(asm.c_dofs.ravel(), weights=dN.ravel(), minlength=asm.ndof)
    gK = np.bincount(asm.c_dofs.ravel(), weights=dK.ravel(), minlength=asm.ndof)
    return {"total_force": (float(np.sum(C.pair_area * pres)), gN), "pressure_ks": (k, gK),
            "peak_pressure": (float(pk.max(initial=0.0)), np.zeros(asm.ndof))}


class _PairSubset:
    """The pairs ``idx`` of a contact (what :func:`_pair_pressure` reads)."""

    def __init__(self, C, idx):
        self.c0, self.k_n, self.eps = C.c0, C.k_n, C.eps
        self.pair_half = C.pair_half[idx]
        self._C, self._idx = C, idx

    def level_set(self, y, s):
        return self._C.level_set(y, s, self._idx)


_SKIN_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _skin(model):
    key = id(model.tissue.mesh)
    if key not in _SKIN_CACHE:
        from .geometry.mesh import skin_nodes_and_normals

        ids, _, areas = skin_nodes_and_normals(model.tissue.mesh)
        _SKIN_CACHE.clear()
        _SKIN_CACHE[key] = (ids, areas)
    return _SKIN_CACHE[key]


def derived(values: dict[str, float], ref: dict[str, Any], spec: dict[str, Any]) -> dict[str, float]:
    """``score`` and ``sagittal`` from the spinal measures (and their partial derivatives
    ``d/d(measure)`` under ``"_d_score"``, ``"_d_sagittal"``)."""
    r = ref["rest"]
    w = spec["weights"]
    s = spec["sagittal_scale_deg"]
    dk, dl = values["kyphosis"] - r["kyphosis"], values["lordosis"] - r["lordosis"]
    score = (w["cobb"] * values["cobb"] / r["cobb"] + w["apical_rotation"] * values["apical_rotation"]
             / max(r["apical_rotation"], 1e-9) + w["kyphosis"] * (dk / s) ** 2 + w["lordosis"] * (dl / s) ** 2)
    d_score = {"cobb": w["cobb"] / r["cobb"], "apical_rotation": w["apical_rotation"] / max(r["apical_rotation"], 1e-9),
               "kyphosis": 2 * w["kyphosis"] * dk / s**2, "lordosis": 2 * w["lordosis"] * dl / s**2}
    return {"score": score, "sagittal": dk**2 + dl**2, "_d_score": d_score,
            "_d_sagittal": {"cobb": 0.0, "apical_rotation": 0.0, "kyphosis": 2 * dk, "lordosis": 2 * dl}}


# ------------------------------------------------------------------ the problem
@dataclass
class Point:
    """A design evaluated: its variables, model, equilibrium, measures and (on request) their
    gradients ``d measure / d variable``."""

    x: np.ndarray
    model: Any
    eq: Any
    values: dict[str, float]
    grads: dict[str, np.ndarray] = field(default_factory=dict)
    seconds: float = 0.0


class Problem:
    """The design problem of a case: the model built once, loads rebuilt per design."""

    def __init__(self, case: Case, model=None, eq=None):
        from . import api, registry
        from .mechanics.loads import LoadContext, SkinInfo
        from .geometry.mesh import skin_nodes_and_normals

        self.case = case
        self.where = str(case.path) if case.path is not None else "<case>"
        self.spec = spec_of(case)
        self.scenario = case.data["load"]["scenario"]
        if model is None:
            model = api.build(case)
        self.model0 = model
        if model.tissue is None:
            raise DesignError(f"{self.where}: design needs the soft tissue (tissue.enabled = true): the brace "
                              "loads the skin")
        ids, normals, areas = skin_nodes_and_normals(model.tissue.mesh)
        skin = SkinInfo(node_ids=ids, points=model.tissue.mesh.nodes[ids], normals=normals, areas=areas)
        self.ctx = LoadContext(subject=model.subject, bone_names=model.bone_names, com=model.com, skin=skin,
                               n_nodes=len(model.tissue.mesh.nodes), base_dir=case.base_dir,
                               skin_surface=model.tissue.skin)
        self.registry = registry
        self.options0 = copy.deepcopy(case.data["load"]["options"])
        if self.scenario == "contact_brace":
            if self.options0["mesh"]:
                raise DesignError(f"{self.where}: load.options.mesh = {self.options0['mesh']!r}: a brace read "
                                  "from a file has no pads to design; design the generated brace (mesh = '')")
            pads = {p["pad"]: p for p in model.loads.info["pads"]}
            # the counter pads' levels as placed (offsets from the curve resolved), made explicit
            self.options0["upper_level"] = float(pads["upper"]["level"])
            self.options0["lower_level"] = float(pads["lower"]["level"])
            if eq is not None and eq.converged:
                self.options0["strap_tension_N"] = float(model.loads.contact.strap_tension)
            self.options0["adjust"] = "none"
        else:  # pads: the counter pads' levels as placed from the curve (level 0) made explicit
            pads = {p["pad"]: p for p in model.loads.info["pads"]}
            for k in ("upper", "lower"):
                if not self.options0.get(f"{k}_level"):
                    self.options0[f"{k}_level"] = float(pads[k]["level"])
        start = {n: get_option(self.options0, n) for n in VARIABLE_KINDS[self.scenario]}
        bounds = self.spec["variables"] or {n: b for n, b in
                                            default_variables(self.scenario, self.options0, model.loads.info,
                                                              start).items()
                                            if n in DEFAULT_VARIABLES[self.scenario]}
        self.variables = []
        for n, (lo, hi) in bounds.items():
            s = start[n]
            if not lo <= s <= hi:
                raise DesignError(f"{self.where}: the start value {n} = {s:g} lies outside its bounds "
                                  f"design.variables.{n} = [{lo:g}, {hi:g}]")
            self.variables.append(Variable(n, VARIABLE_KINDS[self.scenario][n], lo, hi, s))
        self.ref = spine_reference(model, self.spec)
        self.engine = api.engine_of(model)
        self.settings = SolveSettings.from_case(case)
        self.n_solves = 0
        self.n_failed = 0

    # -------------------------------------------------------------- designs
    @property
    def names(self) -> list[str]:
        return [v.name for v in self.variables]

    @property
    def x0(self) -> np.ndarray:
        return np.array([v.start for v in self.variables])

    @property
    def lower(self) -> np.ndarray:
        return np.array([v.lower for v in self.variables])

    @property
    def upper(self) -> np.ndarray:
        return np.array([v.upper for v in self.variables])

    def options(self, x) -> dict[str, Any]:
        o = copy.deepcopy(self.options0)
        for v, val in zip(self.variables, x):
            set_option(o, v.name, val)
        return o

    def case_at(self, x) -> Case:
        data = copy.deepcopy(self.case.data)
        data["load"]["options"] = self.options(x)
        data["design"] = copy.deepcopy(self.spec)
        return Case(data=data, path=self.case.path)

    def scenario_at(self, x):
        return self.registry.create("load", self.scenario, self.options(x), f"{self.where} [load]",
                                    prefix="load.options.")

    def loads(self, x, scen=None):
        from .mechanics.params import with_load_values

        scen = self.scenario_at(x) if scen is None else scen
        return with_load_values(scen, self.case.data["params"]).build(self.ctx)

    def model_at(self, x):
        scen = self.scenario_at(x)
        return replace(self.model0, loads=self.loads(x, scen), case=self.case_at(x), load_scenario=scen,
                       load_context=self.ctx)

    # -------------------------------------------------------------- solves
    def solve(self, x, warm=None, frozen: bool = False):
        """The equilibrium of design ``x``: from the equilibrium ``warm`` (a :class:`Point`;
        for the contact brace the brace already on, its straps re-tensioned and its pads
        reshaped, with its friction state; ``frozen``: that friction history held, no Coulomb
        update) or, for the pads, from rest. Returns ``(model, eq)``; ``eq.converged`` False
        (or a ValueError of the scenario, re-raised as such) for a failed solve."""
        m = self.model_at(x)
        settings = replace(self.settings)
        C = m.loads.contact
        if C is not None:
            if warm is None:
                raise ValueError("design: the contact brace is solved from a brace already on (a warm start)")
            Cw = warm.model.loads.contact
            C.set_history(solved_history(warm.eq) if frozen else warm.eq.engine["contact_history"])
            C.links.T_from = float(Cw.strap_tension)
            if frozen:
                C.update_thresholds = lambda y, s=1.0, _C=C: {"threshold_change_N": 0.0,
                                                             "max_threshold_N": float(_C.threshold.max(initial=0.0))}
        if warm is not None:
            settings = replace(settings, q0=warm.eq.q, load_steps=1)
        try:
            eq = self.engine.solve(m, settings)
        finally:
            if C is not None:
                C.links.T_from = None
                if frozen:
                    del C.update_thresholds
        self.n_solves += 1
        if not eq.converged:
            self.n_failed += 1
        return m, eq

    # -------------------------------------------------------------- measures
    def values(self, m, eq) -> dict[str, float]:
        """Every measure at an equilibrium (no gradients)."""
        return self._measure(m, eq, gradients=False)[0]

    def _measure(self, m, eq, gradients: bool):
        asm = eq.engine["system"].asm
        q = eq.q
        nb = m.n_bones
        ang = np.asarray(q[: 6 * nb]).reshape(nb, 6)[:, 3:]
        sv = spine_values(m, ang, self.ref)
        vals = {k: float(np.real(v)) for k, v in sv.items()}
        C = m.loads.contact
        if C is not None:
            C.set_history(solved_history(eq))
        lv = load_values(m, asm, q, self.spec["ks_rho_per_kPa"], gradients)
        vals.update({k: v[0] for k, v in lv.items()})
        der = derived(vals, self.ref, self.spec)
        vals["score"], vals["sagittal"] = der["score"], der["sagittal"]
        if not gradients:
            return vals, None
        dq: dict[str, np.ndarray] = {}
        h = 1e-30
        for k in SPINE_ALL:
            dq[k] = np.zeros(asm.ndof)
        for i, b in enumerate(m.vertebrae):
            for a in range(3):
                angc = ang.astype(complex)
                angc[b, a] += 1j * h
                sc = spine_values(m, angc, self.ref)
                for k in SPINE_ALL:
                    dq[k][6 * b + 3 + a] = np.imag(sc[k]) / h
        for k in ("score", "sagittal"):
            dq[k] = sum(der[f"_d_{k}"][s] * dq[s] for s in SPINE_MEASURES)
        for k, (_, g) in lv.items():
            dq[k] = g
        return vals, (dq, der)

    def residual_load_part(self, m, asm, q, loads):
        """``(ndof,)`` the part of ``g = dPi/dq`` at ``q`` that the design changes, for the loads
        ``loads`` of another design at the same state: ``-T^T f_ext`` (pads) or the contact
        and link forces (contact brace), and the load measures there."""
        rho = self.spec["ks_rho_per_kPa"]
        if loads.contact is None:
            g = -asm._reduce(loads.node_force, q)
            mm = replace(m, loads=loads)
            return g, {k: v[0] for k, v in load_values(mm, asm, q, rho).items()}
        C_old = asm.contact
        Cn = loads.contact
        if not (np.array_equal(Cn.pair_node, C_old.pair_node) and np.array_equal(Cn.pair_half, C_old.pair_half)):
            raise RuntimeError("design: the contact pairs changed with the design; explicit partials need the same pairs")
        Cn.set_history(C_old.copy_history())
        asm.contact = Cn
        try:
            g = asm.contact_force(q, 1.0)
            mm = replace(m, loads=loads)
            meas = {k: v[0] for k, v in load_values(mm, asm, q, rho, gradients=False).items()}
        finally:
            asm.contact = C_old
        return g, meas

    def gradients(self, x, m, eq, names: list[str] | None = None) -> tuple[dict[str, float], dict[str, np.ndarray]]:
        """Measures and their total derivatives by the adjoint at the equilibrium ``eq`` of design
        ``x``: one factorisation of the tangent, one adjoint solve per measure, explicit
        partials by central differences of the residual and the measures (``h`` =
        ``fd_rel_step`` x 0.1 of each variable's range; the loads are rebuilt, nothing is
        re-solved)."""
        from .solve.linalg import factorize, is_symmetric, solve_unsymmetric

        names = names or ["cobb", "apical_rotation", "kyphosis", "lordosis", "score", "sagittal", "total_force",
                          "pressure_ks"]
        system = eq.engine["system"]
        asm = system.asm
        q = eq.q
        C = m.loads.contact
        if C is not None:
            C.set_history(solved_history(eq))  # the Tresca problem the equilibrium was solved as
        vals, (dq, _) = self._measure(m, eq, gradients=True)
        ft = system.free_tangent
        free = ft.free
        K = ft(q, 1.0)
        B = np.column_stack([dq[k][free] for k in names])
        if is_symmetric(K):
            F = factorize(K, "auto")
            lam = F.solve(B)
        else:  # Coulomb friction's consistent tangent: the adjoint solves with K^T
            lam = solve_unsymmetric(K.T, B)
        lam = lam.reshape(len(free), len(names))
        nv = len(self.variables)
        dg = np.zeros((len(free), nv))
        dm_explicit = {k: np.zeros(nv) for k in names}
        for j, v in enumerate(self.variables):
            h = 0.1 * self.spec["fd_rel_step"] * v.span
            parts = []
            for sgn in (1.0, -1.0):
                xs = np.array(x, float)
                xs[j] += sgn * h
                parts.append(self.residual_load_part(m, asm, q, self.loads(xs)))
            dg[:, j] = (parts[0][0] - parts[1][0])[free] / (2 * h)
            for k in ("total_force", "pressure_ks"):
                if k in dm_explicit:
                    dm_explicit[k][j] = (parts[0][1][k] - parts[1][1][k]) / (2 * h)
        if C is not None:
            C.set_history(eq.engine["contact_history"])  # as the engine left it (the next solve starts there)
        grads = {k: dm_explicit[k] - lam[:, i] @ dg for i, k in enumerate(names)}
        return vals, grads

    # -------------------------------------------------------------- objective, constraints
    def constraint_names(self) -> list[str]:
        out = ["force_budget", "pressure_limit"]
        if self.spec["sagittal_tolerance_deg"] > 0:
            out += ["kyphosis_above", "kyphosis_below", "lordosis_above", "lordosis_below"]
        return out

    def constraints(self, vals: dict[str, float], grads: dict[str, np.ndarray] | None = None):
        """Constraint values ``c >= 0`` (normalised: 1 = the whole margin) and their gradients."""
        sp = self.spec
        r = self.ref["rest"]
        tol = sp["sagittal_tolerance_deg"]
        c = [(sp["budget_N"] - vals["total_force"]) / sp["budget_N"],
             (sp["pressure_limit_kPa"] - vals["pressure_ks"]) / sp["pressure_limit_kPa"]]
        dc = None
        if grads is not None:
            dc = [-grads["total_force"] / sp["budget_N"], -grads["pressure_ks"] / sp["pressure_limit_kPa"]]
        if tol > 0:
            for k in ("kyphosis", "lordosis"):
                d = vals[k] - r[k]
                c += [(tol - d) / tol, (tol + d) / tol]
                if grads is not None:
                    dc += [-grads[k] / tol, grads[k] / tol]
        return np.array(c), (np.array(dc) if dc is not None else None)


# ------------------------------------------------------------------ checks
def fd_check(problem: Problem, point: Point, names: list[str] | None = None, rel_step: float | None = None,
             which: list[int] | None = None, richardson: bool = True) -> dict[str, Any]:
    """The adjoint gradients at ``point`` against central differences of full nonlinear solves
    (each from ``point``'s equilibrium; a contact brace with its friction history frozen, see
    the module docstring), variable by variable: ``D(h)`` with ``h = rel_step`` x the
    variable's range and, with ``richardson``, ``D(2h)`` for the truncation error
    ``|D(2h) - D(h)| / 3``. A derivative passes when ``|adjoint - D(h)| <= 2 trunc + 1e-3
    max_j |D_j(h)|`` (the last term: the solver tolerance's share, relative to the
    measure's gradient). With friction the Coulomb re-solve (thresholds updated) is
    compared too (``coulomb``), for information."""
    names = names or list(point.grads)
    rel_step = rel_step or problem.spec["fd_rel_step"]
    which = list(range(len(problem.variables))) if which is None else which
    frozen = point.model.loads.contact is not None
    friction = frozen and point.model.loads.contact.mu > 0
    t0 = time.perf_counter()
    D1, D2, DC = {}, {}, {}
    for j in which:
        v = problem.variables[j]
        h = rel_step * v.span
        vals = {}
        steps = (1, -1, 2, -2) if richardson else (1, -1)
        for k in steps:
            xs = np.array(point.x, float)
            xs[j] += k * h
            m, eq = problem.solve(xs, warm=point, frozen=frozen)
            if not eq.converged:
                raise RuntimeError(f"design fd check: the solve at {v.name} {'+' if k > 0 else '-'}{abs(k)}h did not "
                                   f"converge ({eq.engine.get('reason', '')}: {eq.engine.get('message', '')})")
            vals[k] = problem.values(m, eq)
        D1[j] = {n: (vals[1][n] - vals[-1][n]) / (2 * h) for n in names}
        if richardson:
            D2[j] = {n: (vals[2][n] - vals[-2][n]) / (4 * h) for n in names}
        if friction:
            cv = {}
            for k in (1, -1):
                xs = np.array(point.x, float)
                xs[j] += k * h
                m, eq = problem.solve(xs, warm=point, frozen=False)
                cv[k] = problem.values(m, eq) if eq.converged else None
            DC[j] = ({n: (cv[1][n] - cv[-1][n]) / (2 * h) for n in names} if cv[1] and cv[-1] else None)
    out: dict[str, Any] = {"rel_step": rel_step, "frozen_friction_history": frozen, "measures": {}, "passed": True}
    for n in names:
        scale = max(abs(D1[j][n]) for j in which)
        rows = {}
        for j in which:
            a = float(point.grads[n][j])
            d = D1[j][n]
            trunc = abs(D2[j][n] - d) / 3 if richardson else 0.0
            err = abs(a - d)
            bound = 2 * trunc + 1e-3 * scale + 1e-12
            row = {"adjoint": a, "fd": d, "abs_error": err, "rel_error": err / max(scale, 1e-300),
                   "truncation": trunc, "bound": bound, "passed": bool(err <= bound)}
            if j in DC and DC[j] is not None:
                row["fd_coulomb"] = DC[j][n]
                row["coulomb_rel_difference"] = abs(a - DC[j][n]) / max(scale, 1e-300)
            rows[problem.variables[j].name] = row
            out["passed"] &= row["passed"]
        out["measures"][n] = rows
    out["time_s"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------ the optimiser
@dataclass
class DesignResult:
    """The outcome of :func:`optimise`."""

    problem: Problem
    start: Point
    best: Point
    history: list[dict[str, Any]]
    message: str
    success: bool
    iterations: int
    seconds: float


def solve_by_halves(problem: Problem, x, warm: Point, eq, m, max_halvings: int = 2):
    """A contact brace whose design step from ``warm`` failed (a jump of the pads into the skin
    the single warm-started load step cannot follow): the step is taken in halves instead,
    the brace re-fitted at ``warm.x + (x - warm.x) / 2`` and from there at ``x`` (each half
    halved again, down to ``2**-max_halvings``). Returns ``(model, eq, why)``: the last
    solve at ``x`` and a note of the path (empty when no intermediate design converged)."""
    n_mid = 0

    def go(xa: np.ndarray, pa: Point, depth: int):
        nonlocal n_mid
        xm = 0.5 * (pa.x + xa)
        mm, em = problem.solve(xm, warm=pa)
        if not em.converged:
            if depth + 1 >= max_halvings:
                return None
            got = go(xm, pa, depth + 1)
            if got is None:
                return None
            mm, em = got
        n_mid += 1
        mid = Point(x=xm, model=mm, eq=em, values={})
        m2, e2 = problem.solve(xa, warm=mid)
        if not e2.converged and depth + 1 < max_halvings:
            got = go(xa, mid, depth + 1)
            if got is not None:
                return got
        return m2, e2

    got = go(np.asarray(x, float), warm, 0)
    if got is None:
        return m, eq, ""
    m2, e2 = got
    return m2, e2, (f"the step re-fitted through {n_mid} intermediate design(s)" if e2.converged else
                    f"also failed through {n_mid} intermediate design(s)")


def optimise(problem: Problem, start: Point, max_iterations: int | None = None, log=None) -> DesignResult:
    """Minimise the objective over the variables (scaled to [0, 1]) under the constraints, by
    ``scipy.optimize.minimize`` (``design.method``), each design solved from the last
    converged one; see the module docstring for failed solves."""
    from scipy.optimize import Bounds, NonlinearConstraint, minimize

    spec = problem.spec
    obj = spec["objective"]
    lo, hi = problem.lower, problem.upper
    span = hi - lo
    f0 = abs(start.values[obj]) or 1.0
    cnames = problem.constraint_names()
    history: list[dict[str, Any]] = []
    cache: dict[tuple, dict[str, Any]] = {}
    state = {"last": start, "best": start, "worst_f": start.values[obj] / f0, "iteration": 0}
    t_all = time.perf_counter()

    def record(p: Point | None, x, status, f=None, c=None, gnorm=None, why=""):
        row = {"evaluation": len(history), "iteration": state["iteration"], "status": status,
               **{v.name: float(xv) for v, xv in zip(problem.variables, x)}}
        if p is not None:
            row.update({k: float(p.values[k]) for k in ("cobb", "cobb_fixed_ends", "apical_rotation", "kyphosis", "lordosis", "score",
                                                        "sagittal", "total_force", "pressure_ks", "peak_pressure")})
        row["objective"] = float(f) if f is not None else float("nan")
        for i, n in enumerate(cnames):
            row[f"c_{n}"] = float(c[i]) if c is not None else float("nan")
        row["gradient_norm"] = float(gnorm) if gnorm is not None else float("nan")
        row["seconds"] = float(p.seconds) if p is not None else float("nan")
        row["why"] = why
        history.append(row)
        if log:
            log(row)

    def evaluate(u):
        key = tuple(np.round(np.asarray(u, float), 14))
        if key in cache:
            return cache[key]
        x = lo + np.clip(u, 0, 1) * span
        t0 = time.perf_counter()
        why = ""
        try:
            m, eq = problem.solve(x, warm=state["last"])
            if not eq.converged and m.loads.contact is not None:
                m, eq, path_why = solve_by_halves(problem, x, state["last"], eq, m)
                why = path_why
            ok = eq.converged
            if not ok:
                why = f"{eq.engine.get('reason', '')}: {eq.engine.get('message', '')}" + (f"; {why}" if why else "")
        except ValueError as exc:  # the scenario refuses the design (e.g. pads that cannot balance)
            ok, why = False, str(exc)
        if ok:
            vals, grads = problem.gradients(x, m, eq)
            p = Point(x=x, model=m, eq=eq, values=vals, grads=grads, seconds=time.perf_counter() - t0)
            c, dc = problem.constraints(vals, grads)
            f = vals[obj] / f0
            df = grads[obj] / f0 * span
            out = {"f": f, "df": df, "c": c, "dc": dc * span[None, :], "point": p}
            state["last"] = p
            state["worst_f"] = max(state["worst_f"], f)
            feasible = bool(np.all(c >= -1e-6))
            best = state["best"]
            bc, _ = problem.constraints(best.values)
            if feasible and (not np.all(bc >= -1e-6) or vals[obj] < best.values[obj]):
                state["best"] = p
            record(p, x, "converged", f, c, np.linalg.norm(df), why)
        else:
            # not used: above every objective seen, every constraint violated, so the line search
            # steps back; the gradients of the last good point keep SLSQP's model defined
            last = cache.get("_last_good")
            out = {"f": state["worst_f"] + 1.0, "df": last["df"] if last else np.zeros(len(x)),
                   "c": -np.ones(len(cnames)), "dc": last["dc"] if last else np.zeros((len(cnames), len(x))),
                   "point": None}
            record(None, x, "rejected (solve failed)", None, None, None, why)
        cache[key] = out
        if out["point"] is not None:
            cache["_last_good"] = out
        return out

    u0 = (start.x - lo) / span
    maxit = max_iterations or spec["max_iterations"]
    # the start design is solved already: its evaluation is the first record
    c, dc = problem.constraints(start.values, start.grads)
    df = start.grads[obj] / f0 * span
    cache[tuple(np.round(u0, 14))] = cache["_last_good"] = {"f": start.values[obj] / f0, "df": df, "c": c,
                                                             "dc": dc * span[None, :], "point": start}
    record(start, start.x, "converged", start.values[obj] / f0, c, np.linalg.norm(df), "start")

    def callback(*args):
        state["iteration"] += 1

    if spec["method"] == "SLSQP":
        cons = [{"type": "ineq", "fun": lambda u, i=i: evaluate(u)["c"][i],
                 "jac": lambda u, i=i: evaluate(u)["dc"][i]} for i in range(len(cnames))]
        res = minimize(lambda u: evaluate(u)["f"], u0, jac=lambda u: evaluate(u)["df"], method="SLSQP",
                       bounds=[(0.0, 1.0)] * len(u0), constraints=cons, callback=callback,
                       options={"maxiter": maxit, "ftol": spec["tolerance"]})
    else:
        nc = NonlinearConstraint(lambda u: evaluate(u)["c"], 0.0, np.inf, jac=lambda u: evaluate(u)["dc"])
        res = minimize(lambda u: evaluate(u)["f"], u0, jac=lambda u: evaluate(u)["df"], method="trust-constr",
                       bounds=Bounds(0.0, 1.0), constraints=[nc], callback=callback,
                       options={"maxiter": maxit, "gtol": spec["tolerance"]})
    return DesignResult(problem=problem, start=start, best=state["best"], history=history, message=str(res.message),
                        success=bool(res.success), iterations=state["iteration"], seconds=time.perf_counter() - t_all)


# ------------------------------------------------------------------ outputs
HISTORY_COLUMNS_HEAD = ["evaluation", "iteration", "status"]


def history_csv(history: list[dict[str, Any]]) -> str:
    cols: list[str] = []
    for row in history:
        for k in row:
            if k not in cols:
                cols.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow(row)
    return buf.getvalue()


def optimised_case_text(problem: Problem, x, note: str) -> str:
    """The optimised case as TOML (``exutorso run`` re-runs it): the source case with the
    optimised load options (a contact brace at its optimised strap tension, ``adjust =
    "none"``) and the resolved ``[design]`` table (so the run reports the design measures)."""
    data = copy.deepcopy(problem.case.data)
    data["load"]["options"] = problem.options(x)
    data["design"] = copy.deepcopy(problem.spec)
    data["design"]["variables"] = {v.name: [v.lower, v.upper] for v in problem.variables}
    data["name"] = (data.get("name") or "case") + "_optimised"
    data.pop("base_dir", None)
    data["base_dir"] = str(problem.case.base_dir)
    return "# " + note.replace("\n", "\n# ") + "\n" + dumps_toml(data)


def run_summary(model, eq) -> dict[str, Any]:
    """The design measures of a run whose case has a ``[design]`` table (``result.json``'s
    ``design``): objective and every measure, with the same definitions as the optimiser."""
    case = model.case
    spec = spec_of(case)
    ref = spine_reference(model, spec)
    nb = model.n_bones
    ang = np.asarray(eq.q[: 6 * nb]).reshape(nb, 6)[:, 3:]
    vals = {k: float(np.real(v)) for k, v in spine_values(model, ang, ref).items()}
    asm = eq.engine["system"].asm
    C = model.loads.contact
    if C is not None:
        C.set_history(eq.engine["contact_history"])
    vals.update({k: v[0] for k, v in load_values(model, asm, eq.q, spec["ks_rho_per_kPa"], False).items()})
    der = derived(vals, ref, spec)
    vals["score"], vals["sagittal"] = der["score"], der["sagittal"]
    return {"objective": spec["objective"], "objective_value": vals[spec["objective"]], "measures": vals,
            "rest": ref["rest"], "end_vertebrae": [ref["upper_end"], ref["lower_end"]], "apical_vertebra": ref["apex"],
            "budget_N": spec["budget_N"], "pressure_limit_kPa": spec["pressure_limit_kPa"]}


def main_pad(problem: Problem, x) -> dict[str, Any]:
    """Where the main pad sits for design ``x``: level and angle (deg, posterior of lateral)."""
    info = problem.loads(x).info
    for p in info["pads"]:
        if p["pad"] == "main":
            ang = p["angle_deg"]
            if problem.scenario == "contact_brace":  # skin-map angle -> posterior of lateral
                o = problem.options(x)
                ang = o["main_angle_deg"]
            return {"level": p["level"], "angle_deg_posterior_of_lateral": float(ang)}
    return {}
