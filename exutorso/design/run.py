"""``exutorso design CASE --out DIR`` as a whole (:func:`run_design`): the start design run
as ``exutorso run`` runs it, the optimisation, and the optimised design run from its case
file (see :mod:`exutorso.design`)."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..case import Case, load_case
from ..pipeline import Run, brace_file_bytes, designed_brace, run_into
from ..report import progress, write_report
from ..results import write_bytes, write_json, write_text
from ..rundir import RunDirectory
from .optimise import history_csv, main_pad, optimise, optimised_case_text
from .problem import Point, Problem, fd_check, prepared_case
from .table import spec_of


@dataclass
class DesignRun:
    """A finished brace design: the optimisation (:class:`exutorso.design.DesignResult`),
    the runs of the start and the optimised design, and the summary written to design.json."""

    result: Any
    start_run: Run
    optimised_run: Run
    summary: dict[str, Any]
    out_dir: Path | None


#: what design.json says of the brace files (``brace_mesh``)
BRACE_MESH_NOTE = ("the inner surface of the brace shell as designed (its two halves, the pads pushed in), in the "
                   "subject's frame at rest before the brace is put on (X to the subject's left, Y cranial, Z "
                   "anterior), in millimetres; an open surface without thickness. The PLY file declares its units "
                   "('comment units mm'), the STL file cannot: load.options.mesh reads it in millimetres "
                   "(mesh_units = 'auto')")


def write_brace_meshes(out: Path, scenario: str, runs: dict[str, Run]) -> dict[str, Any]:
    """``out/brace.<run>.stl`` and ``.ply`` for each run of a contact brace: the shell as
    designed (:func:`exutorso.pipeline.designed_brace`, the surface of the run folder's
    ``brace_rest.ply``) in millimetres; returns the ``brace_mesh`` record of design.json. A
    pad brace has no shell: no files, and the record says so."""
    if scenario != "contact_brace":
        return {"files": {}, "note": f"a {scenario} brace is pressure pads on the skin, not a shell: no brace mesh"}
    files = {}
    for name, run in runs.items():
        mesh = designed_brace(run.model)
        files[name] = []
        for fmt in ("stl", "ply"):
            write_bytes(out / f"brace.{name}.{fmt}", brace_file_bytes(mesh, fmt, "mm"))
            files[name].append(f"brace.{name}.{fmt}")
    return {"files": files, "units": "mm", "note": BRACE_MESH_NOTE}


def run_design(case: Case, out_dir: str | Path | None = None, overwrite: bool = False, check_fd: bool = False,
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
       objective, constraints, gradient norm, status), for a contact brace the shells as
       designed, ``OUT/brace.start.stl`` / ``.ply`` and ``OUT/brace.optimised.stl`` / ``.ply``
       (millimetres, :func:`write_brace_meshes`), and ``OUT/report.html``, the design report
       (:mod:`exutorso.report.design`: the design's figures, the 3D view, the two runs side
       by side).

    ``out_dir`` is written as a whole (:class:`exutorso.rundir.RunDirectory`)."""
    if out_dir is None:
        raise ValueError("design: give out_dir (the design folder to write)")
    spec = spec_of(case)  # a bad [design] table is refused before any work
    t_all = time.perf_counter()
    with RunDirectory(out_dir, overwrite) as stage:
        stage = Path(stage)
        data0 = dict(prepared_case(case).data)
        data0["design"] = spec
        case0 = Case(data=data0, path=case.path)
        with progress.stage("the start design (as exutorso run runs it)"):
            r0 = run_into(case0, stage / "start")
        if not r0.equilibrium.converged:
            from ..solvers.diagnosis import NoEquilibrium

            raise NoEquilibrium(f"design: the start design of {case.path} has no equilibrium "
                                f"({r0.summary['solver'].get('diagnosis', '')})")
        problem = Problem(case0, r0.model, r0.equilibrium)
        n_start = len(r0.equilibrium.engine.get("put_on", {}).get("solves", [])) or 1
        t0 = time.perf_counter()
        vals, grads = problem.gradients(problem.x0, r0.model, r0.equilibrium)
        start = Point(x=problem.x0, model=r0.model, eq=r0.equilibrium, values=vals, grads=grads,
                         seconds=time.perf_counter() - t0)
        fd = None
        if check_fd:
            with progress.stage("finite-difference check of the design gradients"):
                fd = fd_check(problem, start)
        n_fd = problem.n_solves
        with progress.stage("optimising the brace"):
            res = optimise(problem, start, max_iterations, log=log)
        # the best design that exutorso run puts on from rest: a design the optimiser reached by
        # re-fitting the brace already on may have no put-on path from rest; then the next
        # best feasible one (design.rerun_attempts in all), and at last the start design
        obj = spec["objective"]
        candidates = [res.best] + [p for p in res.ranked_feasible if p is not res.best][: spec["rerun_attempts"] - 1]
        if all(p is not start for p in candidates):
            candidates.append(start)
        attempts = []
        for k, best in enumerate(candidates):
            note = (f"Brace optimised by exutorso design from {case.path}: objective {obj} "
                    f"{start.values[obj]:.6g} -> {best.values[obj]:.6g} (in the optimiser's solve)"
                    + (f"; the optimiser's {k} better design(s) could not be put on from rest" if k else "")
                    + "; re-run with: exutorso run case.optimised.toml --out DIR")
            write_text(stage / "case.optimised.toml",
                       optimised_case_text(problem, best.x, note, best.values["total_force"]))
            case1 = load_case(stage / "case.optimised.toml")
            if (stage / "optimised").exists():
                shutil.rmtree(stage / "optimised")
            with progress.stage("the optimised design (run from its case file)"):
                r1 = run_into(case1, stage / "optimised")
            ok = bool(r1.equilibrium.converged)
            attempts.append({"objective_in_optimiser": float(best.values[obj]), "converged": ok,
                             "is_start": best is start,
                             "diagnosis": "" if ok else str(r1.summary.get("solver", {}).get("diagnosis", ""))[:2000]})
            if ok:
                break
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
                      "attempts": attempts,
                      "objective_difference": (rerun.get("objective_value", float("nan"))
                                               - best.values[obj]) if rerun else None,
                      "note": ("the optimised case run from rest as exutorso run runs it; a contact brace with "
                               "friction is put on along another friction path than the optimiser's re-fits")},
            "main_pad": {"start": main_pad(problem, start.x), "optimised": main_pad(problem, best.x)},
            "optimiser": {"method": spec["method"], "message": res.message, "success": res.success,
                          "iterations": res.iterations, "evaluations": len(res.history),
                          "rejected": sum(1 for h in res.history if h["status"] != "converged"),
                          "starts": res.starts, "max_solves": spec["max_solves"]},
            "solves": {"start": n_start, "fd_check": n_fd, "optimiser": problem.n_solves - n_fd,
                       "optimiser_failed": problem.n_failed, "rerun": len(attempts)},
            "timings_s": {"optimise": res.seconds, "total": time.perf_counter() - t_all},
        }
        if fd is not None:
            summary["fd_check"] = fd
        summary["brace_mesh"] = write_brace_meshes(stage, problem.scenario, {"start": r0, "optimised": r1})
        write_json(stage / "design.json", summary)
        write_json(stage / "history.json", res.history)
        write_text(stage / "history.csv", history_csv(res.history))
        if case.data["output"]["report"] and r0.out_dir is not None:
            with progress.stage("the design report"):
                write_report(stage, out=stage / "report.html")
    return DesignRun(result=res, start_run=r0, optimised_run=r1, summary=summary, out_dir=Path(out_dir))
