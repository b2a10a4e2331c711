"""The design problem of a case: the model built once, the loads rebuilt per design, each
design solved warm from the last; the adjoint gradients of the measures and their check
against central differences of full solves (see :mod:`exutorso.design`)."""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .. import pipeline, registry
from ..case import Case
from ..solvers.equilibrium import SolveSettings
from .measures import derived, load_values, solved_history, spine_gradients, spine_reference, spine_values
from .table import DEFAULT_VARIABLES, SPINE_ALL, SPINE_MEASURES, VARIABLE_KINDS, DesignError, spec_of
from .variables import Variable, default_variables, get_option, set_option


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
        from ..mechanics.loads import LoadContext, SkinInfo
        from ..geometry.mesh import skin_nodes_and_normals

        self.case = case
        self.where = str(case.path) if case.path is not None else "<case>"
        self.spec = spec_of(case)
        self.scenario = case.data["load"]["scenario"]
        if model is None:
            model = pipeline.build(case)
        self.model0 = model
        if model.gravity is not None:  # the design's loads are rebuilt per design without it
            raise DesignError(f"{self.where}: brace design with gravity.enabled = true is not available yet; "
                              "design without gravity (the paper's set-up), then check the design with gravity "
                              "(exutorso run)")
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
            self.options0["derotation_level"] = float(model.loads.info["brace"]["curve"]["derotation_level"])
            chosen = list(self.spec["variables"]) or DEFAULT_VARIABLES[self.scenario]
            _check_straps(chosen, self.options0, self.where)
            _check_trims(chosen, self.spec, self.options0, self.where)
            if eq is not None and eq.converged:
                self.options0["strap_tension_N"] = float(model.contact.strap_tension)
                if self.options0["strap_tensions_N"] or any(n.startswith("strap_tensions_N[") for n in chosen):
                    self.options0["strap_tensions_N"] = model.contact.strap_tensions.tolist()
            self.options0["adjust"] = "none"
        else:  # pads: the counter pads' levels as placed from the curve (level 0) made explicit
            pads = {p["pad"]: p for p in model.loads.info["pads"]}
            for k in ("upper", "lower"):
                if not self.options0.get(f"{k}_level"):
                    self.options0[f"{k}_level"] = float(pads[k]["level"])
        start = {}
        for n in VARIABLE_KINDS[self.scenario]:
            try:
                start[n] = get_option(self.options0, n)
            except IndexError:  # a strap the brace does not have, or straps not given one by one
                pass
        bounds = self.spec["variables"] or {n: b for n, b in
                                            default_variables(self.scenario, self.options0, model.loads.info,
                                                              start).items()
                                            if n in DEFAULT_VARIABLES[self.scenario]}
        self.variables = []
        for n, (lo, hi) in bounds.items():
            if n not in start:
                raise DesignError(f"{self.where}: design.variables.{n}: the brace has "
                                  f"{len(self.options0['strap_levels'])} straps (load.options.strap_levels)")
            s = start[n]
            if not lo <= s <= hi:
                raise DesignError(f"{self.where}: the start value {n} = {s:g} lies outside its bounds "
                                  f"design.variables.{n} = [{lo:g}, {hi:g}]")
            self.variables.append(Variable(n, VARIABLE_KINDS[self.scenario][n], lo, hi, s))
        self.ref = spine_reference(model, self.spec)
        self.engine = pipeline.engine_of(model)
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

    def options(self, x, total_N: float | None = None) -> dict[str, Any]:
        """The load options of design ``x``; with ``total_N`` (a contact brace) the straps fitted
        to that total force from the design's tensions (``adjust = "strap_tension"``), as the
        designed case is run."""
        o = copy.deepcopy(self.options0)
        for v, val in zip(self.variables, x):
            set_option(o, v.name, val)
        if total_N is not None:
            o["adjust"], o["total_N"] = "strap_tension", float(total_N)
        return o

    def case_at(self, x, total_N: float | None = None) -> Case:
        data = copy.deepcopy(self.case.data)
        data["load"]["options"] = self.options(x, total_N)
        data["design"] = copy.deepcopy(self.spec)
        return Case(data=data, path=self.case.path)

    def scenario_at(self, x, total_N: float | None = None):
        return self.registry.create("load", self.scenario, self.options(x, total_N), f"{self.where} [load]",
                                    prefix="load.options.")

    def loads(self, x, scen=None):
        """``(loads, contact)`` of design ``x`` (:func:`exutorso.mechanics.loads.build_loads`)."""
        from ..mechanics.loads import build_loads
        from ..mechanics.params import with_load_values

        scen = self.scenario_at(x) if scen is None else scen
        return build_loads(with_load_values(scen, self.case.data["params"]), self.ctx)

    def model_at(self, x, total_N: float | None = None):
        scen = self.scenario_at(x, total_N)
        loads, contact = self.loads(x, scen)
        return replace(self.model0, loads=loads, contact=contact, case=self.case_at(x, total_N), load_scenario=scen,
                       load_context=self.ctx)

    # -------------------------------------------------------------- solves
    def solve(self, x, warm=None, frozen: bool = False):
        """The equilibrium of design ``x``: for the contact brace from the equilibrium ``warm``
        (a :class:`Point`: the brace already on, its straps re-tensioned and its pads
        reshaped, with its friction state; ``frozen``: that friction history held, no Coulomb
        update); for the pads from rest along the load path, whatever ``warm`` is (the
        equilibrium ``exutorso run`` reaches for the designed case). Returns ``(model, eq)``; ``eq.converged`` False
        (or a ValueError of the scenario, re-raised as such) for a failed solve."""
        m = self.model_at(x)
        settings = replace(self.settings)
        C = m.contact
        if C is not None:
            if warm is None:
                raise ValueError("design: the contact brace is solved from a brace already on (a warm start)")
            Cw = warm.model.contact
            C.set_history(solved_history(warm.eq) if frozen else warm.eq.engine["contact_history"])
            C.links.T_from = Cw.links.value.copy()  # each strap from its tension there
            if frozen:
                C.update_thresholds = lambda y, s=1.0, _C=C: {"threshold_change_N": 0.0,
                                                             "max_threshold_N": float(_C.threshold.max(initial=0.0))}
        if warm is not None and C is not None:
            # (the pads are solved from rest along their load path, as `exutorso run` solves the
            # designed case: warm-started from another design's equilibrium, the torso under
            # dead loads can settle on another equilibrium branch than the one the load path
            # reaches, measured on scoliosis_pads: Cobb 18.1 deg there, 42.0 deg re-run)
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

    def puts_on(self, x, total_N: float) -> tuple[bool, str]:
        """Whether design ``x`` is put on from rest as ``exutorso run`` of its designed case puts
        it on (a contact brace: the pads pushed in along the load path and the straps fitted to
        ``total_N``, no warm start; one counted full solve), and why not. A design the
        optimiser reached by re-fitting the brace already on can lack that path (measured on
        the shipped case at the default mesh: the put-on stalls at a load factor of about 0.73)."""
        m = self.model_at(x, total_N)
        eq = pipeline.solve(m, settings=replace(self.settings))
        self.n_solves += 1
        if not eq.converged:
            self.n_failed += 1
        return bool(eq.converged), ("" if eq.converged else
                                    f"{eq.engine.get('reason', '')}: {eq.engine.get('message', '')}")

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
        C = m.contact
        if C is not None:
            C.set_history(solved_history(eq))
        lv = load_values(m, asm, q, self.spec["ks_rho_per_kPa"], gradients, self.spec["pressure_patch_cm2"])
        vals.update({k: v[0] for k, v in lv.items()})
        der = derived(vals, self.ref, self.spec)
        vals["score"], vals["sagittal"] = der["score"], der["sagittal"]
        if self.scenario == "contact_brace":
            vals.update(shell_slopes(m.loads.info["pads"]))
        if not gradients:
            return vals, None
        dq = spine_gradients(m, ang, self.ref, SPINE_ALL, asm.ndof)
        for k in ("score", "sagittal"):
            dq[k] = sum(der[f"_d_{k}"][s] * dq[s] for s in SPINE_MEASURES)
        for k, (_, g) in lv.items():
            dq[k] = g
        return vals, (dq, der)

    def residual_load_part(self, m, asm, q, built):
        """``(ndof,)`` the part of ``g = dPi/dq`` at ``q`` that the design changes, for the loads
        and contact ``built = (loads, contact)`` of another design at the same state: ``-T^T
        f_ext`` (pads) or the contact and link forces (contact brace), and the load measures
        there."""
        rho, patch = self.spec["ks_rho_per_kPa"], self.spec["pressure_patch_cm2"]
        loads, Cn = built
        if Cn is None:
            g = -asm._reduce(loads.node_force, q)
            mm = replace(m, loads=loads)
            return g, {k: v[0] for k, v in load_values(mm, asm, q, rho, patch_cm2=patch).items()}
        C_old = asm.contact
        if not (np.array_equal(Cn.pair_node, C_old.pair_node) and np.array_equal(Cn.pair_half, C_old.pair_half)):
            raise RuntimeError("design: the contact pairs changed with the design; explicit partials need the same pairs")
        Cn.set_history(C_old.copy_history())
        asm.contact = Cn
        try:
            g = asm.contact_force(q, 1.0)
            mm = replace(m, loads=loads, contact=Cn)
            meas = {k: v[0] for k, v in load_values(mm, asm, q, rho, False, patch).items()}
        finally:
            asm.contact = C_old
        return g, meas

    def gradients(self, x, m, eq, names: list[str] | None = None) -> tuple[dict[str, float], dict[str, np.ndarray]]:
        """Measures and their total derivatives by the adjoint at the equilibrium ``eq`` of design
        ``x``: one factorisation of the tangent, one adjoint solve per measure, explicit
        partials by central differences of the residual and the measures (``h`` =
        ``fd_rel_step`` x 0.1 of each variable's range; the loads are rebuilt, nothing is
        re-solved)."""
        from ..solvers.linalg import factorize, is_symmetric, solve_unsymmetric

        names = names or ["cobb", "apical_rotation", "kyphosis", "lordosis", "score", "sagittal", "total_force",
                          "pressure_ks", "patch_pressure_ks"]
        system = eq.engine["system"]
        asm = system.asm
        q = eq.q
        C = m.contact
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
        slopes = self.scenario == "contact_brace"  # the shell's slopes: of the design alone, no state
        d_slopes = {k: np.zeros(nv) for k in SLOPES} if slopes else {}
        for j, v in enumerate(self.variables):
            h = 0.1 * self.spec["fd_rel_step"] * v.span
            # central; at a bound (a relief or an optional pad of depth 0) the one-sided
            # difference of second order, (-3 f(0) + 4 f(h) - f(2h)) / 2h: a first-order one is
            # off by O(h / eps) where a pad starts to press (eps the contact's regularisation)
            c = _fd_steps(x[j], h, v, reach=2)
            if c == (1.0, -1.0):
                steps, w = (1.0, -1.0), (0.5, -0.5)
            else:
                sgn = c[0] - c[1]
                steps, w = (0.0, sgn, 2 * sgn), (-1.5 * sgn, 2.0 * sgn, -0.5 * sgn)
            parts, shells = [], []
            for st in steps:
                xs = np.array(x, float)
                xs[j] += st * h
                built = self.loads(xs)
                parts.append(self.residual_load_part(m, asm, q, built))
                if slopes:
                    shells.append(shell_slopes(built[0].info["pads"]))
            dg[:, j] = sum(wi * p[0] for wi, p in zip(w, parts))[free] / h
            for k in ("total_force", "pressure_ks", "patch_pressure_ks"):
                if k in dm_explicit:
                    dm_explicit[k][j] = sum(wi * p[1][k] for wi, p in zip(w, parts)) / h
            for k in d_slopes:
                d_slopes[k][j] = sum(wi * sh[k] for wi, sh in zip(w, shells)) / h
        if C is not None:
            C.set_history(eq.engine["contact_history"])  # as the engine left it (the next solve starts there)
        grads = {k: dm_explicit[k] - lam[:, i] @ dg for i, k in enumerate(names)}
        grads.update(d_slopes)
        return vals, grads

    # -------------------------------------------------------------- objective, constraints
    def constraint_names(self) -> list[str]:
        out = ["force_budget", "pressure_limit"]
        if self.scenario == "contact_brace":
            out += [f"shell_{k}" for k in SLOPES]
        if self.spec["sagittal_tolerance_deg"] > 0:
            out += ["kyphosis_above", "kyphosis_below", "lordosis_above", "lordosis_below"]
        return out

    def constraints(self, vals: dict[str, float], grads: dict[str, np.ndarray] | None = None):
        """Constraint values ``c >= 0`` (normalised: 1 = the whole margin) and their gradients."""
        sp = self.spec
        r = self.ref["rest"]
        tol = sp["sagittal_tolerance_deg"]
        c = [(sp["budget_N"] - vals["total_force"]) / sp["budget_N"],
             (sp["pressure_limit_kPa"] - vals["patch_pressure_ks"]) / sp["pressure_limit_kPa"]]
        dc = None
        if grads is not None:
            dc = [-grads["total_force"] / sp["budget_N"], -grads["patch_pressure_ks"] / sp["pressure_limit_kPa"]]
        if self.scenario == "contact_brace":  # the shell's slopes at most design.max_shell_slope
            c += [1.0 - vals[k] / sp["max_shell_slope"] for k in SLOPES]
            if grads is not None:
                dc += [-grads[k] / sp["max_shell_slope"] for k in SLOPES]
        if tol > 0:
            for k in ("kyphosis", "lordosis"):
                d = vals[k] - r[k]
                c += [(tol - d) / tol, (tol + d) / tol]
                if grads is not None:
                    dc += [-grads[k] / tol, grads[k] / tol]
        return np.array(c), (np.array(dc) if dc is not None else None)


#: The shell's slope measures (:func:`shell_slopes`).
SLOPES = (*(f"slope_{k}{r}" for k in ("main", "upper", "lower") for r in ("", "_relief")), "slope_derotation")


def shell_slopes(pads: list[dict[str, Any]]) -> dict[str, float]:
    """The steepest incline of each pad and relief of a contact brace's shell, from the pads
    its load plugin placed (``loads.info["pads"]``; a relief is a pad of negative depth named
    ``<pad>_relief``, and a missing one has no slope): the ``cos^2`` profile of depth ``d`` over
    the size ``a x b`` slopes by ``pi |d| / min(a, b)`` at most, and by ``1 / (1 - p)`` times
    that with a plateau ``p`` (its rim is ``1 - p`` as wide); here the smooth bound ``pi |d|
    (a^-8 + b^-8)^(1/8) / (1 - p)``, 1 = 45 deg, for the manufacturable-shell constraints
    (docs/theory.md, "Brace design")."""
    out = dict.fromkeys(SLOPES, 0.0)
    for p in pads:
        a, b = p["size_m"]
        rim = 1.0 - p.get("plateau", 0.0)
        out[f"slope_{p['pad']}"] = float(np.pi * abs(p["depth_m"]) * (a ** -8.0 + b ** -8.0) ** 0.125 / rim)
    return out


def _fd_steps(xj: float, h: float, v: Variable, reach: int = 1) -> tuple[float, float]:
    """The two steps (in units of ``h``) of a difference at ``xj``: central ``(+1, -1)``, or
    one-sided ``(+1, 0)`` / ``(0, -1)`` where ``xj -/+ reach h`` leaves the bounds (the
    scenario refuses designs outside its options' ranges, e.g. a relief deeper than 0)."""
    if xj - reach * h < v.lower - 1e-15:
        return (1.0, 0.0)
    if xj + reach * h > v.upper + 1e-15:
        return (0.0, -1.0)
    return (1.0, -1.0)


def _check_straps(chosen: list[str], options: dict[str, Any], where: str) -> None:
    """Strap variables that can be designed together: each strap's own tension
    (``strap_tensions_N[i]``, i below the number of straps) or the common ``strap_tension_N``."""
    per_strap = [n for n in chosen if n.startswith("strap_tensions_N[")]
    n_straps = len(options["strap_levels"])
    for n in per_strap:
        if int(n[len("strap_tensions_N["):-1]) >= n_straps:
            raise DesignError(f"{where}: design.variables.{n}: the brace has {n_straps} straps "
                              f"(load.options.strap_levels = {list(options['strap_levels'])}); valid: "
                              f"strap_tensions_N[0] ... strap_tensions_N[{n_straps - 1}]")
    if "strap_tension_N" in chosen and (per_strap or options["strap_tensions_N"]):
        raise DesignError(f"{where}: design.variables.strap_tension_N: the straps are tensioned one by one "
                          "(load.options.strap_tensions_N or design.variables.strap_tensions_N[i]), which replaces "
                          "strap_tension_N; design strap_tensions_N[i] instead")


def trim_grid_levels(chosen: list[str], spec: dict[str, Any], options: dict[str, Any]) -> list[float] | None:
    """The grid levels ``[top, bottom]`` a design of the trim lines needs (the span of their
    bounds: one grid and one set of contact pairs for every design), or None without trims."""
    if not any(n.startswith("trim_levels[") for n in chosen):
        return None
    t0, t1 = options["trim_levels"]
    b0 = spec["variables"].get("trim_levels[0]", [max(t0 - 1.0, 1.0), t0 + 1.0]) if "trim_levels[0]" in chosen \
        else [t0, t0]
    b1 = spec["variables"].get("trim_levels[1]", [t1 - 1.0, t1 + 1.0]) if "trim_levels[1]" in chosen else [t1, t1]
    return [float(min(b0[0], t0)), float(max(b1[1], t1))]


def _spans(have: list[float], need: list[float]) -> bool:
    """Whether grid levels ``have`` (``[]``: none) span the levels ``need``."""
    return bool(have) and have[0] <= need[0] and have[1] >= need[1]


def _check_trims(chosen: list[str], spec: dict[str, Any], options: dict[str, Any], where: str) -> None:
    need = trim_grid_levels(chosen, spec, options)
    if need is None:
        return
    have = options["grid_levels"]
    if not _spans(have, need):
        raise DesignError(f"{where}: a design of the trim lines needs one grid for all its designs: "
                          f"load.options.grid_levels = {need} (the span of the trim lines' bounds; "
                          f"given: {list(have)}); exutorso design sets it itself")


def prepared_case(case: Case) -> Case:
    """The case a design starts from: a contact brace whose trim lines are designed gets the
    grid levels spanning their bounds (:func:`trim_grid_levels`), so that the start design
    and every later one share the brace's grid and contact pairs."""
    spec = spec_of(case)
    if case.data["load"]["scenario"] != "contact_brace":
        return case
    o = case.data["load"]["options"]
    chosen = list(spec["variables"]) or DEFAULT_VARIABLES["contact_brace"]
    need = trim_grid_levels(chosen, spec, o)
    if need is None or _spans(o["grid_levels"], need):
        return case
    data = copy.deepcopy(case.data)
    data["load"]["options"]["grid_levels"] = need
    return Case(data=data, path=case.path)


# ------------------------------------------------------------------ checks
def fd_check(problem: Problem, point: Point, names: list[str] | None = None, rel_step: float | None = None,
             which: list[int] | None = None, richardson: bool = True) -> dict[str, Any]:
    """The adjoint gradients at ``point`` against central differences of full nonlinear solves
    (each from ``point``'s equilibrium; a contact brace with its friction history frozen, see
    the module docstring), variable by variable: ``D(h)`` with ``h = rel_step`` x the
    variable's range and, with ``richardson``, ``D(2h)`` for the truncation error
    ``|D(2h) - D(h)| / 3`` (at a bound, e.g. a relief of depth 0: one-sided differences, and
    ``|D(2h) - D(h)|``). A derivative passes when ``|adjoint - D(h)| <= 2 trunc + 1e-3
    max_j |D_j(h)|`` (the last term: the solver tolerance's share, relative to the
    measure's gradient). With friction the Coulomb re-solve (thresholds updated) is
    compared too (``coulomb``), for information."""
    names = names or list(point.grads)
    rel_step = rel_step or problem.spec["fd_rel_step"]
    which = list(range(len(problem.variables))) if which is None else which
    frozen = point.model.contact is not None
    friction = frozen and point.model.contact.mu > 0
    t0 = time.perf_counter()
    D1, D2, DC = {}, {}, {}
    one_sided: dict[int, int] = {}
    for j in which:
        v = problem.variables[j]
        h = rel_step * v.span
        vals = {}
        side = _fd_steps(point.x[j], h, v, reach=2 if richardson else 1)
        one_sided[j] = 0 if side == (1.0, -1.0) else int(side[0] or side[1])
        sg = one_sided[j]
        if sg:  # at a bound: forward (backward) differences, D(2h) - D(h) their truncation error
            steps = (0, sg, 2 * sg) if richardson else (0, sg)
        else:
            steps = (1, -1, 2, -2) if richardson else (1, -1)
        for k in steps:
            xs = np.array(point.x, float)
            xs[j] += k * h
            m, eq = problem.solve(xs, warm=point, frozen=frozen)
            if not eq.converged:
                raise RuntimeError(f"design fd check: the solve at {v.name} {'+' if k > 0 else '-'}{abs(k)}h did not "
                                   f"converge ({eq.engine.get('reason', '')}: {eq.engine.get('message', '')})")
            vals[k] = problem.values(m, eq)
        if sg:
            D1[j] = {n: (vals[sg][n] - vals[0][n]) / (sg * h) for n in names}
            if richardson:
                D2[j] = {n: (vals[2 * sg][n] - vals[0][n]) / (2 * sg * h) for n in names}
        else:
            D1[j] = {n: (vals[1][n] - vals[-1][n]) / (2 * h) for n in names}
            if richardson:
                D2[j] = {n: (vals[2][n] - vals[-2][n]) / (4 * h) for n in names}
        if friction and not sg:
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
            trunc = (abs(D2[j][n] - d) / (1 if one_sided[j] else 3)) if richardson else 0.0
            err = abs(a - d)
            bound = 2 * trunc + 1e-3 * scale + 1e-12
            row = {"adjoint": a, "fd": d, "abs_error": err, "rel_error": err / max(scale, 1e-300),
                   "truncation": trunc, "bound": bound, "passed": bool(err <= bound),
                   "difference": {0: "central", 1: "forward", -1: "backward"}[one_sided[j]]}
            if j in DC and DC[j] is not None:
                row["fd_coulomb"] = DC[j][n]
                row["coulomb_rel_difference"] = abs(a - DC[j][n]) / max(scale, 1e-300)
            rows[problem.variables[j].name] = row
            out["passed"] &= row["passed"]
        out["measures"][n] = rows
    out["time_s"] = time.perf_counter() - t0
    return out
