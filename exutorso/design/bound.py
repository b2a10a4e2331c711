"""The most any brace could correct: a bound over every skin force field a brace can apply
(docs/theory.md, "The most a brace can correct"; the command is scripts/brace_bound.py).

A brace acts on the trunk only through the skin between its trim lines (outside its
posterior opening), by a normal pressure and a friction traction inside the Coulomb cone,
with a total normal force at most the budget, a patch pressure at most the limit, and no
net force or moment (the brace is a free body: hinge and straps are inside it). Every shell
shape, pad, relief and strap tension gives one such field. The Cobb angle between the
main curve's end vertebrae (rest end vertebrae, ``cobb_fixed_ends``), linearised at an
equilibrium, is linear in the field (``dCobb = lambda . T^T df``, ``lambda`` the adjoint of
the Cobb angle, docs/theory.md, "The most a brace can correct"), so the field that
lowers it most is a linear programme (HiGHS, scipy). The friction cone is replaced by the
square that contains it (``|t1|, |t2| <= mu f``), so the programme's optimum bounds every
admissible field of the linearised model from above.

The programme is solved at the rest state, its optimal field is applied as fixed nodal
forces in a full nonlinear solve (the ``force_file`` load), and the programme is solved
again linearised there (``--iterations``), so that the bound is checked against the
nonlinear model at the fields it finds. The case's contact brace (its default design,
``exutorso run``) and the same subject's pads of fixed force (``--pads-case``) are
evaluated the same way, for comparison.

The fields are written in the ``force_file`` format (``field_<k>.npz``), so a run can carry
one (``load.scenario = "force_file"``).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from .. import pipeline
from ..case import Case
from ..geometry.skinmap import level_height, skin_coordinates, skin_frames, vertebra_heights
from ..mechanics.skin_pressure import patch_of
from ..solvers.equilibrium import spine_angles
from ..solvers.linalg import factorize
from .measures import spine_gradients, spine_reference, spine_values
from .table import DEFAULTS, DesignError

MEASURES = ("cobb", "cobb_fixed_ends", "apical_rotation", "kyphosis", "lordosis")


def loaded_cobb(model, eq) -> float:
    """The Cobb angle as a run reports it (the largest over every pair of end plates)."""
    return float(spine_angles(model, eq.rotation)["cobb_deg"])


def max_com_displacement_mm(model, eq) -> float:
    """The largest displacement of a vertebra's centre of mass [mm] (a run's
    ``spine.max_vertebra_com_displacement_mm``)."""
    return float(1e3 * np.linalg.norm(eq.position - model.com, axis=1)[model.vertebrae].max())


#: load steps of the fixed-field solves (a field concentrated on a few nodes is put on gradually)
FIELD_LOAD_STEPS = 8


def case_with_load(case: Case, scenario: str, options: dict) -> Case:
    """``case`` with another load scenario on the same subject and mesh, sensitivities off."""
    data = copy.deepcopy(case.data)
    data["load"] = {**data["load"], "scenario": scenario, "options": options}
    data["sensitivity"]["enabled"] = False
    if scenario == "force_file":
        data["solve"]["load_steps"] = max(int(data["solve"]["load_steps"]), FIELD_LOAD_STEPS)
    return Case(data=data, path=case.path)


def solve(case: Case, required: bool = True):
    """The model and its equilibrium (``eq = None`` when it did not converge and not ``required``)."""
    model = pipeline.build(case)
    eq = pipeline.solve(model)
    if not eq.converged:
        if not required:
            return model, None
        raise RuntimeError(f"the solve of {case.get('load.scenario')} did not converge (residual "
                           f"{eq.residual_norm:.3g} after {eq.newton_iterations} Newton iterations)")
    return model, eq


def spine_adjoint(model, eq, ref, names=("cobb",)) -> tuple[dict, dict[str, np.ndarray]]:
    """The spinal measures at ``eq`` and, per name in ``names`` (``cobb``: the design's soft
    maximum of the Cobb angle, ``cobb_fixed_ends``, ``kyphosis``, ...), ``(n_nodes, 3)`` its
    derivative [deg/N] by a force on each free tissue node (0 on bone-attached nodes): one
    factorisation of the tangent, one adjoint solve per measure."""
    asm = eq.engine["system"].asm
    q = np.asarray(eq.q)
    nb = model.n_bones
    ang = q[: 6 * nb].reshape(nb, 6)[:, 3:]
    vals = {k: float(np.real(v)) for k, v in spine_values(model, ang, ref).items()}
    dm = spine_gradients(model, ang, ref, names, asm.ndof)
    dq = np.column_stack([dm[k] for k in names])
    ft = eq.engine["system"].free_tangent
    free = ft.free
    lam = np.zeros((asm.ndof, len(names)))
    lam[free] = np.asarray(factorize(ft(q, 1.0), "auto").solve(dq[free])).reshape(len(free), len(names))
    grads = {}
    for i, k in enumerate(names):
        out = np.zeros((model.load_context.n_nodes, 3))
        out[asm.t_free] = lam[asm.nbd: asm.nbd + 3 * asm.nf, i].reshape(asm.nf, 3)
        grads[k] = out
    return vals, grads


def cobb_adjoint(model, eq, ref, measure: str = "cobb") -> tuple[dict, np.ndarray]:
    """:func:`spine_adjoint` of one measure."""
    vals, g = spine_adjoint(model, eq, ref, (measure,))
    return vals, g[measure]


def node_frames(model, nodes: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` rows ``[n, t1, t2]`` at skin nodes: the skin's outward normal
    (``SkinInfo.normals``) and its tangent frame (:func:`~exutorso.geometry.skinmap.skin_frames`)."""
    sk = model.load_context.skin
    return skin_frames(sk.normals[np.searchsorted(sk.node_ids, nodes)])


def admissible_nodes(contact_model) -> tuple[np.ndarray, dict]:
    """Skin nodes a brace can touch: between the trim lines and outside the posterior opening."""
    o = contact_model.case.data["load"]["options"]
    ctx = contact_model.load_context
    sk = ctx.skin
    level, angle = skin_coordinates(sk.points, ctx.bone_names, ctx.com)
    t0, t1 = o["trim_levels"]
    half = np.radians(o["opening_deg"]) / 2
    off = np.abs(np.angle(np.exp(1j * (angle - np.radians(o["opening_angle_deg"])))))
    ok = (level >= t0) & (level <= t1) & (off > half)
    return sk.node_ids[ok], {"trim_levels": [t0, t1], "opening_deg": o["opening_deg"],
                             "opening_angle_deg": o["opening_angle_deg"], "n_nodes": int(ok.sum())}


def contact_field(model, eq) -> np.ndarray:
    """``(n_nodes, 3)`` the contact brace's forces on the tissue nodes at ``eq`` [N]."""
    asm = eq.engine["system"].asm
    g = asm.contact_force(np.asarray(eq.q), 1.0)  # the gradient of the contact energy: minus the force
    out = np.zeros((model.load_context.n_nodes, 3))
    out[asm.t_free] = -g[asm.nbd: asm.nbd + 3 * asm.nf].reshape(asm.nf, 3)
    return out


def influence_by_pad(model, F: np.ndarray, a: np.ndarray) -> dict:
    """The linear Cobb change ``a . F`` [deg] and the resultant [N] of the field ``F`` over
    each pad's footprint on the skin (its level and angle, height and width, at rest) and
    over the rest of the shell."""
    ctx = model.load_context
    sk = ctx.skin
    level, angle = skin_coordinates(sk.points, ctx.bone_names, ctx.com)
    heights = vertebra_heights(ctx.bone_names, ctx.com)
    centre = sk.points.mean(axis=0)
    radius = np.hypot(sk.points[:, 0] - centre[0], sk.points[:, 2] - centre[2])
    left = np.ones(len(sk.node_ids), bool)
    out = {}
    for p in model.loads.info["pads"]:
        if p.get("depth_m", 1.0) <= 0:  # (a relief; the pads of fixed force have no depth)
            continue
        dy = sk.points[:, 1] - level_height(p["level"], heights)
        ang = np.radians(p["angle_deg"])
        if "side" in p:  # pads of fixed force: turned from their side's lateral towards posterior
            ang = -ang if p["side"] == "left" else np.pi + ang
        ds = np.angle(np.exp(1j * (angle - ang))) * radius
        inside = (dy / (p["size_m"][0] / 2)) ** 2 + (ds / (p["size_m"][1] / 2)) ** 2 < 1.0
        inside &= left
        left &= ~inside
        ids = sk.node_ids[inside]
        out[p["pad"]] = {"dcobb_deg": float(np.sum(a[ids] * F[ids])), "resultant_N": F[ids].sum(axis=0).tolist(),
                         "n_nodes": int(inside.sum())}
    ids = sk.node_ids[left]
    out["elsewhere"] = {"dcobb_deg": float(np.sum(a[ids] * F[ids])), "resultant_N": F[ids].sum(axis=0).tolist(),
                        "n_nodes": int(left.sum())}
    out["total"] = {"dcobb_deg": float(np.sum(a * F)), "resultant_N": F.sum(axis=0).tolist()}
    return out


#: sides of the polygon that replaces the friction disc ``|c| <= mu f``
POLYGON = 8


def bound_lp(a: np.ndarray, nodes: np.ndarray, frames: np.ndarray, X: np.ndarray, area: np.ndarray, M: sp.csr_matrix,
             budget: float, p_max: float, mu: float, cone: str, limits=()) -> dict:
    """The field on ``nodes`` that lowers ``a . F`` most (see the module docstring).

    Unknowns per node: normal force ``f >= 0`` (pushing in, along ``-n``) and friction
    ``c1, c2`` along ``t1, t2`` inside a regular octagon: ``cone = "outer"`` the one that
    contains the disc ``|c| <= mu f`` (the programme's optimum bounds every Coulomb field from
    above), ``"inner"`` the one inside it (its optimum is a field a Coulomb contact can
    carry). ``M`` maps node pressures ``f / area`` to patch means. ``limits``: more linear
    constraints ``lo <= sum_n g_n . F_n <= hi`` as ``(g (n_nodes, 3), lo, hi)`` (the sagittal
    tolerances, linearised)."""
    n_, t1, t2 = frames[:, 0], frames[:, 1], frames[:, 2]
    N = len(nodes)
    dirs = np.stack([-n_, t1, t2])  # (3, N, 3): the force per unit of each unknown

    def per_unknown(g):  # sum_n g_n . F_n as a row over the unknowns (f, c1, c2)
        return np.concatenate([np.einsum("ij,ij->i", g[nodes], d) for d in dirs])

    cost = per_unknown(a)
    I = sp.identity(N, format="csr")
    reach = mu * (1.0 if cone == "outer" else np.cos(np.pi / POLYGON))
    rows = [sp.hstack([-reach * I, np.cos(t) * I, np.sin(t) * I])
            for t in 2 * np.pi * np.arange(POLYGON) / POLYGON]  # c . u_k <= reach f
    rows.append(sp.hstack([sp.csr_matrix(np.ones((1, N))), sp.csr_matrix((1, 2 * N))]))
    rhs = [np.zeros(POLYGON * N), [budget]]
    P = (M @ sp.diags(1.0 / area)).tocsr()
    keep = np.flatnonzero(P.getnnz(axis=1))
    rows.append(sp.hstack([P[keep], sp.csr_matrix((len(keep), 2 * N))]))
    rhs.append(np.full(len(keep), p_max))
    for g, lo, hi in limits:
        row = per_unknown(g)
        for r, b in ((row, hi), (-row, -lo)):
            if np.isfinite(b):
                rows.append(sp.csr_matrix(r[None, :]))
                rhs.append([b])
    c = X[nodes] - X[nodes].mean(axis=0)
    eq_rows = []
    for k in range(3):  # sum F = 0
        eq_rows.append(np.concatenate([dirs[u][:, k] for u in range(3)]))
    for k in range(3):  # sum c x F = 0
        eq_rows.append(np.concatenate([np.cross(c, dirs[u])[:, k] for u in range(3)]))
    A_eq = np.array(eq_rows)
    scale = np.abs(A_eq).max(axis=1, keepdims=True)
    res = linprog(cost, A_ub=sp.vstack(rows).tocsr(), b_ub=np.concatenate(rhs), A_eq=A_eq / scale,
                  b_eq=np.zeros(6), bounds=[(0, None)] * N + [(None, None)] * (2 * N), method="highs")
    if res.status != 0:
        raise RuntimeError(f"linear programme: {res.message}")
    f, c1, c2 = res.x[:N], res.x[N:2 * N], res.x[2 * N:]
    F = -f[:, None] * n_ + c1[:, None] * t1 + c2[:, None] * t2
    p = P[keep] @ f
    return {"F": F, "f": f, "dcobb": float(res.fun), "total_normal_N": float(f.sum()),
            "patch_pressure_kPa": float(p.max() / 1e3), "loaded_nodes": int((f > 1e-6 * max(f.max(), 1e-30)).sum()),
            "friction_share": float(np.hypot(c1, c2).sum() / max(f.sum(), 1e-30)),
            "net_force_N": np.abs(F.sum(axis=0)).max().item()}


def brace_bound(case: Case, out: Path, *, budget_N: float | None = None, pressure_limit_kPa: float | None = None,
                friction: float | None = None, iterations: int = 3, measure: str = "cobb",
                sagittal_tolerance_deg: float | None = DEFAULTS["sagittal_tolerance_deg"],
                rotation_tolerance_deg: float | None = None, pads_case: Case | None = None, log=print) -> dict:
    """The bound of the module docstring for a contact-brace ``case``: its default brace, the
    rest state, ``iterations`` linear programmes (each linearised at the last field, its field
    solved in full and written to ``out/field_<k>.npz``; kyphosis and lordosis within
    ``sagittal_tolerance_deg`` of rest, linearised, as the design's constraints; None: free;
    the apical rotation at most ``rotation_tolerance_deg`` above rest, None: free, as in the design)
    and, given ``pads_case``, pads of fixed force on the same mesh. Returns the JSON-able
    record (also the caller's to write)."""
    if case.get("load.scenario") != "contact_brace":
        raise DesignError(f"{case.path}: load.scenario = {case.get('load.scenario')!r}; the bound needs a "
                          "contact_brace case (its trim lines, opening, force budget and friction)")
    if measure not in MEASURES[:2]:
        raise DesignError(f"measure = {measure!r}; valid: {MEASURES[:2]}")
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    o = case.data["load"]["options"]
    budget = float(budget_N or o["total_N"])
    mu = float(o["friction"] if friction is None else friction)
    p_lim = float(pressure_limit_kPa or DEFAULTS["pressure_limit_kPa"])
    sag_tol = sagittal_tolerance_deg
    report: dict = {"case": str(case.path), "budget_N": budget, "pressure_limit_kPa": p_lim, "friction": mu,
                    "patch_cm2": DEFAULTS["pressure_patch_cm2"], "measure": measure,
                    "sagittal_tolerance_deg": sag_tol, "rotation_tolerance_deg": rotation_tolerance_deg}
    m_c, eq_c = solve(case)  # the default brace, and the region a brace can touch
    nodes, report["region"] = admissible_nodes(m_c)
    ref = spine_reference(m_c)
    vals_c, _ = cobb_adjoint(m_c, eq_c, ref)
    report["contact_brace"] = {**{m: vals_c[m] for m in MEASURES}, "loaded_cobb": loaded_cobb(m_c, eq_c),
                               "max_vertebra_com_displacement_mm": max_com_displacement_mm(m_c, eq_c)}
    X = np.asarray(m_c.tissue.mesh.nodes, float)
    M = patch_of(m_c.tissue.mesh).pair_matrix(nodes)
    sk = m_c.load_context.skin
    area = np.asarray(sk.areas, float)[np.searchsorted(sk.node_ids, nodes)]
    frames = node_frames(m_c, nodes)
    m0, eq0 = solve(case_with_load(case, "none", {}))  # the rest state on the same mesh
    names = (measure, "kyphosis", "lordosis", "apical_rotation")
    vals0, g0 = spine_adjoint(m0, eq0, ref, names)
    a0 = g0[measure]
    report["rest"] = {**{m: vals0[m] for m in MEASURES}, "loaded_cobb": loaded_cobb(m0, eq0)}
    report["contact_brace"]["influence"] = influence_by_pad(m_c, contact_field(m_c, eq_c), a0)

    rot_tol = rotation_tolerance_deg

    def sagittal_ok(v):  # (and the apical rotation, when held)
        sag = sag_tol is None or all(abs(v[k] - vals0[k]) <= sag_tol + 1e-9 for k in ("kyphosis", "lordosis"))
        return sag and (rot_tol is None or v["apical_rotation"] <= vals0["apical_rotation"] + rot_tol + 1e-9)

    def field_solve(F_nodes, k, beta):
        path = out / (f"field_{k}.npz" if beta == 1.0 else f"field_{k}_step{beta:g}.npz")
        np.savez(path, points=X[nodes], forces=F_nodes[nodes])
        mk, eqk = solve(case_with_load(case, "force_file", {"path": str(path.resolve()), "units": "m",
                                                            "max_distance_m": 1e-6, "scale": 1.0}), required=False)
        return path, mk, eqk

    its = []
    v_at, g_at, F_prev, best_cobb = vals0, g0, np.zeros_like(X), np.inf
    for k in range(iterations):
        a = g_at[measure]
        held = {s: sag_tol for s in ("kyphosis", "lordosis") if sag_tol is not None}
        limits = []  # measure(F) ~ v_at + g_at . (F - F_prev) within its tolerance of rest
        for s, tol in held.items():
            shift = v_at[s] - float(np.sum(g_at[s] * F_prev))
            limits.append((g_at[s], vals0[s] - tol - shift, vals0[s] + tol - shift))
        if rot_tol is not None:
            shift = v_at["apical_rotation"] - float(np.sum(g_at["apical_rotation"] * F_prev))
            limits.append((g_at["apical_rotation"], -np.inf, vals0["apical_rotation"] + rot_tol - shift))
        outer = bound_lp(a, nodes, frames, X, area, M, budget, 1e3 * p_lim, mu, "outer", limits)
        lp = bound_lp(a, nodes, frames, X, area, M, budget, 1e3 * p_lim, mu, "inner", limits)
        F_lp = np.zeros_like(X)
        F_lp[nodes] = lp["F"]
        lin = v_at[measure] - float(np.sum(a * F_prev))  # the linearisation's value at F = 0
        row = {k2: v for k2, v in lp.items() if k2 not in ("F", "f")}
        row.update({"linearised_at": "rest" if k == 0 else f"field_{k - 1}", "bound_linear": lin + outer["dcobb"],
                    "predicted": lin + lp["dcobb"], "steps": []})
        # the step towards the programme's field: the first of 1, 1/2, 1/4 whose full solve
        # converges, lowers the Cobb angle and keeps the sagittal tolerances (a mean of two
        # admissible fields is admissible: every constraint is linear in the field)
        accepted = None
        for beta in (1.0, 0.5, 0.25):
            F = F_prev + beta * (F_lp - F_prev)
            path, mk, eqk = field_solve(F, k, beta)
            step = {"beta": beta, "field": path.name, "converged": eqk is not None}
            if eqk is not None:
                vk, gk = spine_adjoint(mk, eqk, ref, names)
                step.update({**{m: vk[m] for m in MEASURES}, "loaded_cobb": loaded_cobb(mk, eqk),
                             "max_vertebra_com_displacement_mm": max_com_displacement_mm(mk, eqk),
                             "sagittal_ok": sagittal_ok(vk)})
                if step["loaded_cobb"] < best_cobb and step["sagittal_ok"]:
                    accepted = (F, vk, gk, step)
            row["steps"].append(step)
            log(f"LP {k} (linearised at {row['linearised_at']}): {measure} bound {row['bound_linear']:.2f}, field "
                f"predicted {row['predicted']:.2f}; step {beta:g}: " + (
                    f"loaded Cobb {step['loaded_cobb']:.2f}, {measure} {step[measure]:.2f}, kyphosis "
                    f"{step['kyphosis']:.1f}, lordosis {step['lordosis']:.1f}, apical rotation "
                    f"{step['apical_rotation']:.1f}" if eqk is not None else "its full solve did not converge"))
            if accepted is not None:
                break
        row.update({k2: v for k2, v in (accepted[3] if accepted else {}).items() if k2 != "beta"})
        row["accepted_step"] = accepted[3]["beta"] if accepted else None
        its.append(row)
        if accepted is None:
            break
        F_prev, v_at, g_at = accepted[:3]
        best_cobb = accepted[3]["loaded_cobb"]
    report["bound"] = its
    ok = [i for i, r in enumerate(its) if r["accepted_step"] is not None]
    if ok:
        best = ok[-1]  # each accepted step lowers the Cobb angle
        report["best_field"] = {"iteration": best, **{k: its[best][k] for k in (
            "loaded_cobb", *MEASURES, "max_vertebra_com_displacement_mm", "field", "accepted_step")}}
    if pads_case is not None:  # pads of fixed force on the same mesh, at the same budget
        pc = case_with_load(case, "three_point_brace", {**pads_case.data["load"]["options"], "total_N": budget})
        mp, eqp = solve(pc)
        vp, _ = cobb_adjoint(mp, eqp, ref)
        Fp = np.asarray(mp.loads.node_force, float)
        report["pads"] = {"case": str(pads_case.path), **{m: vp[m] for m in MEASURES},
                          "loaded_cobb": loaded_cobb(mp, eqp),
                          "max_vertebra_com_displacement_mm": max_com_displacement_mm(mp, eqp),
                          "linear_prediction": vals0["cobb"] + float(np.sum(a0 * Fp)) if measure == "cobb" else None,
                          "influence": influence_by_pad(mp, Fp, a0)}
    report["time_s"] = time.perf_counter() - t_start
    return report
