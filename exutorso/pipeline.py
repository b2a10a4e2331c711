"""The run pipeline: a case -> model -> equilibrium -> analysis -> the run folder.

    case -> :func:`build` (subject, joints, tissue, loads) -> :func:`solve` (the engine backend;
    a contact brace put on and fitted to its target force) -> :func:`sensitivities` (S, eqs.
    12/13) -> :func:`analyse` (Cobb angles, displacements) -> :func:`run` (all of it, written
    to the run folder as a whole); :func:`resolve` re-solves a finished run after a small change.

The command line (``exutorso run``), the Python API (:mod:`exutorso.api`), the studies'
workers and brace design all call this module; it calls none of them.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import registry
from .case import Case, dumps_toml
from .solvers.equilibrium import Equilibrium, SolveSettings, feature_points, rest_state, spine_angles
from .model import Model, build_model  # noqa: F401  (build_model: reuse a subject)
from .report import progress, write_report, write_vtk
from .report.geometry import write_geometry
from .results import write_json, write_npz, write_text
from .rundir import RunDirectory
from . import summary as result_summary


def build(case: Case) -> Model:
    """Build the model of a case (subject, joints, tissue, loads, features)."""
    return build_model(case)


def solve(model: Model, backend: str | None = None, settings: SolveSettings | None = None) -> Equilibrium:
    """Static equilibrium of a model with the named engine backend (default: the case's)."""
    if settings is None:
        settings = SolveSettings.from_case(model.case) if model.case is not None else SolveSettings()
    from .solvers.diagnosis import check_supports

    check_supports(model, f"{model.case.path if model.case is not None else '<model>'}: [supports]")
    engine = engine_of(model, backend)
    if model.contact is not None:  # a contact brace: put it on, straps adjusted to the target force
        from .solvers.fitting import put_on

        from .solvers.fitting import force_target

        target = force_target(model)
        from dataclasses import replace as _replace

        # with gravity, the torso stands first (gravity alone), then the brace is put on
        # (docs/theory.md, "Gravity and the gravity-free rest shape")
        standing = gravity_start(model, engine, settings)

        def one(m, q0):
            q0 = standing if q0 is None else q0
            return engine.solve(m, settings if q0 is None else _replace(settings, q0=q0, load_steps=1))

        if target is not None and model.contact.coulomb and getattr(engine, "force_target", False):
            from .solvers.fitting import put_on_bordered

            return put_on_bordered(model, one, target)
        return put_on(model, one, target, retension=getattr(engine, "warm_start", False))
    return engine.solve(model, settings)


def gravity_start(model: Model, engine, settings: SolveSettings) -> np.ndarray | None:
    """The coordinates a contact brace is put on from when gravity is on: the torso's
    equilibrium under gravity alone (the brace off, at its rest pose), so the brace goes on a
    standing torso; None without gravity or with an engine that takes no warm start."""
    if model.gravity is None or model.contact is None or not getattr(engine, "warm_start", False):
        return None
    off = replace(model, contact=None)  # (its loads: gravity's and the scenario's own dead loads)
    eq = engine.solve(off, settings)
    if not eq.converged:
        from .solvers.diagnosis import NoEquilibrium

        raise NoEquilibrium(f"gravity: the torso under gravity alone (before the brace is put on) did not reach "
                            f"equilibrium (residual {eq.residual_norm:.3g})")
    n_brace = model.n_dof - off.n_dof
    return np.concatenate([np.asarray(eq.q, float), np.zeros(n_brace)])


def fixed_field(model: Model, eq: Equilibrium, backend: str | None = None) -> tuple[Model, Equilibrium]:
    """The paper's workflow after a contact solve: the torso under the brace's skin force
    field as a fixed load (:func:`exutorso.solvers.fitting.fixed_field_model`) and its equilibrium,
    solved from the contact equilibrium (one load step): the same state to the solver
    tolerance, in the coordinates of a model without the brace."""
    from .solvers.fitting import fixed_field_model, torso_coordinates

    mf = fixed_field_model(model, eq)
    if model.gravity is not None:  # the field replaces the brace (and its loads); gravity stays
        from .model import complete_loads

        mf = replace(mf, loads=complete_loads(mf, mf.loads))
    settings = SolveSettings.from_case(model.case) if model.case is not None else SolveSettings()
    engine = engine_of(mf, backend or eq.engine.get("backend"))
    if getattr(engine, "warm_start", False):
        settings.q0, settings.load_steps = torso_coordinates(model, eq.q), 1
    return mf, engine.solve(mf, settings)


def scenario_loads(model: Model):
    """The load scenario's loads of a model (its ``loads`` less gravity's forces): what the
    brace or the pads push, for the result's load totals and skin field."""
    from .mechanics.gravity import without_gravity

    return without_gravity(model.loads, model.gravity)


def engine_of(model: Model, backend: str | None = None):
    """The engine backend instance a model's case selects (or ``backend``), with the
    case's ``solve.options`` when it is the case's own backend."""
    case = model.case
    own = case.data["solve"]["backend"] if case is not None else "exudyn"
    name = backend or own
    opts = case.data["solve"]["options"] if (case is not None and name == own) else {}
    return registry.create("engine", name, opts, "[solve]", prefix="solve.options.")


def parameterisation_of(model: Model, mode: str = "grouped", subset: list[str] | None = None,
                        extra: list[str] | None = None):
    """The parameters ``xi`` of a model's sensitivities (:func:`exutorso.mechanics.params.parameterisation`):
    the joint stiffness ratios in ``mode``, the joint law's own parameters, the tissue's
    (``mu``, ``lambda``, per region) when it has tissue, the load scenario's differentiable
    parameters; ``subset`` of them, and ``extra`` keys."""
    from .mechanics.params import parameterisation

    law_params = list(getattr(model.joint_law, "parameters", None) or {})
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
    return par


def sensitivities(model: Model, eq: Equilibrium, params: list[str] | None = None, mode: str | None = None,
                check_fd: bool | None = None, validate: bool | None = None, backend: str | None = None
                ) -> dict[str, Any]:
    """Implicit sensitivity matrix ``S = dz/dxi`` at an equilibrium, with its analysis
    (ranking, SVD, tolerances) and, on request, the finite-difference check and the
    Fig. 4 validation. Arguments default to the case's ``[sensitivity]`` table; the
    engine backend is the one that computed ``eq`` (its coordinates are that backend's),
    and a different ``backend`` is an error."""
    from .analysis import sensitivity as sen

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
    if model.contact is not None:
        # the brace kept in contact (held where it is, its forces free to change): the contact
        # tangent with the friction state of this equilibrium; see Engine.linearize
        # (the anchors the equilibrium was solved from, before the return mapping moved the
        # slipping ones onto their cones: the same forces, and the tangent of that solve)
        from .solvers.fitting import solved_history

        model.contact.set_history(solved_history(eq))
        if check_fd or validate:
            raise ValueError("sensitivities: the finite-difference check and the validation re-solve the model; "
                             "with sensitivity.brace = 'in_contact' they are not available (use 'fixed_forces')")
    par = parameterisation_of(model, mode, subset, cfg.get("extra_params") or None)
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
            # per vertebra its centre and orientation angles, at rest and loaded (the frame of
            # observation files; exutorso/analysis/poses.py)
            "vertebrae": vertebra_poses_record(model, rest, eq),
        },
    }
    if model.tissue is not None and eq.nodes is not None:
        lam = model.tissue.elements.principal_stretches(eq.nodes)
        out["tissue"] = {"principal_stretch_min": float(lam.min()), "principal_stretch_max": float(lam.max())}
    return out


def vertebra_poses_record(model: Model, rest: Equilibrium, eq: Equilibrium) -> dict[str, Any]:
    """``spine.vertebrae`` of result.json: per vertebra ``centre_rest_mm``, ``centre_mm``,
    ``angles_rest_deg`` and ``angles_deg`` (frontal, sagittal, axial; docs/theory.md,
    "Observations and personalisation")."""
    from .analysis.poses import poses_record

    r0 = poses_record(model, rest.position, rest.rotation)
    r1 = poses_record(model, eq.position, eq.rotation)
    return {v: {"centre_rest_mm": r0[v]["centre_mm"], "centre_mm": r1[v]["centre_mm"],
                "angles_rest_deg": r0[v]["angles_deg"], "angles_deg": r1[v]["angles_deg"]} for v in r0}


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


def patch_record(model: Model, pair_pressure_pa: np.ndarray) -> dict[str, Any]:
    """``load.contact``'s patch pressure: the largest mean pressure over a skin patch of
    ``design.pressure_patch_cm2`` (default 10 cm^2) at the rest skin (docs/theory.md, "Skin
    pressure field and patch measure")."""
    from .mechanics.skin_pressure import DEFAULT_PATCH_AREA_CM2, patch_of

    design = (model.case.data.get("design") if model.case is not None else None) or {}
    area = design.get("pressure_patch_cm2", DEFAULT_PATCH_AREA_CM2)
    return patch_of(model.tissue.mesh, area).record(model.contact.pair_node, pair_pressure_pa)


def contact_record(model: Model, eq: Equilibrium) -> dict[str, Any]:
    """``load.contact`` of a contact equilibrium (a run's and a warm re-solve's): the pairs'
    totals and state (:func:`exutorso.solvers.fitting.contact_state`), the patch pressure
    (:func:`patch_record`), whether it converged and how the brace was put on."""
    from .solvers import fitting

    st = fitting.contact_state(model, eq)
    return {**st["summary"], **patch_record(model, st["forces"]["pressure"]),
            "converged": bool(eq.converged), "put_on": eq.engine.get("put_on", {})}


@dataclass
class WornBrace:
    """What a run does with a brace in contact once it is on: its record in ``result.json``
    (``load.contact``), the paper's fixed skin field (the contact solution's skin forces as a
    dead load, :func:`fixed_field`) and the brace's files."""

    record: dict[str, Any]
    field_model: Model | None = None
    field_eq: Equilibrium | None = None
    brace: str = "fixed_forces"

    @classmethod
    def of(cls, case: Case, model: Model, eq: Equilibrium) -> "WornBrace":
        t0 = time.perf_counter()
        rec = {**contact_record(model, eq),
               "friction_rounds": eq.engine.get("contact_fixed_point", {}).get("rounds", 0)}
        worn = cls(record=rec, brace=case.data["sensitivity"]["brace"])
        if eq.converged:  # the paper's workflow: the contact field as a fixed load
            worn.field_model, worn.field_eq = mf, eq_f = fixed_field(model, eq)
            rec["fixed_field"] = {"converged": bool(eq_f.converged), "newton_iterations": eq_f.newton_iterations,
                                  "max_bone_position_difference_m": float(np.abs(eq_f.position - eq.position).max()),
                                  "total_force_magnitude_N": float(np.linalg.norm(scenario_loads(mf).node_force,
                                                                                  axis=1).sum())}
        rec["time_s"] = time.perf_counter() - t0
        return worn

    def sensitivity_problem(self, model: Model, eq: Equilibrium) -> tuple[Model, Equilibrium]:
        """The model and equilibrium the sensitivities linearise: the fixed field's
        (``sensitivity.brace = "fixed_forces"``), or the brace held in contact."""
        if self.brace == "fixed_forces" and self.field_model is not None:
            return self.field_model, self.field_eq
        return model, eq

    def into_summary(self, summary: dict[str, Any]) -> None:
        summary["load"]["contact"] = self.record
        summary["load"]["total_N"] = self.record["total_normal_N"]
        summary["load"]["resultant_N"] = (-np.asarray(self.record["net_force_on_brace_N"])).tolist()

    def into_failed_summary(self, summary: dict[str, Any]) -> None:
        """The totals of a state that is no equilibrium are no result."""
        summary["load"]["contact"] = {k: self.record[k] for k in ("converged", "put_on", "friction_rounds")}
        summary["load"].pop("total_N", None)
        summary["load"].pop("resultant_N", None)

    def write(self, out: Path, model: Model, eq: Equilibrium) -> None:
        """The brace's inner surface as designed (``brace_rest.ply``) and in place
        (``brace_loaded.ply``), and the contact pairs (``contact_pairs.npz``)."""
        from .results import write_bytes
        from .solvers.fitting import contact_pairs

        C = model.contact
        p, A = eq.engine["brace_pose"]
        placed = C.shape.trimesh(1.0, poses=[(p[h], A[h], C.c0[h]) for h in (0, 1)])
        # in metres, declared in the header: read back as a user brace (load.options.mesh) as they are
        write_bytes(out / "brace_rest.ply", brace_file_bytes(designed_brace(model), "ply", "m"))
        write_bytes(out / "brace_loaded.ply", brace_file_bytes(placed, "ply", "m"))
        write_npz(out / "contact_pairs.npz", **contact_pairs(model, eq))


def designed_brace(model: Model):
    """The inner surface of a contact brace's shell as designed: its two halves with the pads
    pushed in, in the rest frame of the subject, before it is put on (``trimesh``, metres)."""
    if model.contact is None:
        raise ValueError("designed_brace: the model has no brace in contact (load.scenario = 'contact_brace')")
    return model.contact.shape.trimesh(1.0)


def brace_file_bytes(mesh, fmt: str, units: str) -> bytes:
    """A brace surface (``trimesh`` in metres) as the bytes of a binary STL or PLY file with
    its coordinates in ``units`` ('m' or 'mm'). A PLY file declares them in its header
    (``comment units mm``); an STL file cannot (``load.options.mesh`` reads a file that
    declares none in millimetres, ``mesh_units = "auto"``)."""
    from .mechanics.brace import ply_with_units

    if units not in ("m", "mm"):
        raise ValueError(f"brace_file_bytes: units = {units!r}; valid: 'm', 'mm'")
    if fmt not in ("stl", "ply"):
        raise ValueError(f"brace_file_bytes: fmt = {fmt!r}; valid: 'stl', 'ply'")
    m = mesh.copy()
    if units == "mm":
        m.apply_scale(1e3)
    data = m.export(file_type=fmt)
    return ply_with_units(data, units) if fmt == "ply" else data


@dataclass
class Run:
    """A finished run: the model, its equilibrium and the summary written to result.json."""

    model: Model
    equilibrium: Equilibrium
    summary: dict[str, Any]
    out_dir: Path | None


def run(case: Case, out_dir: str | Path | None = None, overwrite: bool = False) -> Run:
    """Build, solve, analyse and (with ``out_dir``) write the result files.

    The folder is written as a whole (:class:`exutorso.rundir.RunDirectory`): an existing
    non-empty ``out_dir`` is refused before any work unless ``overwrite`` (then replaced
    entirely), a second run into the same folder is refused while the first holds it, and
    an error or interruption leaves nothing behind. A solve that did not reach
    equilibrium writes ``result.json`` (``solver.status = "failed"``, no loaded
    quantities) and ``failed_state.npz`` instead of ``features.npz``."""
    if out_dir is None:
        return run_into(case, None)
    with RunDirectory(out_dir, overwrite) as stage:
        r = run_into(case, stage)
    r.out_dir = Path(out_dir)
    return r


def run_into(case: Case, out_dir: str | Path | None = None) -> Run:
    """:func:`run` writing into ``out_dir`` directly (the staging folder)."""
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    with progress.stage("building the model (subject, tissue mesh, loads)"):
        model = build(case)
    t_build = time.perf_counter() - t0
    stage = ("putting the brace on (contact solves, strap tension fitted to the target force)"
             if model.contact is not None else "")
    with progress.stage(stage) if stage else contextlib.nullcontext():
        eq = solve(model)
    worn = WornBrace.of(case, model, eq) if model.contact is not None else None
    sens_model, sens_eq = worn.sensitivity_problem(model, eq) if worn is not None else (model, eq)
    field = worn.field_model if worn is not None else model  # the skin field, a dead load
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
    summary = result_summary.summarise(model, eq, ana, timings)
    if worn is not None:
        worn.into_summary(summary)
    if case.data.get("design") and eq.converged:  # the design measures (exutorso/design/measures.py)
        from .design.measures import design_summary

        summary["design"] = design_summary(model, eq)
    if sens is not None:
        summary["sensitivity"] = result_summary.sensitivity_summary(model, sens, timings)
        summary["sensitivity"]["brace"] = case.data["sensitivity"]["brace"] if worn is not None else "none"
        if model.gravity is not None:  # what S holds fixed with gravity (docs/theory.md, "Gravity ...")
            summary["sensitivity"]["gravity"] = (
                "the reference geometry held fixed (the rest shape, or the standing geometry without one): the "
                "columns include how each parameter changes the sag under gravity")
    field_loads = scenario_loads(field) if field is not None else None
    if eq.converged and field is not None and field_loads.node_force is not None and model.tissue is not None:
        from .analysis.decomposition import field_levels

        # the skin field per vertebral level: net force and moment about the spinal axis
        summary["load"]["levels"] = field_levels(model, field_loads.node_force)
    if not eq.converged:
        summary = result_summary.failed_summary(summary, model)
        if worn is not None:
            worn.into_failed_summary(summary)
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
        if field is not None and field_loads.node_force is not None:
            nf = field_loads.node_force
            ids = np.flatnonzero(np.linalg.norm(nf, axis=1) > 0)
            write_npz(out / "skin_forces.npz", points=model.tissue.mesh.nodes[ids], forces=nf[ids], node_ids=ids)
        if worn is not None and eq.converged:
            worn.write(out, model, eq)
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
    path: the warm re-solve solves the previous solve's last phase (the final tightening to
    the force target) again with the change, from the friction anchors that phase started
    with. A change of the target force alone then gives the cold solve's answer to the
    solver tolerance; a change that also moves the put-on before it differs from a new
    put-on by friction's path effect through those anchors (micrometres, measured in
    ``benchmarks/``). Re-solves from one run do not depend on one another or on their order."""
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
        from .model import scenario_loads_for

        if model.load_context is None:
            raise ValueError("resolve: the previous model keeps no load context to rebuild its loads with")
        ld = case.data["load"]
        scen = registry.create("load", ld["scenario"], ld["options"], f"{case.path} [load]", prefix="load.options.")
        loads, contact = scenario_loads_for(m, scen, case.data["params"])
        m = replace(m, loads=loads, contact=contact, load_scenario=scen)
    m = replace(m, case=case)
    engine = engine_of(m, backend or eq.engine.get("backend"))
    settings = replace(SolveSettings.from_case(case), q0=eq.q, load_steps=1)
    C, C0 = m.contact, model.contact
    start = "warm"
    if C is not None:
        same = C0 is not None and np.array_equal(C.pair_node, C0.pair_node) and np.array_equal(C.pair_half,
                                                                                               C0.pair_half)
        from .solvers.fitting import force_target

        target = force_target(m)
        if not same or not C.coulomb or (target is not None and not getattr(engine, "force_target", False)):
            start = "cold (the contact pairs changed)" if not same else "cold (no warm force target here)"
            eq2 = solve(m, backend or eq.engine.get("backend"))
        else:
            m, eq2 = warm_contact_solve(m, model, eq, engine)
    else:
        eq2 = engine.solve(m, settings)
    ana = analyse(m, eq2)
    summary = result_summary.summarise(m, eq2, ana, {"resolve": time.perf_counter() - t_all})
    if C is not None and eq2.converged:
        summary["load"]["contact"] = contact_record(m, eq2)
    summary["resolve"] = {"changes": changes if isinstance(changes, dict) else list(changes), "start": start,
                          "newton_iterations": eq2.newton_iterations}
    return Run(model=m, equilibrium=eq2, summary=summary, out_dir=None)


def warm_contact_solve(m: Model, model0: Model, eq0: Equilibrium, engine=None) -> tuple[Model, Equilibrium]:
    """The contact brace of ``m`` solved from the converged contact equilibrium ``eq0`` of
    ``model0`` (the same contact pairs): the brace already on, with the friction anchors of
    ``eq0``'s last phase (:func:`exutorso.solvers.fitting.solved_history`) and its strap
    tension, one load step; with a force target the strap tension is solved with it
    (the bordered system from the first iteration). Returns ``(model, equilibrium)``: the
    model is ``m``, with a contact of its own when ``m`` shares ``model0``'s (a model with
    other ratios shares its loads); ``engine["put_on"]`` records the solve as
    :func:`exutorso.solvers.fitting.put_on` does."""
    engine = engine or engine_of(m, eq0.engine.get("backend"))
    if m.contact is model0.contact:  # (a model with other ratios shares its loads)
        m = replace(m, contact=replace(m.contact, links=replace(m.contact.links)))
    C, C0 = m.contact, model0.contact
    settings = replace(SolveSettings.from_case(m.case), q0=eq0.q, load_steps=1)
    from .solvers import fitting

    target = fitting.force_target(m)
    solved_T = float(eq0.engine.get("strap_tension_N", C0.strap_tension))  # (C0 may have been re-tensioned since)
    # the last phase re-solved with the change: its anchors as that phase started (before the
    # return mapping), so a re-solve does not depend on the re-solves before it, and a change of
    # the target force alone gives the cold solve's answer
    C.set_history(fitting.solved_history(eq0))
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
