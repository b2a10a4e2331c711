"""Command line: ``exutorso run CASE --out DIR [--set key=value ...] [--vtk]``,
``exutorso design CASE --out DIR`` (optimise the brace by adjoint gradients),
``exutorso report DIR [DIR ...]`` (rebuild a run's report, or compare runs, without
re-solving), ``exutorso study STUDY --out DIR`` (many runs on Dask), ``exutorso plugins
[NAME ...] [--options] [--json] [--markdown]`` (the plugins, and their options), ``exutorso
case CASE`` (print the resolved case), ``exutorso rest-shape CASE --out DIR [--tol-mm T]``
(the gravity-free rest shape and a case that solves from it). ``--quiet`` / ``--verbose`` on ``run`` and ``report``: progress bars (on a terminal
only) and the summary off, or the log and the timings on. Every command takes
``--plugin-path DIR`` (repeatable): folders of plugin files to load first.

Exit codes: 0 success; 1 an internal error (a bug: ``--verbose`` shows the traceback);
2 invalid input (case file, override, option, mesh or data file, or tissue options the
mesher cannot mesh); 3 the finite-difference
check of the sensitivities failed; 4 the static solve did not reach equilibrium
(``result.json`` says why, ``failed_state.npz`` holds the last state; for ``rest-shape``:
the fixed point did not reach its tolerance, nothing written); 5 the output folder
cannot be used (it holds an older run and ``--overwrite`` was not given, or another run
is writing it); 130 / 143 interrupted by SIGINT (Ctrl-C) / SIGTERM (nothing written); 141
the reader of the output closed the pipe (no message).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import traceback
from pathlib import Path

from . import registry
from .case import CaseError, dumps_toml, load_case
from .contracts import KINDS, option_defaults, option_schema
from .validation import closest
from .solvers.diagnosis import NoEquilibrium
from .rundir import Interrupted, OutputError, install_signal_handlers, interrupted, restore_signal_handlers

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_FD_CHECK, EXIT_NO_EQUILIBRIUM, EXIT_OUTPUT = 0, 1, 2, 3, 4, 5
#: the output's reader closed the pipe (128 + SIGPIPE, as a shell reports a command killed by it)
EXIT_BROKEN_PIPE = 141
EXIT_SIGNAL = {"SIGINT": 130, "SIGTERM": 143}


def _feedback(args) -> None:
    from .report import progress

    level = progress.QUIET if args.quiet else progress.VERBOSE if args.verbose else progress.NORMAL
    progress.set_level(level)
    if args.verbose:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _run(args) -> int:
    from .pipeline import run

    _feedback(args)
    extra = ["output.vtk=true"] if args.vtk else []
    if args.check_fd:
        extra += ["sensitivity.enabled=true", "sensitivity.check_fd=true"]
    if args.validate:
        extra += ["sensitivity.enabled=true", "sensitivity.validate=true"]
    case = load_case(args.case, overrides=args.set + extra)
    r = run(case, out_dir=args.out, overwrite=args.overwrite)
    s = r.summary
    if args.quiet:
        return _exit_code(s)
    print(f"case      {args.case}  ->  {args.out}")
    print(f"model     {s['model']['n_bodies']} bodies, {s['model']['n_joints']} joints, "
          f"{s['model']['n_dof']} dof" + (f", {s['model']['n_tets']} tets" if "n_tets" in s["model"] else ""))
    for path, rec in s["model"].get("surface_repairs", {}).items():
        print(f"repaired  {path}: " + ", ".join(f"{k.replace('_', ' ')} {len(v) if isinstance(v, list) else v}"
                                                for k, v in rec.items() if not k.endswith("_s")))
    v = s["solver"]
    if "total_N" in s["load"]:  # (a contact put-on that failed has no total)
        print(f"load      {s['load']['total_N']:.1f} N ({case.data['load']['scenario']})")
    if v["status"] != "converged":
        print(f"solver    {v['backend']}: FAILED after {v['newton_iterations']} Newton iterations, "
              f"{s['timings_s']['total']:.1f} s")
        print(f"error: {v['diagnosis']}\n  the last state is in {args.out}/failed_state.npz (not a result); "
              "result.json holds no loaded quantities", file=sys.stderr)
        return EXIT_NO_EQUILIBRIUM
    if "contact" in s["load"]:
        b = s["load"]["contact"]
        print(f"brace     total normal {b['total_normal_N']:.1f} N, tangential {b['total_tangential_N']:.1f} N, "
              f"strap tension {b['strap_tension_N']:.1f} N, peak pressure {b['peak_pressure_kPa']:.1f} kPa "
              f"(patch {b['patch_area_cm2']:g} cm2: {b['patch_pressure_kPa']:.1f} kPa), "
              f"{b['n_active_nodes']} skin nodes in contact ({100 * b['slip_fraction']:.0f} % slipping), "
              f"{len(b['put_on'].get('solves', []))} put-on solves")
    c = s["cobb_deg"]
    print(f"cobb      rest {c['rest']:.2f} deg ({'-'.join(c['rest_end_vertebrae'])}), "
          f"loaded {c['loaded']:.2f} deg ({'-'.join(c['loaded_end_vertebrae'])})")
    print(f"spine     max vertebra displacement {s['spine']['max_vertebra_displacement_mm']:.2f} mm "
          f"({s['spine']['max_vertebra_displacement_at']})")
    print(f"solver    {v['backend']}: converged={v['converged']} newton={v['newton_iterations']} "
          f"residual={v['residual_norm']:.2e}")
    if v.get("adaptive_recoveries"):
        print(f"          adaptive load stepping: {v['adaptive_recoveries']} reduced load step(s) recovered")
    if "sensitivity" in s:
        sen = s["sensitivity"]
        print(f"sens.     ranking {', '.join(sen['ranking'][:6])} ...; uniform tolerance "
              f"{sen['tolerance_pct']['uniform_max']:.1f} % (5 mm max), {sen['tolerance_pct']['uniform_rmse']:.1f} % (RMSE); "
              f"step {sen['timings_s']['sensitivity_step']:.2f} s")
        if isinstance(sen["fd_check"], dict):
            print(f"fd check  {'passed' if sen['fd_check']['passed'] else 'FAILED'} "
                  f"({len(sen['fd_check']['params'])} parameters, {sen['fd_check']['time_s']:.1f} s)")
        if "validation_max_rel_error" in sen:
            print("validate  " + ", ".join(f"{100 * float(k):g} %: {100 * v:.2f} %"
                                           for k, v in sen["validation_max_rel_error"].items()))
    print(f"time      {s['timings_s']['total']:.2f} s")
    if args.verbose:
        for k, t in s["timings_s"].items():
            print(f"  {k:38s} {t:10.3f}")
    if case.data["output"]["report"]:
        print(f"report    {args.out}/report.html")
    if case.data["output"]["vtk"]:
        print(f"paraview  {args.out}/vtk/run.pvd")
    return _exit_code(s)


def _exit_code(s: dict) -> int:
    v = s["solver"]
    if "sensitivity" in s and isinstance(s["sensitivity"]["fd_check"], dict) and not s["sensitivity"]["fd_check"]["passed"]:
        bad = {k: v for k, v in s["sensitivity"]["fd_check"]["params"].items() if not v["passed"]}
        print("error: the finite-difference check of the sensitivities failed for " + ", ".join(
            f"{k} (error {1e3 * v['max_abs_error']:.3g} mm per unit ratio > bound {1e3 * v['bound']:.3g})"
            for k, v in bad.items()) + "; the implicit S disagrees with finite differences of the full solve "
            "beyond the measured solver and truncation errors: an inconsistent tangent or parameter derivative "
            "of a plugin, or a solve near a limit point; see sensitivity.fd_check in result.json", file=sys.stderr)
        return EXIT_FD_CHECK
    return EXIT_OK


def _report_cmd(args) -> int:
    from .report import write_report, write_vtk

    _feedback(args)
    path = write_report(args.dirs, out=args.out)
    if not args.quiet:
        print(f"report    {path}")
    if args.vtk:
        for d in args.dirs:
            pvd = write_vtk(d)
            if not args.quiet:
                print(f"paraview  {pvd}")
    return 0


def _study(args) -> int:
    from .study import load_study, run_study
    from .study.analysis import summary_lines

    st = load_study(args.study, overrides=args.set)
    res = run_study(st, args.out, scheduler=args.scheduler, n_workers=args.workers, retry_failed=args.retry_failed)
    s = res.summary
    c = s["counts"]
    print(f"study     {args.study}  ->  {args.out}")
    print(f"plan      {st.plan['kind']}: {c['runs']} runs ({c['run']} run now, {c['reused']} reused), "
          f"{c['ok']} ok, {c['failed']} failed")
    print(f"cluster   {s['cluster']['kind']} {s['cluster']['scheduler']}, {s['cluster']['n_workers']} workers")
    for line in summary_lines(res.analysis):
        print(line)
    for f in s["failed"][:5]:
        print(f"failed    {f['id']}: {f['error']}")
    print(f"time      {s['timings_s']['total']:.2f} s")
    return 0 if c["failed"] == 0 else 4


def _design(args) -> int:
    from .design.run import run_design

    _feedback(args)
    extra = [f"design.max_iterations={args.max_iterations}"] if args.max_iterations else []
    case = load_case(args.case, overrides=args.set + extra)

    def log(row):
        if args.verbose:
            print(f"  eval {row['evaluation']:3d} it {row['iteration']:3d} {row['status']:24s} "
                  f"objective {row['objective']:.6g} |grad| {row['gradient_norm']:.3g}")

    d = run_design(case, out_dir=args.out, overwrite=args.overwrite, check_fd=args.check_fd, log=log)
    s = d.summary
    if not args.quiet:
        obj = s["objective"]
        print(f"case      {args.case}  ->  {args.out}")
        print(f"design    {s['scenario']}: objective {obj}, {len(s['variables'])} variables, "
              f"{s['optimiser']['method']}: {s['optimiser']['message']}")
        a, b = s["start"]["values"], s["optimised"]["values"]
        for k, unit in (("cobb", "deg"), ("apical_rotation", "deg"), ("kyphosis", "deg"), ("lordosis", "deg"),
                        ("total_force", "N"), ("peak_pressure", "kPa"), ("pressure_ks", "kPa"),
                        ("patch_pressure", "kPa"), ("patch_pressure_ks", "kPa")):
            print(f"  {k:16s} {a[k]:9.3f} -> {b[k]:9.3f} {unit}")
        for v in s["variables"]:
            print(f"  {v['name']:16s} {v['start']:9.4g} -> {v['optimised']:9.4g}   bounds {v['bounds']}")
        rr = s["rerun"]
        if rr["objective_value"] is not None:
            print(f"re-run    exutorso run {args.out}/case.optimised.toml: {obj} {rr['objective_value']:.6g} "
                  f"(optimiser {b[obj]:.6g})")
        n = s["solves"]
        print(f"solves    start {n['start']}, fd check {n['fd_check']}, optimiser {n['optimiser']} "
              f"({n['optimiser_failed']} failed, rejected), re-run {n['rerun']}")
        if "fd_check" in s:
            worst = max(r["rel_error"] for m in s["fd_check"]["measures"].values() for r in m.values())
            print(f"fd check  {'passed' if s['fd_check']['passed'] else 'FAILED'} (largest error "
                  f"{100 * worst:.3g} % of the measure's gradient)")
        print(f"time      {s['timings_s']['total']:.1f} s")
    if not s["optimised"].get("feasible", True):
        bad = ", ".join(f"{k} ({v:+.3g})" for k, v in s["optimised"]["constraints"].items() if v < -1e-6)
        print(f"warning: no design the optimiser evaluated met every constraint, so the start design is "
              f"written as the optimised one; violated (margin, 1 = the whole allowance): {bad}. Relax the "
              f"limit (e.g. --set design.pressure_limit_kPa=...) or change the start brace", file=sys.stderr)
    if "fd_check" in s and not s["fd_check"]["passed"]:
        print("error: the adjoint design gradients disagree with finite differences of the full solve; see "
              "fd_check in design.json", file=sys.stderr)
        return EXIT_FD_CHECK
    return 0


def _plugin_rows() -> list[dict]:
    rows = []
    for kind in KINDS:
        for name in registry.available(kind):
            cls = registry.get(kind, name)
            params = getattr(cls, "parameters", None) or {}
            schema = option_schema(cls)
            rows.append({"kind": kind, "name": name, "version": cls.version, "origin": registry.origin(kind, name),
                         "description": registry.description(cls), "options": option_defaults(cls),
                         "option_specs": {k: o.spec() for k, o in schema.items()},
                         "parameters": list(params), "parameter_specs": params})
    return rows


def _parameter_cell(r: dict) -> str:
    """``total_N [N]`` per sensitivity parameter, ``swept: cobb_deg [deg], ...`` for
    parameters without a derivative, else the options."""
    specs = r["parameter_specs"]
    diff = [f"{n} [{s['unit']}]" for n, s in specs.items() if s.get("differentiable", True)]
    swept = [f"{n} [{s['unit']}]" for n, s in specs.items() if not s.get("differentiable", True)]
    cell = ", ".join(diff + ([f"swept: {', '.join(swept)}"] if swept else []))
    return cell or ("options: " + ", ".join(r["options"]) if r["options"] else "-")


def _short_origin(origin: str) -> str:
    """``entry point mod:Cls (dist 1.0)`` -> ``dist 1.0``; files keep their path."""
    if origin.startswith("entry point ") and origin.endswith(")") and " (" in origin:
        return origin[origin.rindex(" (") + 2: -1]
    return origin


def _named_plugins(names: list[str]) -> list[tuple[str, str]]:
    """``(kind, name)`` of each name (``kind:name`` picks one kind); an unknown name lists the
    available ones."""
    out = []
    for given in names:
        kind, _, name = given.rpartition(":")
        kinds = [kind] if kind else list(KINDS)
        found = [(k, name) for k in kinds if name in registry.available(k)]
        if not found:
            every = sorted({n for k in kinds for n in registry.available(k)})
            raise registry.PluginError(f"exutorso plugins: no plugin named {name!r}{closest(name, every)}; "
                                       f"available: {every}")
        out += found
    return out


def _plugins(args) -> int:
    from . import plugin_docs

    if args.markdown:
        print(plugin_docs.reference(), end="")
        return 0
    if args.json:
        out: dict = {kind: {} for kind in KINDS}
        for r in _plugin_rows():
            out[r["kind"]][r["name"]] = {"version": r["version"], "options": r["options"], "origin": r["origin"],
                                         "description": r["description"], "option_specs": r["option_specs"],
                                         "parameters": r["parameters"], "parameter_specs": r["parameter_specs"]}
        print(json.dumps(out, indent=2, default=str))
        return 0
    if args.names or args.options:
        pairs = (_named_plugins(args.names) if args.names
                 else [(k, n) for k in plugin_docs.ORDER for n in registry.available(k)])
        print("\n".join(plugin_docs.option_table(k, n) for k, n in pairs), end="")
        return 0
    rows = _plugin_rows()
    cols = ("kind", "name", "version", "origin", "description", "parameters")
    cells = [[r["kind"], r["name"], r["version"], _short_origin(r["origin"]), r["description"], _parameter_cell(r)]
             for r in rows]
    width = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    width = [min(w, cap) for w, cap in zip(width, (10, 24, 8, 40, 56, 40))]

    def cut(v, w, i):  # origins keep their end (the file name), other columns their start
        if len(v) <= w:
            return v
        return "..." + v[len(v) - w + 3:] if cols[i] == "origin" else v[: w - 3] + "..."

    def fmt(row):
        return "  ".join(cut(v, w, i).ljust(w) for i, (v, w) in enumerate(zip(row, width))).rstrip()

    print(fmt(cols))
    print(fmt(["-" * w for w in width]))
    for row in cells:
        print(fmt(row))
    print("\nthe options of a plugin (default, unit, valid values): exutorso plugins NAME; of all: --options")
    return 0


def _rest_shape(args) -> int:
    from .rest_shape import rest_shape

    _feedback(args)
    case = load_case(args.case, overrides=args.set)
    if not args.tol_mm > 0:
        raise ValueError(f"--tol-mm {args.tol_mm!r}: the tolerance must be a length in mm > 0 (default 0.01)")
    if args.max_iterations < 1:
        raise ValueError(f"--max-iterations {args.max_iterations!r} must be >= 1")

    def log(rec):
        if not args.quiet:
            print(f"iteration {rec['iteration']:2d}  max node error {rec['max_node_error_mm']:.4g} mm, bone corners "
                  f"{rec['max_bone_corner_error_mm']:.4g} mm  ({rec['newton_iterations']} Newton iterations, "
                  f"{rec['time_s']:.1f} s)")

    rs = rest_shape(case, args.out, tol_mm=args.tol_mm, max_iterations=args.max_iterations,
                    overwrite=args.overwrite, log=log)
    if not args.quiet:
        g = rs.standing.gravity.info
        print(f"gravity   {g['carried_mass_kg']:.2f} kg carried ({100 * g['carried_fraction']:.1f} % of "
              f"{g['body_mass_kg']:g} kg), weight {g['weight_N']:.1f} N")
        print(f"rest shape converged to {args.tol_mm:g} mm in {len(rs.iterations)} iterations, {rs.time_s:.1f} s -> {args.out}/rest_shape.toml")
    return 0


def _case(args) -> int:
    case = load_case(args.case, overrides=args.set)
    print(dumps_toml(case.data), end="")
    return 0


def _observe(args) -> int:
    from .api import observe

    rec = observe(args.run_dir, args.out, noise_mm=args.noise_mm, seed=args.seed, vertebrae=args.vertebrae,
                  sigma_mm=args.sigma_mm, angles=args.angles, noise_deg=args.noise_deg, sigma_deg=args.sigma_deg)
    print(f"observe   {args.run_dir}  ->  {rec['path']} ({len(rec['vertebrae'])} vertebrae, noise "
          f"{rec['noise_mm']:g} mm, sigma {rec['sigma_mm']:g} mm{', angles' if rec['angles'] else ''}); "
          f"case {rec['case']}")
    return 0


def _personalise(args) -> int:
    from .api import personalise
    from .report import progress

    _feedback(args)
    params = [p.strip() for p in args.params.split(",") if p.strip()] if args.params else None
    fit = personalise(args.case, args.observed, args.out, params=params, overrides=args.set,
                      covariance=args.covariance, max_iterations=args.max_iterations, overwrite=args.overwrite)
    if progress.level() != progress.QUIET:
        R = fit.record
        for p, v in R["parameters"].items():
            print(f"{p:14s} {v['value']:8.4g}  95 % [{v['ci95'][0]:.4g}, {v['ci95'][1]:.4g}]  "
                  f"{'identifiable' if v['identifiable'] else 'NOT identifiable'}")
        print(f"fit       chi2/dof {R['chi2_per_dof']:.3g}, {R['iterations']} iterations, {R['solves']} solves, "
              f"{R['timings_s']['total']:.1f} s; {R['message']}")
        print(f"out       {args.out}/fit.json, personalised.toml, report.html")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="exutorso", description=__doc__)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--plugin-path", action="append", default=[], metavar="DIR",
                        help="a folder of plugin files (*.py) to load (repeatable)")
    sub = p.add_subparsers(dest="cmd", required=True)
    fb = argparse.ArgumentParser(add_help=False)
    g = fb.add_mutually_exclusive_group()
    g.add_argument("--quiet", "-q", action="store_true", help="no progress bars and no summary (errors only)")
    g.add_argument("--verbose", "-v", action="store_true", default=argparse.SUPPRESS,
                   help="also the log and the timings of every phase (before or after the command)")
    r = sub.add_parser("run", parents=[common, fb], help="build, solve and analyse a case; write results to --out")
    r.add_argument("case")
    r.add_argument("--out", required=True, help="result directory")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a case value, e.g. params.kv_gamma=1.1 (repeatable)")
    r.add_argument("--check-fd", action="store_true",
                   help="check the implicit sensitivities against central FD of the full solve")
    r.add_argument("--validate", action="store_true",
                   help="the paper's Fig. 4 validation: re-solve at 1 %% and 10 %% changes of each parameter")
    r.add_argument("--vtk", action="store_true", help="also write ParaView files (DIR/vtk/run.pvd); "
                   "same as --set output.vtk=true")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing result folder as a whole (default: refuse)")
    r.set_defaults(func=_run)
    rp = sub.add_parser("report", parents=[common, fb], help="rebuild the report of a run folder, or compare "
                        "several, or rebuild a design folder's report, from their files (no solve)")
    rp.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="run folders (written by exutorso run), or "
                    "one design folder (written by exutorso design: it holds design.json)")
    rp.add_argument("--out", type=Path, default=None, help="the HTML file to write, or an existing folder to "
                    "write it into (default: DIR/report.html for one folder, report_<a>_vs_<b>.html here for several)")
    rp.add_argument("--vtk", action="store_true", help="also write each folder's ParaView files (DIR/vtk/)")
    rp.set_defaults(func=_report_cmd)
    rs = sub.add_parser("rest-shape", parents=[common, fb], help="find the gravity-free rest shape that gravity "
                        "deforms into the case's standing geometry; write it and a case that solves from it")
    rs.add_argument("case")
    rs.add_argument("--out", required=True, help="rest-shape directory (rest_shape.npz, rest_shape.toml, "
                    "iterations.json)")
    rs.add_argument("--tol-mm", type=float, default=0.01,
                    help="stop when no tissue node or bone corner is farther than this from standing [mm] "
                         "(default 0.01)")
    rs.add_argument("--max-iterations", type=int, default=30, help="fixed-point iterations at most (default 30)")
    rs.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a case value, e.g. gravity.body_mass_kg=45 (repeatable)")
    rs.add_argument("--overwrite", action="store_true", help="replace an existing folder as a whole")
    rs.set_defaults(func=_rest_shape)
    c = sub.add_parser("case", parents=[common], help="print the resolved case (every default filled in)")
    c.add_argument("case")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.set_defaults(func=_case)
    st = sub.add_parser("study", parents=[common], help="run (or resume) a study of many runs on Dask; write results to --out")
    st.add_argument("study")
    st.add_argument("--out", required=True, help="study directory (re-running it resumes)")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a study value, e.g. plan.n=128 or set=['tissue.n_tets=4000'] (repeatable)")
    st.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="address of an existing Dask scheduler (default: study.scheduler, else a LocalCluster)")
    st.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    st.add_argument("--retry-failed", action="store_true", help="re-run the runs recorded as failed")
    st.set_defaults(func=_study)
    dz = sub.add_parser("design", parents=[common, fb], help="optimise the brace (pads, straps) of a case by "
                        "adjoint gradients under force and pressure limits; write results to --out")
    dz.add_argument("case")
    dz.add_argument("--out", required=True, help="design directory")
    dz.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a case value, e.g. design.objective=score (repeatable)")
    dz.add_argument("--check-fd", action="store_true",
                    help="check the adjoint gradients at the start design against central FD of the full solve")
    dz.add_argument("--max-iterations", type=int, default=None, help="optimiser iterations (design.max_iterations)")
    dz.add_argument("--overwrite", action="store_true", help="replace an existing design folder as a whole")
    dz.set_defaults(func=_design)
    ob = sub.add_parser("observe", parents=[common], help="write a finished run's vertebrae as an observation file "
                        "(synthetic truth, teaching)")
    ob.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder (written by exutorso run)")
    ob.add_argument("--out", required=True, type=Path, metavar="OBS.csv", help="the observation file to write (its "
                    "case is written beside it, OBS.case.toml)")
    ob.add_argument("--noise-mm", type=float, default=0.0, help="Gaussian noise added to each centre coordinate [mm]")
    ob.add_argument("--seed", type=int, default=None, help="seed of the noise")
    ob.add_argument("--vertebrae", default=None, metavar="T1..L5",
                    help="the vertebrae observed: names or ranges, comma-separated (default: all 17)")
    ob.add_argument("--sigma-mm", type=float, default=None,
                    help="the sigma written (default: --noise-mm, or 0.5 without noise)")
    ob.add_argument("--angles", action="store_true", help="also the three orientation angles")
    ob.add_argument("--noise-deg", type=float, default=0.0, help="noise of the angles [deg]")
    ob.add_argument("--sigma-deg", type=float, default=None, help="their sigma (default: --noise-deg, or 1)")
    ob.set_defaults(func=_observe)
    ps = sub.add_parser("personalise", parents=[common, fb], help="fit parameter ratios of a case to observation "
                        "files; write fit.json, personalised.toml and report.html to --out")
    ps.add_argument("case")
    ps.add_argument("--observed", action="append", required=True, type=Path, metavar="OBS.csv",
                    help="an observation file (repeatable: all are fitted at once)")
    ps.add_argument("--out", required=True, type=Path, help="the output folder")
    ps.add_argument("--params", default=None, metavar="mu,kv_beta,...",
                    help="the ratios to fit, comma-separated: grouped names or k.<selector>.<axis> keys (default: "
                         "mu,kv_gamma,kv_beta)")
    ps.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a value of CASE (the observations' cases must match it; repeatable)")
    ps.add_argument("--covariance", choices=("sigma", "chi2"), default="sigma",
                    help="the covariance's scale: the observation sigmas as the errors (default), or scaled by "
                         "chi^2/dof")
    ps.add_argument("--max-iterations", type=int, default=10, help="Gauss-Newton iterations at most")
    ps.add_argument("--overwrite", action="store_true", help="replace an existing output folder as a whole")
    ps.set_defaults(func=_personalise)
    pl = sub.add_parser("plugins", parents=[common],
                        help="list the registered plugins: kind, name, version, origin, description, parameters; "
                             "with names, their options")
    pl.add_argument("names", nargs="*", metavar="NAME",
                    help="print the options of these plugins (name, default, unit, valid values, description); "
                         "KIND:NAME picks one kind")
    pl.add_argument("--options", action="store_true", help="print the options of every plugin")
    pl.add_argument("--json", action="store_true",
                    help="machine-readable: versions, options (defaults and option_specs), origins, parameters")
    pl.add_argument("--markdown", action="store_true",
                    help="the option reference of the built-in plugins (docs/plugins-reference.md)")
    pl.set_defaults(func=_plugins)
    p.add_argument("--verbose", action="store_true", help="show the traceback of an error")
    args = p.parse_args(argv)
    verbose = getattr(args, "verbose", False)
    previous = install_signal_handlers()
    try:
        for folder in args.plugin_path:
            registry.load_path(folder, where="--plugin-path")
        return args.func(args)
    except BrokenPipeError:  # the reader of the output went away (``exutorso plugins | head``): no error
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python's flush at exit would raise again
        return EXIT_BROKEN_PIPE
    except BaseException as exc:  # noqa: BLE001 - every error ends in one message and an exit code
        if verbose:
            traceback.print_exc()
        return _report_error(exc, args)
    finally:
        restore_signal_handlers(previous)


def _stage(tb) -> str:
    """The run stage a traceback was in (the innermost step of the run pipeline, exutorso.pipeline)."""
    names = {"build": "building the model", "solve": "solving", "analyse": "analysing",
             "sensitivities": "computing sensitivities", "_write_sensitivity": "writing results",
             "write_json": "writing results", "write_npz": "writing results", "write_text": "writing results"}
    stage = "starting"
    for frame, _ in traceback.walk_tb(tb):
        stage = names.get(frame.f_code.co_name, stage)
    return stage


def _report_error(exc: BaseException, args) -> int:
    """One line (or paragraph) on stderr for an error, and its exit code."""
    sig = exc.signal_name if isinstance(exc, Interrupted) else interrupted["signal"]
    if isinstance(exc, KeyboardInterrupt) or sig:
        sig = sig or "SIGINT"
        out = getattr(args, "out", None)
        where = ""
        if out:
            from pathlib import Path

            where = f"; nothing was written to {out}" + (" (the older run there is untouched)"
                                                         if Path(out).exists() else "")
        print(f"interrupted by {sig} while {_stage(exc.__traceback__)}{where}", file=sys.stderr)
        return EXIT_SIGNAL.get(sig, 130)
    if isinstance(exc, SystemExit):
        raise exc
    if isinstance(exc, NoEquilibrium):
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NO_EQUILIBRIUM
    if isinstance(exc, OutputError):
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_OUTPUT
    from numpy.linalg import LinAlgError

    # a LinAlgError is a ValueError, but a singular or non-convergent linear algebra step
    # inside the code is not bad input: it is reported as internal, with where it happened
    if isinstance(exc, (CaseError, registry.PluginError, ValueError, FileNotFoundError)) and not isinstance(
            exc, LinAlgError):
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    from .geometry.mesher import MeshingError

    if isinstance(exc, MeshingError):  # the tissue options ask for a mesh the mesher cannot make
        case = getattr(args, "case", None)
        print(f"error: {case + ': ' if case else ''}the tissue mesh cannot be made with these [tissue] options "
              f"(n_tets, bone_sample_spacing, bone_sample_ratio, skin_spacing, mesh_seed): {exc}", file=sys.stderr)
        return EXIT_INPUT
    print(f"error: internal error {type(exc).__name__} while {_stage(exc.__traceback__)}: {exc} (run with "
          "--verbose for the traceback)", file=sys.stderr)
    return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
