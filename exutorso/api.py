"""The Python API: everything the command line does.

    import exutorso as et
    case = et.load_case("cases/scoliosis.toml", overrides=["params.kv_gamma=1.1"])
    model = et.build(case)
    eq = et.solve(model)                       # the case's engine backend (default: exudyn)
    summary = et.analyse(model, eq)            # Cobb angles, displacements, ...
    run = et.run(case, out_dir="runs/scoliosis")   # all of the above + result files
    res = et.read_results("runs/scoliosis")
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__, registry
from .case import Case, dumps_toml
from .solve.equilibrium import Equilibrium, SolveSettings, feature_points, rest_state, spine_angles
from .model import Model, build_model  # noqa: F401  (build_model: reuse a subject)
from .report import progress, write_report, write_vtk
from .report.geometry import solver_history, write_geometry
from .results import write_json, write_npz, write_text
from .rundir import RunDirectory


def build(case: Case) -> Model:
    """Build the model of a case (subject, joints, tissue, loads, features)."""
    return build_model(case)


def solve(model: Model, backend: str | None = None, settings: SolveSettings | None = None) -> Equilibrium:
    """Static equilibrium of a model with the named engine backend (default: the case's)."""
    if settings is None:
        settings = SolveSettings.from_case(model.case) if model.case is not None else SolveSettings()
    from .solve.diagnosis import check_supports

    check_supports(model, f"{model.case.path if model.case is not None else '<model>'}: [supports]")
    engine = engine_of(model, backend)
    if model.loads.contact is not None:  # a contact brace: put it on, straps adjusted to the target force
        from .solve.fitting import put_on

        from .solve.fitting import force_target

        target = force_target(model)
        from dataclasses import replace as _replace

        def one(m, q0):
            return engine.solve(m, settings if q0 is None else _replace(settings, q0=q0, load_steps=1))

        if target is not None and model.loads.contact.coulomb and getattr(engine, "force_target", False):
            from .solve.fitting import put_on_bordered

            return put_on_bordered(model, one, target)
        return put_on(model, one, target, retension=getattr(engine, "warm_start", False))
    return engine.solve(model, settings)


def fixed_field(model: Model, eq: Equilibrium, backend: str | None = None) -> tuple[Model, Equilibrium]:
    """The paper's workflow after a contact solve: the torso under the brace's skin force
    field as a fixed load (:func:`exutorso.solve.fitting.fixed_field_model`) and its equilibrium,
    solved from the contact equilibrium (one load step): the same state to the solver
    tolerance, in the coordinates of a model without the brace."""
    from .solve.fitting import fixed_field_model, torso_coordinates

    mf = fixed_field_model(model, eq)
    settings = SolveSettings.from_case(model.case) if model.case is not None else SolveSettings()
    engine = engine_of(mf, backend or eq.engine.get("backend"))
    if getattr(engine, "warm_start", False):
        settings.q0, settings.load_steps = torso_coordinates(model, eq.q), 1
    return mf, engine.solve(mf, settings)


def engine_of(model: Model, backend: str | None = None):
    """The engine backend instance a model's case selects (or ``backend``), with the
    case's ``solve.options`` when it is the case's own backend."""
    case = model.case
    own = case.data["solve"]["backend"] if case is not None else "exudyn"
    name = backend or own
    opts = case.data["solve"]["options"] if (case is not None and name == own) else {}
    return registry.create("engine", name, opts, "[solve]", prefix="solve.options.")


def sensitivities(model: Model, eq: Equilibrium, params: list[str] | None = None, mode: str | None = None,
                check_fd: bool | None = None, validate: bool | None = None, backend: str | None = None
                ) -> dict[str, Any]:
    """Implicit sensitivity matrix ``S = dz/dxi`` at an equilibrium, with its analysis
    (ranking, SVD, tolerances) and, on request, the finite-difference check and the
    Fig. 4 validation. Arguments default to the case's ``[sensitivity]`` table; the
    engine backend is the one that computed ``eq`` (its coordinates are that backend's),
    and a different ``backend`` is an error."""
    from .analysis import sensitivity as sen
    from .mechanics.params import parameterisation

    cfg = model.case.data["sensitivity"] if model.case is not None else {}
    mode = mode or cfg.get("mode", "grouped")
    subset = params if params is not None else (cfg.get("params") or None)
    check_fd = cfg.get("check_fd", False) if check_fd is None else check_fd
    validate = cfg.get("validate", False) if validate is None else validate
    solved_by = eq.engine.get("backend")
    if backend is not None and solved_by is not None and backend != solved_by:
        raise ValueError(f"sensitivities: the equilibrium was computed by the {solved_by!r} backend, its "
                         f"coordinates cannot be linearised by {backend!r}; pass backend={solved_by!r} or solve "
                         f"with {backend!r}")
    engine = engine_of(model, backend or solved_by)
    settings = SolveSettings.from_case(model.case) if model.case is not None else SolveSettings()
    if model.loads.contact is not None:
        # the brace kept in contact (held where it is, its forces free to change): the contact
        # tangent with the friction state of this equilibrium; see Engine.linearize
        # (the anchors the equilibrium was solved from, before the return mapping moved the
        # slipping ones onto their cones: the same forces, and the tangent of that solve)
        solved = eq.engine.get("contact_fixed_point", {}).get("solved_history")
        model.loads.contact.set_history(solved if solved is not None else eq.engine["contact_history"])
        if check_fd or validate:
            raise ValueError("sensitivities: the finite-difference check and the validation re-solve the model; "
                             "with sensitivity.brace = 'in_contact' they are not available (use 'fixed_forces')")
    law_params = list(getattr(model.joint_law, "parameters", None) or {})
    extra = cfg.get("extra_params") or None
    regions = list(getattr(model.tissue.elements, "region_names", [])) if model.tissue is not None else []
    scen = model.load_scenario_now()
    load_params = [n for n, spec in (getattr(scen, "parameters", None) or {}).items()
                   if spec.get("differentiable", True)]
    par = parameterisation(model.joints.names, model.joints.types, mode, subset, law_params, extra, regions,
                           load_params)
    if model.tissue is None:
        par = parameterisation(model.joints.names, model.joints.types, mode,
                               [n for n in par.names if n not in ("mu", "lambda")], law_params,
                               load_params=load_params)
    t0 = time.perf_counter()
    lin = engine.linearize(model, eq, par)
    t1 = time.perf_counter()
    S = sen.sensitivity_matrix(lin, par, eq.engine.get("preconditioner"), cfg.get("linear_solver", "auto"),
                               cfg.get("pcg_rel_tol", sen.PCG_REL_TOL))
    t2 = time.perf_counter()
    bound = cfg.get("bound_mm", 5.0) * 1e-3
    ana = sen.analyse(S.S, par.names, model.features.bone_name, bound, cfg.get("n_modes", 4))
    out: dict[str, Any] = {"S": S, "analysis": ana, "parameterisation": par,
                           "timings_s": {"linearize": t1 - t0, "factorize_and_solve": t2 - t1,
                                         "sensitivity_step": t2 - t0,
                                         **S.timings},
                           "linear_solve": S.info}
    from .analysis.decomposition import column_parts

    # each column split into the bones' translations, axial rotations and bending (what makes a rank)
    out["decomposition"] = column_parts(model, S.S, list(S.params), feature_points(model, eq.position, eq.rotation))
    solve_fn = engine.solve
    if check_fd:
        out["fd_check"] = sen.fd_check(model, S, solve_fn, settings, engine.linearize, par,
                                       rel_step=cfg.get("fd_rel_step", 1e-3))
    if validate:
        t0 = time.perf_counter()
        out["validation"] = sen.validate(model, eq, S, solve_fn, settings, tuple(cfg.get("validation_steps",
                                                                                       (0.01, 0.1))))
        out["timings_s"]["validation"] = time.perf_counter() - t0
    return out


def analyse(model: Model, eq: Equilibrium) -> dict[str, Any]:
    """Derived quantities of an equilibrium: features, Cobb angles, displacements, stretches."""
    rest = rest_state(model)
    z0 = feature_points(model, rest.position, rest.rotation)
    z1 = feature_points(model, eq.position, eq.rotation)
    a0 = spine_angles(model, rest.rotation)
    a1 = spine_angles(model, eq.rotation)
    disp = np.linalg.norm(z1 - z0, axis=1)
    names = model.features.bone_name
    per_bone = {}
    for b in dict.fromkeys(names):
        sel = names == b
        per_bone[b] = float(np.sqrt(np.mean(disp[sel] ** 2)))
    vert = [b for b in per_bone if b != "pelvis"]
    com_disp = np.linalg.norm(eq.position - model.com, axis=1)
    out: dict[str, Any] = {
        "z_rest": z0,
        "z_loaded": z1,
        "cobb_deg": {
            "rest": a0["cobb_deg"],
            "loaded": a1["cobb_deg"],
            "rest_end_vertebrae": [a0["upper_end"], a0["lower_end"]],
            "loaded_end_vertebrae": [a1["upper_end"], a1["lower_end"]],
        },
        "spine": {
            "apical_vertebra_rest": a0["apical_vertebra"],
            "apical_axial_rotation_deg": {"rest": a0["apical_axial_rotation_deg"],
                                          "loaded": a1["axial_rotation_deg"][a0["apical_vertebra"]]},
            "vertebra_rms_corner_displacement_mm": {b: 1e3 * per_bone[b] for b in per_bone},
            "max_vertebra_displacement_mm": 1e3 * max(per_bone[b] for b in vert),
            "max_vertebra_displacement_at": max(vert, key=lambda b: per_bone[b]),
            "max_vertebra_com_displacement_mm": 1e3 * float(com_disp[model.vertebrae].max()),
        },
    }
    if model.tissue is not None and eq.nodes is not None:
        lam = model.tissue.elements.principal_stretches(eq.nodes)
        out["tissue"] = {"principal_stretch_min": float(lam.min()), "principal_stretch_max": float(lam.max())}
    return out


def _sensitivity_summary(model: Model, sens: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
    a = sens["analysis"]
    out = {
        "params": sens["S"].params,
        "mode": model.case.data["sensitivity"]["mode"] if model.case is not None else "grouped",
        "ranking": a["ranking"],
        "column_norm_mm": {k: 1e3 * v for k, v in a["column_norm_m"].items()},
        "singular_values_mm": [1e3 * v for v in a["singular_values"]],
        "tolerance_pct": {
            "bound_mm": 1e3 * a["tolerance"]["bound_m"],
            "uniform_max": 100 * a["tolerance"]["uniform_max"],
            "uniform_rmse": 100 * a["tolerance"]["uniform_rmse"],
            "max": {k: 100 * v for k, v in a["tolerance"]["max"].items()},
            "rmse": {k: 100 * v for k, v in a["tolerance"]["rmse"].items()},
        },
        "timings_s": {**sens["timings_s"], "equilibrium": timings.get("equilibrium.solve_s", float("nan"))},
        "linear_solve": sens.get("linear_solve", {}),
    }
    if "decomposition" in sens:
        out["decomposition"] = sens["decomposition"]
    eq_t = timings.get("equilibrium.solve_s")
    if eq_t:
        out["timings_s"]["ratio_sensitivity_to_equilibrium"] = sens["timings_s"]["sensitivity_step"] / eq_t
    if "fd_check" in sens:
        out["fd_check"] = sens["fd_check"]
    else:
        out["fd_check"] = "not run (sensitivity.check_fd = false)"
    if "validation" in sens:
        v = sens["validation"]
        out["validation_max_rel_error"] = {str(s): max(r["max_rel_error"] for r in v if r["step"] == s)
                                           for s in dict.fromkeys(r["step"] for r in v)}
    return out


def _write_sensitivity(out: Path, model: Model, sens: dict[str, Any]) -> None:
    a = sens["analysis"]
    S = sens["S"]
    write_npz(out / "sensitivity.npz", S=S.S, params=np.array(S.params), bone=model.features.bone_name.astype(str),
              corner_local=model.features.local, singular_values=a["singular_values"], V=a["V"],
              modes_scaled=a["modes_scaled_m"], per_bone_rms=a["per_bone_rms_m"]["values"],
              per_bone_names=np.array(a["per_bone_rms_m"]["bones"]))
    t = a["tolerance"]
    lines = ["param,max_5mm_pct,rmse_5mm_pct", f"all,{100 * t['uniform_max']:.6g},{100 * t['uniform_rmse']:.6g}"]
    lines += [f"{p},{100 * t['max'][p]:.6g},{100 * t['rmse'][p]:.6g}" for p in S.params]
    write_text(out / "tolerances.csv", "\n".join(lines) + "\n")
    if "validation" in sens:
        verts = list(sens["validation"][0]["per_vertebra"]) if sens["validation"] else []
        rows = [",".join(["param,step,max_rel_error"] + [f"rel_error_{v}" for v in verts])]
        rows += [",".join([f"{r['param']},{r['step']:g},{r['max_rel_error']:.6g}"]
                          + [f"{r['per_vertebra'][v]:.6g}" for v in verts]) for r in sens["validation"]]
        write_text(out / "validation.csv", "\n".join(rows) + "\n")


def _write_brace(out: Path, model: Model, eq: Equilibrium) -> None:
    """The brace's inner surface as designed (``brace_rest.ply``) and in place (``brace_loaded.ply``)."""
    from .mechanics.brace import ply_with_units
    from .results import write_bytes

    C = model.loads.contact
    p, A = eq.engine["brace_pose"]
    rest = C.shape.trimesh(1.0)
    placed = C.shape.trimesh(1.0, poses=[(p[h], A[h], C.c0[h]) for h in (0, 1)])
    # in metres, declared in the header: read back as a user brace (load.options.mesh) as they are
    write_bytes(out / "brace_rest.ply", ply_with_units(rest.export(file_type="ply"), "m"))
    write_bytes(out / "brace_loaded.ply", ply_with_units(placed.export(file_type="ply"), "m"))


def solver_outcome(eq: Equilibrium, total_N: float | None = None) -> dict[str, Any]:
    """``solver.status``, ``reason``, ``message``, ``load_factor_reached``,
    ``adaptive_recoveries``, ``history`` (per Newton iteration), ``load_path`` (the
    load-path monitor's record, :mod:`exutorso.solve.loadpath`, when it probed), ``final_stability``
    (the inertia of the tangent at the equilibrium reached, :func:`exutorso.solve.loadpath.final_stability`)
    and, for a failed solve,
    the diagnosis (``stability``, ``worst_elements``, ``material_stability``, and
    ``diagnosis``: the readable paragraph the command line prints)."""
    from .solve.diagnosis import failure_message

    e = eq.engine
    out: dict[str, Any] = {
        "status": e.get("status", "converged" if eq.converged else "failed"),
        "reason": e.get("reason", "" if eq.converged else "unknown"),
        "message": e.get("message", ""),
        "load_factor_reached": e.get("load_factor", 1.0 if eq.converged else None),
        "adaptive_recoveries": e.get("adaptive_recoveries", 0),
        "history": e.get("history", []),
    }
    if "load_path" in e:
        out["load_path"] = e["load_path"]
    if "final_stability" in e:
        out["final_stability"] = e["final_stability"]
    if not eq.converged:
        for k in ("stability", "worst_elements", "material_stability"):
            if k in e:
                out[k] = e[k]
        out["diagnosis"] = failure_message({**out, "total_N": total_N})
    return out


def linear_solver_record(eq: Equilibrium) -> dict[str, Any]:
    """``solver.linear_solver`` of result.json: which linear solver the equilibrium's Newton
    loop ran (``used``: name -> factorisations), what was requested, what was skipped and
    why (``skipped``: name -> reason), the preconditioner's precision, and ``why``: one
    sentence; for PARDISO also the last factorisation's ``factor_type`` (``"LL^T"``, a
    Cholesky factor, or ``"LDL^T"``) and ``reproducible`` (its CNR mode)."""
    from .solve import linalg

    rec = dict(eq.engine.get("linear_solver") or {})
    used = rec.get("used", {})
    skipped = rec.get("skipped", {})
    requested = rec.get("requested", "")
    names = ", ".join(used) or "none"
    if requested in ("auto", "") and any(u in linalg.SOLVERS for u in used):
        before = [s for s in linalg.AUTO_ORDER if s in skipped]
        why = f"{names}: the first of the automatic order ({', '.join(linalg.AUTO_ORDER)}) that ran"
        if before:
            why += "; " + "; ".join(f"{skipped[s]}" for s in before)
    elif requested and requested in used:
        why = f"{names}: requested (solve.options.linear_solver = {requested!r})"
    elif requested:
        why = f"{names}: {requested!r} was requested but " + "; ".join(skipped.values())
    else:
        why = f"{names}: the engine's own solver"
    rec["why"] = why
    kr = eq.engine.get("krylov") or {}
    if "factor_precision" in kr:
        rec["factor_precision"] = kr["factor_precision"]
    # the last factorisation (the sensitivity solves' preconditioner): PARDISO's Cholesky
    # ("LL^T") or L D L^T, and whether it ran in its reproducible (CNR) mode
    info = getattr(eq.engine.get("preconditioner"), "info", None) or {}
    for key in ("factor_type", "reproducible"):
        if key in info:
            rec[key] = info[key]
    return rec


def _failed_summary(res: dict[str, Any], model: Model) -> dict[str, Any]:
    """A run that did not reach equilibrium reports no loaded quantities: only the rest
    Cobb angle, the solver's diagnosis and where the last state is."""
    c = res["cobb_deg"]
    res["cobb_deg"] = {"rest": c["rest"], "rest_end_vertebrae": c["rest_end_vertebrae"]}
    for k in ("spine", "reactions", "tissue"):
        res.pop(k, None)
    res["failed_state"] = "failed_state.npz (the last equilibrium on the load path, not a result)"
    return res


@dataclass
class Run:
    """A finished run: the model, its equilibrium and the summary written to result.json."""

    model: Model
    equilibrium: Equilibrium
    summary: dict[str, Any]
    out_dir: Path | None


def _summary(model: Model, eq: Equilibrium, ana: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
    L = model.loads
    res: dict[str, Any] = {
        "exutorso_version": __version__,
        "case": model.case.data["name"] if model.case is not None else "",
        "model": {
            "n_bodies": model.n_bones,
            "n_joints": len(model.joints),
            "n_dof": model.n_dof,
            "n_constraints": model.n_fixed,
            "n_free_dof": model.n_dof - model.n_fixed,
            "joint_types": {t: model.joints.types.count(t) for t in dict.fromkeys(model.joints.types)},
        },
        "load": {
            **L.info,
            "total_N": L.total(),
            "force_magnitude_sum_N": L.magnitude_sum(),
            "resultant_N": L.total_force(),
        },
        "cobb_deg": ana["cobb_deg"],
        "spine": ana["spine"],
        "solver": {
            "backend": model.plugins.get("engine", {}).get("name", ""),
            "converged": eq.converged,
            "newton_iterations": eq.newton_iterations,
            "residual_norm": eq.residual_norm,
            "load_steps": solver_history(eq),
            "linear_solver": linear_solver_record(eq),
            **solver_outcome(eq, L.total()),
        },
        "reactions": eq.reactions,
        "supports": _supports_summary(model),
        "timings_s": timings,
        "plugins": model.plugins,
    }
    if model.tissue is not None:
        q = model.tissue.mesh.quality
        res["model"].update({"n_tets": int(model.tissue.elements.n_tets), "n_nodes": int(len(model.tissue.mesh.nodes)),
                             "n_free_nodes": int(len(model.tissue.free)), "mesh_quality": q})
        res["tissue"] = ana.get("tissue", {})
        res["tissue"].update({"mu_pa": model.mu, "lambda_pa": model.lam})
        if hasattr(model.tissue.elements, "region_sizes"):
            res["tissue"]["regions"] = model.tissue.elements.region_sizes()
    res["resolved_case"] = model.case.data if model.case is not None else {}
    return res


def _supports_summary(model: Model) -> dict[str, Any]:
    """The support variant and the fixed global axes per bone, for result.json."""
    axes = "xyz"
    fixed = {model.bone_names[s.bone]: {"translation": [axes[a] for a in s.translation],
                                        "rotation": [axes[a] for a in s.rotation]} for s in model.supports}
    variant = model.case.data["supports"]["variant"] if model.case is not None else ""
    return {"variant": variant, "fixed": fixed}


def run(case: Case, out_dir: str | Path | None = None, overwrite: bool = False) -> Run:
    """Build, solve, analyse and (with ``out_dir``) write the result files.

    The folder is written as a whole (:class:`exutorso.rundir.RunDirectory`): an existing
    non-empty ``out_dir`` is refused before any work unless ``overwrite`` (then replaced
    entirely), a second run into the same folder is refused while the first holds it, and
    an error or interruption leaves nothing behind. A solve that did not reach
    equilibrium writes ``result.json`` (``solver.status = "failed"``, no loaded
    quantities) and ``failed_state.npz`` instead of ``features.npz``."""
    if out_dir is None:
        return _run_into(case, None)
    with RunDirectory(out_dir, overwrite) as stage:
        r = _run_into(case, stage)
    r.out_dir = Path(out_dir)
    return r


def _run_into(case: Case, out_dir: str | Path | None = None) -> Run:
    """:func:`run` writing into ``out_dir`` directly (the staging folder)."""
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    with progress.stage("building the model (subject, tissue mesh, loads)"):
        model = build(case)
    t_build = time.perf_counter() - t0
    if model.loads.contact is not None:
        with progress.stage("putting the brace on (contact solves, strap tension fitted to the target force)"):
            eq = solve(model)
    else:
        eq = solve(model)
    contact = None
    sens_model, sens_eq = model, eq
    if model.loads.contact is not None:
        from .solve import fitting

        t0 = time.perf_counter()
        st = fitting.contact_state(model, eq)
        fp = eq.engine.get("contact_fixed_point", {})
        contact = {**st["summary"], "converged": bool(eq.converged), "put_on": eq.engine.get("put_on", {}),
                   "friction_rounds": fp.get("rounds", 0)}
        mf = None
        if eq.converged:  # the paper's workflow: the contact field as a fixed load
            mf, eq_f = fixed_field(model, eq)
            dpos = float(np.abs(eq_f.position - eq.position).max())
            contact["fixed_field"] = {"converged": bool(eq_f.converged), "newton_iterations": eq_f.newton_iterations,
                                      "max_bone_position_difference_m": dpos,
                                      "total_force_magnitude_N": float(np.linalg.norm(mf.loads.node_force,
                                                                                      axis=1).sum())}
            if case.data["sensitivity"]["brace"] == "fixed_forces":
                sens_model, sens_eq = mf, eq_f
        contact["time_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ana = analyse(model, eq)
    t_an = time.perf_counter() - t0
    timings = {"build": t_build, **{f"build.{k}": v for k, v in model.timings.items()},
               **{f"equilibrium.{k}": v for k, v in eq.timings.items()}, "analyse": t_an}
    sens = None
    if case.data["sensitivity"]["enabled"] and eq.converged:
        with progress.stage("sensitivities"):
            sens = sensitivities(sens_model, sens_eq)
        timings["sensitivity"] = sens["timings_s"]["sensitivity_step"]
        if "validation" in sens:
            timings["validation"] = sens["timings_s"]["validation"]
        if "fd_check" in sens:
            timings["fd_check"] = sens["fd_check"]["time_s"]
    timings["total"] = time.perf_counter() - t_all
    summary = _summary(model, eq, ana, timings)
    if contact is not None:
        summary["load"]["contact"] = contact
        summary["load"]["total_N"] = contact["total_normal_N"]
        summary["load"]["resultant_N"] = (-np.asarray(contact["net_force_on_brace_N"])).tolist()
    if case.data.get("design") and eq.converged:  # the design measures (exutorso/design.py)
        from .design import run_summary

        summary["design"] = run_summary(model, eq)
    if sens is not None:
        summary["sensitivity"] = _sensitivity_summary(model, sens, timings)
        summary["sensitivity"]["brace"] = case.data["sensitivity"]["brace"] if contact is not None else "none"
    field = mf if contact is not None else model
    if eq.converged and field is not None and field.loads.node_force is not None and model.tissue is not None:
        from .analysis.decomposition import field_levels

        # the skin field per vertebral level: net force and moment about the spinal axis
        summary["load"]["levels"] = field_levels(model, field.loads.node_force)
    if not eq.converged:
        summary = _failed_summary(summary, model)
        if contact is not None:  # the totals of a state that is no equilibrium are no result
            summary["load"]["contact"] = {k: contact[k] for k in ("converged", "put_on", "friction_rounds")}
            summary["load"].pop("total_N", None)
            summary["load"].pop("resultant_N", None)
    out = None
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {"z_rest": ana["z_rest"], "z_loaded": ana["z_loaded"], "bone": model.features.bone_name.astype(str)}
        if case.data["output"]["tissue_nodes"] and eq.nodes is not None:
            arrays["nodes_rest"] = model.tissue.mesh.nodes
            arrays["nodes_loaded"] = eq.nodes
            arrays["tets"] = model.tissue.mesh.tets
        write_text(out / "case.resolved.toml", dumps_toml(case.data))
        if not eq.converged:
            write_npz(out / "failed_state.npz", q=eq.q, load_factor=np.float64(summary["solver"]["load_factor_reached"]
                                                                               or 0.0),
                      z_rest=ana["z_rest"], z_last_equilibrium=ana["z_loaded"], bone=arrays["bone"],
                      **({"nodes_last_equilibrium": eq.nodes} if eq.nodes is not None else {}),
                      residual_history=np.array([h["residual"] for h in summary["solver"]["history"]]))
        elif case.data["output"]["features"]:
            write_npz(out / "features.npz", **arrays)
        field_model = mf if contact is not None else model
        if field_model is not None and field_model.loads.node_force is not None:
            nf = field_model.loads.node_force
            ids = np.flatnonzero(np.linalg.norm(nf, axis=1) > 0)
            write_npz(out / "skin_forces.npz", points=model.tissue.mesh.nodes[ids], forces=nf[ids], node_ids=ids)
        if contact is not None and eq.converged:
            _write_brace(out, model, eq)
            from .solve.fitting import contact_pairs

            write_npz(out / "contact_pairs.npz", **contact_pairs(model, eq))
        if sens is not None:
            _write_sensitivity(out, model, sens)
        write_json(out / "result.json", summary)
        if not eq.converged:  # no figures, report or geometry of a state that is no result
            return Run(model=model, equilibrium=eq, summary=summary, out_dir=out)
        write_geometry(out, model, eq)
        if case.data["output"]["report"]:
            with progress.stage("report.html and figures"):
                write_report([out])
        if case.data["output"]["vtk"]:
            with progress.stage("ParaView files (vtk/)"):
                write_vtk(out)
    return Run(model=model, equilibrium=eq, summary=summary, out_dir=out)


#: What a warm re-solve (:func:`resolve`) may change: parameter ratios and the load's options;
#: the subject, mesh, supports and engine stay those of the previous run.
RESOLVE_PREFIXES = ("params.", "load.options.")


def resolve(previous: Run, changes: dict[str, Any] | list[str], backend: str | None = None) -> Run:
    """Re-solve a converged run after a small change, warm-started from its equilibrium.

    ``changes``: ``{"params.kv_gamma": 1.01}``, ``{"load.options.main_depth_m": 0.026}``,
    ``{"load.options.total_N": 255.0}`` (or ``["key=value", ...]`` as ``--set`` takes
    them); only ``params.*`` and ``load.options.*`` (:data:`RESOLVE_PREFIXES`). The model
    keeps its subject, mesh and supports (no re-meshing); the solve starts from the
    previous coordinates in one load step. A contact brace starts from the brace already
    on, with its friction state and strap tension; with a force target the tension is
    solved with it (the bordered system). Returns a :class:`Run` without files
    (``summary`` as :func:`run` would write it, less the sensitivities; ``summary["resolve"]``
    says what was changed and how the solve started).

    A pad or field load, or a frictionless brace, has one equilibrium, so the answer is a
    cold solve's to the solver tolerance. With friction the equilibrium depends on the
    path: the warm answer is that of the brace adjusted while worn (the orthotist's
    path), within friction's path effect of a new put-on (measured in ``benchmarks/``)."""
    model, eq = previous.model, previous.equilibrium
    if not eq.converged:
        raise ValueError("resolve: the previous run did not reach equilibrium; solve the changed case from rest")
    if model.case is None:
        raise ValueError("resolve: the previous model has no case to change")
    keys = list(changes) if isinstance(changes, dict) else [str(c).split("=", 1)[0].strip() for c in changes]
    bad = [k for k in keys if not k.startswith(RESOLVE_PREFIXES)]
    if bad:
        raise ValueError(f"resolve: {bad[0]!r} changes the model itself; a warm re-solve changes only "
                         + ", ".join(f"{p}*" for p in RESOLVE_PREFIXES) + " (build and solve the changed case)")
    t_all = time.perf_counter()
    case = model.case.with_overrides(changes)
    m = model.with_params(case.data["params"])
    if any(k.startswith("load.options.") for k in keys):
        from .mechanics.params import with_load_values

        if model.load_context is None:
            raise ValueError("resolve: the previous model keeps no load context to rebuild its loads with")
        ld = case.data["load"]
        scen = registry.create("load", ld["scenario"], ld["options"], f"{case.path} [load]", prefix="load.options.")
        m = replace(m, loads=with_load_values(scen, case.data["params"]).build(model.load_context),
                    load_scenario=scen)
    m = replace(m, case=case)
    engine = engine_of(m, backend or eq.engine.get("backend"))
    settings = replace(SolveSettings.from_case(case), q0=eq.q, load_steps=1)
    C, C0 = m.loads.contact, model.loads.contact
    start = "warm"
    if C is not None:
        same = C0 is not None and np.array_equal(C.pair_node, C0.pair_node) and np.array_equal(C.pair_half,
                                                                                               C0.pair_half)
        from .solve.fitting import force_target

        target = force_target(m)
        if not same or not C.coulomb or (target is not None and not getattr(engine, "force_target", False)):
            start = "cold (the contact pairs changed)" if not same else "cold (no warm force target here)"
            eq2 = solve(m, backend or eq.engine.get("backend"))
        else:
            m, eq2 = warm_contact_solve(m, model, eq, engine)
    else:
        eq2 = engine.solve(m, settings)
    ana = analyse(m, eq2)
    summary = _summary(m, eq2, ana, {"resolve": time.perf_counter() - t_all})
    if C is not None and eq2.converged:
        from .solve import fitting

        summary["load"]["contact"] = {**fitting.contact_state(m, eq2)["summary"], "converged": True,
                                      "put_on": eq2.engine.get("put_on", {})}
    summary["resolve"] = {"changes": changes if isinstance(changes, dict) else list(changes), "start": start,
                          "newton_iterations": eq2.newton_iterations}
    return Run(model=m, equilibrium=eq2, summary=summary, out_dir=None)


def warm_contact_solve(m: Model, model0: Model, eq0: Equilibrium, engine=None) -> tuple[Model, Equilibrium]:
    """The contact brace of ``m`` solved from the converged contact equilibrium ``eq0`` of
    ``model0`` (the same contact pairs): the brace already on, with its friction state and
    strap tension, one load step; with a force target the strap tension is solved with it
    (the bordered system from the first iteration). Returns ``(model, equilibrium)``: the
    model is ``m``, with a contact of its own when ``m`` shares ``model0``'s (a model with
    other ratios shares its loads); ``engine["put_on"]`` records the solve as
    :func:`exutorso.solve.fitting.put_on` does."""
    engine = engine or engine_of(m, eq0.engine.get("backend"))
    if m.loads.contact is model0.loads.contact:  # (a model with other ratios shares its loads)
        m = replace(m, loads=replace(m.loads, contact=replace(m.loads.contact, links=replace(m.loads.contact.links))))
    C, C0 = m.loads.contact, model0.loads.contact
    settings = replace(SolveSettings.from_case(m.case), q0=eq0.q, load_steps=1)
    from .solve import fitting

    target = fitting.force_target(m)
    solved_T = float(eq0.engine.get("strap_tension_N", C0.strap_tension))  # (C0 may have been re-tensioned since)
    C.set_history(eq0.engine["contact_history"])
    C.links.T_from = solved_T  # the brace already on: no positioning, pads in place
    C.set_strap_tension(solved_T if target is not None else float(C.strap_tension))
    C.target_N = target
    t0 = time.perf_counter()
    try:
        eq = engine.solve(m, settings)
    finally:
        C.links.T_from = None
        C.target_N = None
    return m, fitting.record_one_solve(m, eq, target, solved_T, "warm re-solve of the brace already on", t0)


def study(study, out_dir: str | Path, overrides: list[str] | None = None, scheduler: str | None = None,
          n_workers: int | None = None, client=None, retry_failed: bool = False, progress: bool | None = None):
    """Run (or resume) a study on Dask (:mod:`exutorso.study`): ``study`` is a study file,
    a dictionary or a :class:`exutorso.study.Study`; ``scheduler`` the address of an
    existing Dask scheduler (default: the study's, else a LocalCluster of ``n_workers``
    processes) or ``client`` a ``dask.distributed.Client``. Returns a
    :class:`exutorso.study.StudyResult` (records, analysis, summary, folder)."""
    from .study import Study, load_study, run_study, study_from_dict

    if isinstance(study, dict):
        study = study_from_dict(study, overrides)
    elif not isinstance(study, Study):
        study = load_study(study, overrides)
    elif overrides:
        raise ValueError("study: overrides apply to a study file or dictionary, not to a validated Study")
    return run_study(study, out_dir, scheduler=scheduler, n_workers=n_workers, client=client,
                     retry_failed=retry_failed, progress=progress)


@dataclass
class DesignRun:
    """A finished brace design: the optimisation (:class:`exutorso.design.DesignResult`),
    the runs of the start and the optimised design, and the summary written to design.json."""

    result: Any
    start_run: Run
    optimised_run: Run
    summary: dict[str, Any]
    out_dir: Path | None


def design(case: Case, out_dir: str | Path | None = None, overwrite: bool = False, check_fd: bool = False,
           max_iterations: int | None = None, log=None) -> DesignRun:
    """Optimise the brace of a case by adjoint gradients (:mod:`exutorso.design`).

    1. The start design is run as ``exutorso run`` runs it (a contact brace is put on and its
       straps fitted to the target force): ``OUT/start/``;
    2. (``check_fd``) the adjoint gradients at the start against central differences of full
       solves;
    3. the constrained optimisation (``design.method``), each design solved from the last one;
    4. the best feasible design is written as a case (``OUT/case.optimised.toml``) and run from
       it as ``exutorso run`` would (``OUT/optimised/``: result.json with the design measures,
       the brace mesh, the skin force field, sensitivities and report);
    5. ``OUT/design.json`` (variables, measures before and after, constraints, counts of
       solves, the check), ``OUT/history.csv`` / ``history.json`` (every evaluation: design,
       objective, constraints, gradient norm, status) and ``OUT/report.html`` (start and
       optimised side by side).

    ``out_dir`` is written as a whole (:class:`exutorso.rundir.RunDirectory`)."""
    if out_dir is None:
        raise ValueError("design: give out_dir (the design folder to write)")
    import importlib

    from .case import load_case

    dz = importlib.import_module("exutorso.design")  # (the package's name ``design`` is this function)

    dz.spec_of(case)  # a bad [design] table is refused before any work
    t_all = time.perf_counter()
    with RunDirectory(out_dir, overwrite) as stage:
        stage = Path(stage)
        spec = dz.spec_of(case)
        data0 = dict(case.data)
        data0["design"] = spec
        case0 = Case(data=data0, path=case.path)
        with progress.stage("the start design (as exutorso run runs it)"):
            r0 = _run_into(case0, stage / "start")
        if not r0.equilibrium.converged:
            from .solve.diagnosis import NoEquilibrium

            raise NoEquilibrium(f"design: the start design of {case.path} has no equilibrium "
                                f"({r0.summary['solver'].get('diagnosis', '')})")
        problem = dz.Problem(case0, r0.model, r0.equilibrium)
        n_start = len(r0.equilibrium.engine.get("put_on", {}).get("solves", [])) or 1
        t0 = time.perf_counter()
        vals, grads = problem.gradients(problem.x0, r0.model, r0.equilibrium)
        start = dz.Point(x=problem.x0, model=r0.model, eq=r0.equilibrium, values=vals, grads=grads,
                         seconds=time.perf_counter() - t0)
        fd = None
        if check_fd:
            with progress.stage("finite-difference check of the design gradients"):
                fd = dz.fd_check(problem, start)
        n_fd = problem.n_solves
        with progress.stage("optimising the brace"):
            res = dz.optimise(problem, start, max_iterations, log=log)
        best = res.best
        note = (f"Brace optimised by exutorso design from {case.path}: objective {spec['objective']} "
                f"{start.values[spec['objective']]:.6g} -> {best.values[spec['objective']]:.6g} "
                f"(in the optimiser's solve); re-run with: exutorso run case.optimised.toml --out DIR")
        text = dz.optimised_case_text(problem, best.x, note)
        write_text(stage / "case.optimised.toml", text)
        case1 = load_case(stage / "case.optimised.toml")
        with progress.stage("the optimised design (run from its case file)"):
            r1 = _run_into(case1, stage / "optimised")
        obj = spec["objective"]
        c0, _ = problem.constraints(start.values)
        c1, _ = problem.constraints(best.values)
        rerun = r1.summary.get("design", {})
        summary: dict[str, Any] = {
            "exutorso_version": __version__,
            "case": str(case.path) if case.path is not None else "",
            "scenario": problem.scenario,
            "objective": obj,
            "spec": spec,
            "variables": [{"name": v.name, "kind": v.kind, "bounds": [v.lower, v.upper], "start": float(x0),
                           "optimised": float(x1)} for v, x0, x1 in zip(problem.variables, start.x, best.x)],
            "start": {"values": start.values, "constraints": dict(zip(problem.constraint_names(), c0.tolist())),
                      "gradients": {k: g.tolist() for k, g in start.grads.items()}},
            "optimised": {"values": best.values, "constraints": dict(zip(problem.constraint_names(), c1.tolist())),
                          "gradients": {k: g.tolist() for k, g in best.grads.items()},
                          "feasible": bool(np.all(c1 >= -1e-6))},
            "rerun": {"objective_value": rerun.get("objective_value"), "measures": rerun.get("measures"),
                      "objective_difference": (rerun.get("objective_value", float("nan"))
                                               - best.values[obj]) if rerun else None,
                      "note": ("the optimised case run from rest as exutorso run runs it; a contact brace with "
                               "friction is put on along another friction path than the optimiser's re-fits")},
            "main_pad": {"start": dz.main_pad(problem, start.x), "optimised": dz.main_pad(problem, best.x)},
            "optimiser": {"method": spec["method"], "message": res.message, "success": res.success,
                          "iterations": res.iterations, "evaluations": len(res.history),
                          "rejected": sum(1 for h in res.history if h["status"] != "converged")},
            "solves": {"start": n_start, "fd_check": n_fd, "optimiser": problem.n_solves - n_fd,
                       "optimiser_failed": problem.n_failed, "rerun": len(r1.equilibrium.engine.get(
                           "put_on", {}).get("solves", [])) or 1},
            "timings_s": {"optimise": res.seconds, "total": time.perf_counter() - t_all},
        }
        if fd is not None:
            summary["fd_check"] = fd
        write_json(stage / "design.json", summary)
        write_json(stage / "history.json", res.history)
        write_text(stage / "history.csv", dz.history_csv(res.history))
        if case.data["output"]["report"] and r0.out_dir is not None:
            write_report([stage / "start", stage / "optimised"], out=stage / "report.html")
    return DesignRun(result=res, start_run=r0, optimised_run=r1, summary=summary, out_dir=Path(out_dir))
