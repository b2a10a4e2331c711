"""``result.json``: the summary of a run, built from its model, equilibrium, analysis and
timings (:func:`summarise`), or of a run whose solve failed (:func:`failed_summary`); the
solver's outcome, the linear solver's record and the sensitivity summary in it."""

from __future__ import annotations

from typing import Any

from ._version import __version__
from .model import Model
from .report.geometry import solver_history
from .solvers.equilibrium import Equilibrium


def sensitivity_summary(model: Model, sens: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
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


def solver_outcome(eq: Equilibrium, total_N: float | None = None) -> dict[str, Any]:
    """``solver.status``, ``reason``, ``message``, ``load_factor_reached``,
    ``adaptive_recoveries``, ``history`` (per Newton iteration), ``load_path`` (the
    load-path monitor's record, :mod:`exutorso.solvers.loadpath`, when it probed), ``final_stability``
    (the inertia of the tangent at the equilibrium reached, :func:`exutorso.solvers.loadpath.final_stability`)
    and, for a failed solve,
    the diagnosis (``stability``, ``worst_elements``, ``material_stability``, and
    ``diagnosis``: the readable paragraph the command line prints)."""
    from .solvers.diagnosis import failure_message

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
    from .solvers import linalg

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


def failed_summary(res: dict[str, Any], model: Model) -> dict[str, Any]:
    """A run that did not reach equilibrium reports no loaded quantities: only the rest
    Cobb angle, the solver's diagnosis and where the last state is."""
    c = res["cobb_deg"]
    res["cobb_deg"] = {"rest": c["rest"], "rest_end_vertebrae": c["rest_end_vertebrae"]}
    for k in ("spine", "reactions", "tissue"):
        res.pop(k, None)
    res["failed_state"] = "failed_state.npz (the last equilibrium on the load path, not a result)"
    return res


def summarise(model: Model, eq: Equilibrium, ana: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
    from .mechanics.gravity import without_gravity

    L = without_gravity(model.loads, model.gravity)  # the load scenario's totals; gravity under load.gravity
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
            **({"gravity": model.loads.info["gravity"]} if model.gravity is not None else {}),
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
        "supports": supports_summary(model),
        "timings_s": timings,
        "plugins": model.plugins,
    }
    if model.subject is not None and model.subject.meta.get("repairs"):  # a user's meshes, repaired on reading
        res["model"]["surface_repairs"] = model.subject.meta["repairs"]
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


def supports_summary(model: Model) -> dict[str, Any]:
    """The support variant and the fixed global axes per bone, for result.json."""
    axes = "xyz"
    fixed = {model.bone_names[s.bone]: {"translation": [axes[a] for a in s.translation],
                                        "rotation": [axes[a] for a in s.rotation]} for s in model.supports}
    variant = model.case.data["supports"]["variant"] if model.case is not None else ""
    return {"variant": variant, "fixed": fixed}
