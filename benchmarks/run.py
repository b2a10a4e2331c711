"""Benchmarks of the fast path on the scoliosis subject under the pad brace (cases/scoliosis_pads.toml,
the shipped case before the contact brace; see benchmarks/README.md).

    .venv/bin/python benchmarks/run.py                       # default mesh, 50k, 100k, 200k, 400k tets
    .venv/bin/python benchmarks/run.py --sizes 20000 50000 100000
    .venv/bin/python benchmarks/run.py --quick               # default mesh only, no FD baseline

Every mesh size runs in a fresh worker subprocess (so the peak memory is per size);
the parent prints one table and writes it as JSON to benchmarks/results/latest.json (``--out``);
a run in which a size failed writes ``<out>.failed.json`` instead and exits 1, so a failed run
never stands where a result was. Sizes are checked against the case before any worker starts.
Nothing here asserts a time: the targets are reported, not tested.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "scoliosis_pads.toml"
# the full model with the skin brace (already the shipped default; kept explicit)
BASE_OVERRIDES = ["tissue.enabled=true", "load.scenario=three_point_brace"]


# ------------------------------------------------------------------ worker
def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts


def _free_preconditioner(eq) -> None:
    """Release the factorisation an equilibrium holds for the sensitivity step (its memory)."""
    held = eq.engine.pop("preconditioner", None)
    if held is not None:
        held.release()


def worker(args) -> dict:
    """Measure one mesh size; returns a JSON-able dict (one line on stdout)."""
    import exudyn
    import exutorso as et
    from exutorso.solvers import linalg
    from exutorso.pipeline import engine_of, sensitivities as sensitivity
    from exutorso.mechanics.assembly import RxyzAssembly
    from exutorso.solvers.equilibrium import SolveSettings, feature_points

    overrides = BASE_OVERRIDES + list(args.set) + ([f"tissue.n_tets={args.n_tets}"] if args.n_tets else [])
    case = et.load_case(args.case, overrides=overrides)
    default_mesh = args.default_mesh
    out: dict = {"n_tets_requested": case.data["tissue"]["n_tets"], "overrides": overrides,
                 "loadavg_start": os.getloadavg()}

    t0 = time.perf_counter()
    model = et.build(case)
    out["build_s"] = time.perf_counter() - t0
    out["mesh_s"] = model.timings.get("tissue_mesh_s")
    out["build_timings_s"] = dict(model.timings)
    if args.mesh_repeats > 1 and out["mesh_s"] is not None:
        # the mesher again on the same case (the same mesh: it is deterministic), median of all
        runs = [out["mesh_s"]]
        for _ in range(args.mesh_repeats - 1):
            again = et.build(case)
            runs.append(again.timings["tissue_mesh_s"])
            del again
            gc.collect()
        out["mesh_runs_s"] = runs
        out["mesh_s"] = statistics.median(runs)
    if model.tissue is not None:
        q = model.tissue.mesh.quality
        out["mesh_quality"] = {k: q[k] for k in ("min_radius_ratio", "median_radius_ratio", "min_dihedral_deg",
                                                 "max_dihedral_deg") if k in q}
    out["n_tets"] = int(model.tissue.elements.n_tets) if model.tissue is not None else 0
    out["n_dof"] = int(model.n_dof)
    out["n_free_dof"] = int(model.n_dof - model.n_fixed)
    settings = SolveSettings.from_case(case)
    engine = engine_of(model)
    out["engine_options"] = {k: getattr(engine, k) for k in
                             ("newton", "linear_solver", "reuse_factorization", "factor_precision")
                             if hasattr(engine, k)}

    # equilibrium (median of repeats; the last one is kept)
    eqs = []
    solve_s: list[float] = []

    def one_solve():
        # only the last repeat is kept (its preconditioner is the sensitivity step's): the
        # peak memory is that of one solve, not of every repeat's system and factor
        for e in eqs:
            _free_preconditioner(e)
        eqs.clear()
        gc.collect()
        eqs.append(et.solve(model))
        solve_s.append(eqs[-1].timings["solve_s"])

    med, ts = _median_time(one_solve, args.repeats)
    eq = eqs[-1]
    if not eq.converged:
        out["error"] = f"equilibrium did not converge: {eq.engine.get('message', '')}"
    tm = eq.timings
    out.update({
        "equilibrium_s": statistics.median(solve_s), "equilibrium_runs_s": solve_s,
        "equilibrium_wall_s": med, "equilibrium_repeats": len(ts),
        "converged": bool(eq.converged), "newton_iterations": int(eq.newton_iterations),
        "residual_norm": float(eq.residual_norm),
        "linear_solver_used": eq.engine.get("linear_solver", {}).get("used", {}),
        "linear_solver_skipped": eq.engine.get("linear_solver", {}).get("skipped", {}),
        "newton_phases_s": {k: tm[k] for k in tm if k.startswith("newton_")},
        "factorizations": eq.engine.get("factorizations"),
        "krylov": eq.engine.get("krylov"),
    })
    out["time_per_iteration_s"] = out["equilibrium_s"] / max(1, eq.newton_iterations)
    if out.get("mesh_s") is not None:
        out["mesh_over_equilibrium"] = out["mesh_s"] / out["equilibrium_s"]

    if args.plain and out["n_tets"] <= args.plain_max_tets and getattr(engine, "newton", None) == "fast":
        # plain Newton on the same engine: a double factorisation and a direct solve per iteration
        from exutorso_plugins.engines.exudyn_engine import ExudynEngine

        e1 = ExudynEngine(newton="fast", linear_solver=engine.linear_solver,
                          reuse_factorization=False).solve(model, settings)
        out["plain_newton"] = {
            "equilibrium_s": e1.timings["solve_s"], "newton_iterations": e1.newton_iterations,
            "factorizations": e1.engine["factorizations"], "converged": e1.converged,
            "newton_phases_s": {k: v for k, v in e1.timings.items() if k.startswith("newton_")},
            "max_abs_dq_vs_inexact": float(np.abs(e1.q - eq.q).max()),
        }
        out["plain_over_inexact"] = e1.timings["solve_s"] / out["equilibrium_s"]

    # the free tangent at the equilibrium: the engine's assembly (FreeTangent) and the
    # generic one (hessian restricted by fancy indexing), then factorisations of the
    # engine's
    asm = RxyzAssembly(model)
    free = np.setdiff1d(np.arange(asm.ndof), asm.fixed_dofs())
    system = eq.engine.get("system")
    if hasattr(system, "free_tangent"):
        ft = system.free_tangent
        out["tangent_assembly_s"], runs = _median_time(lambda: ft(eq.q, 1.0), 3)
        out["tangent_assembly_runs_s"] = runs
    t0 = time.perf_counter()
    K = asm.hessian(eq.q)[free][:, free].tocsr()
    out["tangent_assembly_generic_s"] = time.perf_counter() - t0
    if hasattr(system, "free_tangent"):
        K = ft(eq.q, 1.0)  # the matrix (and pattern) the Newton loop factorises
    used = list(out["linear_solver_used"]) or ["auto"]
    main = used[0] if used[0] in linalg.SOLVERS else "auto"
    fact, fts = _median_time(lambda: linalg.factorize(K, main).release(), args.fact_repeats)
    out["factorization"] = {"solver": main, "median_s": fact, "runs_s": fts}
    out["iteration_over_factorization"] = out["time_per_iteration_s"] / fact

    def single():
        S = linalg.Solver(main, "single")
        F = S.factorize(K)
        out["factorization_single_precision"] = F.info["precision"]
        S.close()

    fs, fss = _median_time(single, args.fact_repeats)
    out["factorization_single"] = {"solver": main, "median_s": fs, "runs_s": fss}

    # candidate solvers on the same matrix
    if not args.no_solver_table and out["n_tets"] <= args.solver_table_max_tets:
        rng = np.random.default_rng(0)
        B = rng.standard_normal((K.shape[0], 20))
        table = {}
        for name, why in linalg.available().items():
            if why is not None:
                table[name] = {"unavailable": why}
                continue
            if name == "dense" and K.shape[0] > 4000:
                table[name] = {"skipped": "n > 4000"}
                continue
            reps = args.fact_repeats if name == "pardiso" else 1
            Fs = []
            tf, runs = _median_time(lambda: Fs.append(linalg.factorize(K, name)), reps)
            F = Fs[-1]
            t0 = time.perf_counter()
            X = F.solve(B)
            t20 = time.perf_counter() - t0
            res = float(np.linalg.norm(K @ X - B) / np.linalg.norm(B))
            table[name] = {"ran": F.solver, "factorize_s": tf, "runs_s": runs, "solve_20rhs_s": t20,
                           "rel_residual": res}
            for f in Fs:
                f.release()
        out["solvers"] = table
    K = None  # freed before the sensitivity step

    # sensitivity step: 20 grouped parameters (the case's [sensitivity] table, mode grouped)
    sens = sensitivity(model, eq, params=None, mode="grouped", check_fd=False, validate=False)
    out["n_params"] = len(sens["S"].params)
    out["sensitivity_s"] = sens["timings_s"]["sensitivity_step"]
    out["sensitivity_phases_s"] = {k: v for k, v in sens["timings_s"].items() if k != "sensitivity_step"}
    out["sensitivity_linear_solve"] = sens["linear_solve"]
    out["sensitivity_over_equilibrium"] = out["sensitivity_s"] / out["equilibrium_s"]
    # the variants of the solve step on the same linearisation: a fresh double factorisation
    # (the former default), block PCG at two tolerances with the held factor as the default
    # step left it (refreshed on the equilibrium tangent if the default step did that:
    # out["sensitivity_linear_solve"]["refactorized"])
    from exutorso.analysis import sensitivity as sen_mod

    lin, par, held = sens["S"].lin, sens["parameterisation"], eq.engine.get("preconditioner")
    t_lin = sens["timings_s"]["linearize"]
    variants = {}
    S_direct = None
    for name, method, tol in (("direct", "direct", None), ("pcg_1e-10", "pcg", 1e-10), ("pcg_1e-8", "pcg", 1e-8)):
        if method == "pcg" and held is None:
            variants[name] = {"unavailable": "no factorisation held by the equilibrium"}
            continue
        t0 = time.perf_counter()
        Sv = sen_mod.sensitivity_matrix(lin, par, held, method, tol or sen_mod.PCG_REL_TOL)
        dt = time.perf_counter() - t0
        if S_direct is None:
            S_direct = Sv.S
        variants[name] = {"solve_s": dt, "step_s": t_lin + dt, "over_equilibrium": (t_lin + dt) / out["equilibrium_s"],
                          "max_rel_diff_vs_direct": float(np.abs(Sv.S - S_direct).max() / np.abs(S_direct).max()),
                          **Sv.info}
    out["sensitivity_variants"] = variants
    lin = par = held = None

    if default_mesh and not args.no_case:
        # the whole case as `exutorso run` does it (build, equilibrium, S, SVD, tolerances)
        case_s = et.load_case(args.case, overrides=BASE_OVERRIDES + list(args.set)
                              + ["sensitivity.enabled=true", "sensitivity.check_fd=false",
                                 "sensitivity.validate=false"])
        t0 = time.perf_counter()
        run = et.run(case_s)
        out["whole_case_s"] = time.perf_counter() - t0
        out["whole_case_timings_s"] = {k: run.summary["timings_s"][k] for k in
                                       ("build", "equilibrium.solve_s", "analyse", "sensitivity", "total")
                                       if k in run.summary["timings_s"]}

    if default_mesh and not args.no_fd:
        # Exudyn's own baseline: forward differences of complete solves
        from exudyn.processing import ComputeSensitivities

        S_imp = sens["S"].S  # (432, 20)
        names = list(sens["S"].params)
        xi0 = {n: float(case.data["params"].get(n, 1.0)) for n in names}
        fd_solves = {"n": 0, "failed": 0}

        def parameter_function(pdict):
            p = {k: float(v) for k, v in pdict.items() if k in xi0}
            m = model.with_params(p)
            e = et.solve(m)
            fd_solves["n"] += 1
            fd_solves["failed"] += int(not e.converged)
            return feature_points(m, e.position, e.rotation).ravel()

        t0 = time.perf_counter()
        _, _, _, S_fd = ComputeSensitivities(parameter_function,
                                             {n: (xi0[n], args.fd_rel_step, 0) for n in names},
                                             showProgress=False)
        t_fd = time.perf_counter() - t0
        S_fd = np.asarray(S_fd).T  # ComputeSensitivities returns (nParams, nOutputs)
        scale = np.abs(S_imp).max(axis=0)
        out["fd"] = {
            "method": f"exudyn.processing.ComputeSensitivities, forward differences, relStep={args.fd_rel_step:g}",
            "solves": fd_solves["n"], "failed_solves": fd_solves["failed"], "time_s": t_fd,
            "fd_over_implicit": t_fd / out["sensitivity_s"],
            "max_rel_diff": float(np.abs(S_fd - S_imp).max() / np.abs(S_imp).max()),
            "max_rel_diff_per_column": float((np.abs(S_fd - S_imp).max(axis=0) / np.where(scale > 0, scale, 1)).max()),
            "shape": list(S_fd.shape),
        }

    if default_mesh and args.exudyn_reference:
        # Exudyn's own Newton (mbs.SolveStatic, EigenSparse) on the same model, for reference
        from exutorso_plugins.engines.exudyn_engine import ExudynEngine

        e2 = ExudynEngine(newton="exudyn").solve(model, settings)
        out["exudyn_solvestatic"] = {
            "equilibrium_s": e2.timings["solve_s"], "newton_iterations": e2.newton_iterations,
            "converged": e2.converged,
            "max_abs_dq_vs_fast": float(np.abs(e2.q - eq.q).max()),
        }

    out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB

    if args.fast_variant and getattr(engine, "newton", None) == "fast" and getattr(engine, "reproducible", False):
        # the same inexact Newton without PARDISO's reproducibility mode (solve.options.reproducible
        # = false: parallel solves), median of the same number of repeats; last, so that
        # peak_rss_MiB above is that of the measured path alone
        from exutorso_plugins.engines.exudyn_engine import ExudynEngine

        fast = ExudynEngine(**{**{k: getattr(engine, k) for k in ExudynEngine.options}, "reproducible": False})
        _free_preconditioner(eq)  # the measured solve's factor: the variant's own memory
        t2 = []
        for _ in range(len(ts)):
            e2 = None
            gc.collect()
            e2 = fast.solve(model, settings)
            _free_preconditioner(e2)
            t2.append(e2.timings["solve_s"])
        out["not_reproducible"] = {
            "equilibrium_s": statistics.median(t2), "equilibrium_runs_s": t2, "converged": e2.converged,
            "newton_iterations": e2.newton_iterations, "factorizations": e2.engine["factorizations"],
            "pcg_iterations": (e2.engine.get("krylov") or {}).get("pcg_iterations"),
            "newton_phases_s": {k: v for k, v in e2.timings.items() if k.startswith("newton_")},
            "max_abs_dq_vs_reproducible": float(np.abs(e2.q - eq.q).max()),
        }
        out["not_reproducible_over_equilibrium"] = out["not_reproducible"]["equilibrium_s"] / out["equilibrium_s"]

    out["loadavg_end"] = os.getloadavg()
    out["exudyn_version"] = exudyn.__version__
    return out


# ------------------------------------------------------------------ parent
def _fmt(v, f="{:.3g}"):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f.format(v)
    return str(v)


def print_table(rows: list[dict], summary: dict) -> None:
    cols = [("n_tets", "n_tets", "{}"), ("n_dof", "n_dof", "{}"), ("build_s", "build s", "{:.1f}"),
            ("mesh_s", "mesh s", "{:.1f}"), ("mesh_over_equilibrium", "mesh/eq", "{:.2f}"),
            ("equilibrium_s", "equil s", "{:.2f}"), ("norep_s", "norep s", "{:.2f}"), ("newton_iterations", "its", "{}"),
            ("factorizations", "facts", "{}"), ("pcg", "pcg its", "{}"),
            ("time_per_iteration_s", "s/it", "{:.3f}"), ("fact_s", "fact s", "{:.3f}"),
            ("iteration_over_factorization", "it/fact", "{:.2f}"), ("fact1_s", "fact32 s", "{:.3f}"),
            ("tangent_assembly_s", "tangent s", "{:.3f}"), ("plain_s", "plain s", "{:.2f}"),
            ("plain_over_inexact", "plain/eq", "{:.2f}"), ("sensitivity_s", "sens s", "{:.2f}"),
            ("sensitivity_over_equilibrium", "sens/eq", "{:.3f}"), ("sens_direct", "direct/eq", "{:.3f}"),
            ("sens_pcg8", "pcg8/eq", "{:.3f}"), ("peak_rss_MiB", "peak MiB", "{:.0f}")]
    table = []
    for r in rows:
        r = dict(r)
        r["fact_s"] = r.get("factorization", {}).get("median_s")
        r["fact1_s"] = r.get("factorization_single", {}).get("median_s")
        r["pcg"] = (r.get("krylov") or {}).get("pcg_iterations")
        r["plain_s"] = r.get("plain_newton", {}).get("equilibrium_s")
        r["norep_s"] = r.get("not_reproducible", {}).get("equilibrium_s")
        sv = r.get("sensitivity_variants", {})
        r["sens_direct"] = sv.get("direct", {}).get("over_equilibrium")
        r["sens_pcg8"] = sv.get("pcg_1e-8", {}).get("over_equilibrium")
        table.append([_fmt(r.get(k), f) for k, _, f in cols])
    heads = [h for _, h, _ in cols]
    w = [max([len(h)] + [len(t[i]) for t in table]) for i, h in enumerate(heads)]  # (no row if every size failed)
    print("  ".join(h.rjust(w[i]) for i, h in enumerate(heads)))
    for t in table:
        print("  ".join(c.rjust(w[i]) for i, c in enumerate(t)))
    print()
    for r in rows:
        if "solvers" in r:
            print(f"linear solvers on the equilibrium tangent, n_tets={r['n_tets']} (n={r['n_free_dof']}): "
                  + "; ".join(f"{k} {v['factorize_s']:.3f} s" if "factorize_s" in v else f"{k}: {next(iter(v.values()))}"
                              for k, v in r["solvers"].items()))
    for r in rows:
        if "whole_case_s" in r:
            print(f"whole case at the default mesh (build + equilibrium + S + SVD + tolerances): "
                  f"{r['whole_case_s']:.1f} s  {r['whole_case_timings_s']}")
        if "fd" in r:
            f = r["fd"]
            print(f"FD baseline ({f['method']}): {f['solves']} solves, {f['time_s']:.1f} s; implicit "
                  f"{r['sensitivity_s']:.2f} s; FD/implicit = {f['fd_over_implicit']:.0f}x; "
                  f"max rel diff {f['max_rel_diff']:.2e} (per column {f['max_rel_diff_per_column']:.2e})")
        if "exudyn_solvestatic" in r:
            x = r["exudyn_solvestatic"]
            print(f"Exudyn mbs.SolveStatic (EigenSparse) at n_tets={r['n_tets']}: {x['equilibrium_s']:.1f} s, "
                  f"{x['newton_iterations']} its; fast/SolveStatic = {r['equilibrium_s'] / x['equilibrium_s']:.3f}; "
                  f"max |dq| {x['max_abs_dq_vs_fast']:.1e}")
    for k, v in summary.items():
        print(f"{k}: {v}")


def _n_tets(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"a size is a tissue.n_tets >= 1, got {text}")
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=_n_tets, nargs="+", default=None,
                    help="requested tissue.n_tets per run (default: the case's default, 50000, 100000, 200000, "
                         "400000)")
    ap.add_argument("--quick", action="store_true", help="default mesh only; no FD baseline, no SolveStatic reference")
    ap.add_argument("--case", default=str(CASE))
    ap.add_argument("--set", action="append", default=[], help="extra case override (repeatable)")
    ap.add_argument("--repeats", type=int, default=None, help="equilibrium repeats at the default mesh (median)")
    ap.add_argument("--fact-repeats", type=int, default=3, help="repeats of one factorisation (median)")
    ap.add_argument("--mesh-repeats", type=int, default=1, help="repeats of the model build, for the mesher's time (median)")
    ap.add_argument("--fd-rel-step", type=float, default=1e-5)
    ap.add_argument("--no-fd", action="store_true")
    ap.add_argument("--no-case", action="store_true", help="skip the whole-case timing")
    ap.add_argument("--no-solver-table", action="store_true")
    ap.add_argument("--plain", action=argparse.BooleanOptionalAction, default=True,
                    help="also time plain Newton (a factorisation per iteration) up to --plain-max-tets")
    ap.add_argument("--plain-max-tets", type=int, default=110000)
    ap.add_argument("--fast-variant", action=argparse.BooleanOptionalAction, default=True,
                    help="also time the equilibrium with solve.options.reproducible = false (column 'norep s')")
    ap.add_argument("--solver-table-max-tets", type=int, default=110000,
                    help="the table of every linear solver on the tangent up to this size (SuperLU takes minutes above)")
    ap.add_argument("--exudyn-reference", action=argparse.BooleanOptionalAction, default=None,
                    help="also time mbs.SolveStatic at the default mesh (default: on unless --quick)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes at a time (default 1)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "latest.json"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n-tets", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--default-mesh", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        args.repeats = args.repeats or 1
        res = worker(args)
        print("RESULT " + json.dumps(res, default=float))
        return 0

    sys.path.insert(0, str(ROOT))
    import exutorso as et

    default_n = int(et.load_case(args.case, overrides=BASE_OVERRIDES + args.set).data["tissue"]["n_tets"])
    sizes = args.sizes or ([default_n] if args.quick else [default_n, 50000, 100000, 200000, 400000])
    for n in sizes:  # every size through the case's own checks, before any worker starts
        try:
            et.load_case(args.case, overrides=BASE_OVERRIDES + args.set + [f"tissue.n_tets={n}"])
        except et.CaseError as exc:
            ap.error(f"--sizes {n}: {exc}")
    if args.quick:
        args.no_fd = True
    ref = (not args.quick) if args.exudyn_reference is None else args.exudyn_reference
    rows, t_all = [], time.perf_counter()
    cmds = {}
    for n in sizes:
        is_default = n == default_n
        cmd = [sys.executable, __file__, "--worker", "--n-tets", str(n), "--case", args.case,
               "--fact-repeats", str(args.fact_repeats), "--mesh-repeats", str(args.mesh_repeats), "--fd-rel-step", str(args.fd_rel_step),
               "--repeats", str(args.repeats or (3 if is_default else 1)),
               "--plain-max-tets", str(args.plain_max_tets), "--solver-table-max-tets", str(args.solver_table_max_tets)]
        cmd += [f"--set={s}" for s in args.set]
        cmd += ["--default-mesh"] if is_default else []
        cmd += ["--no-fd"] if args.no_fd else []
        cmd += ["--no-case"] if args.no_case else []
        cmd += ["--no-solver-table"] if args.no_solver_table else []
        cmd += [] if args.plain else ["--no-plain"]
        cmd += [] if args.fast_variant else ["--no-fast-variant"]
        cmd += ["--exudyn-reference"] if (ref and is_default) else ["--no-exudyn-reference"]
        cmds[n] = cmd
    # --jobs 1 (default): one worker after the other; --jobs N: the largest size first, at most N
    # workers at a time (they then compete for the cores: the JSON records which ran together)
    pending = sorted(sizes, reverse=True) if args.jobs > 1 else list(sizes)
    running: dict = {}
    results: dict = {}
    while pending or running:
        while pending and len(running) < args.jobs:
            n = pending.pop(0)
            print(f"[benchmarks] n_tets={n} ...", file=sys.stderr, flush=True)
            running[n] = (subprocess.Popen(cmds[n], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           text=True), sorted(running))
        time.sleep(0.5)
        for n, (p, alongside) in list(running.items()):
            if p.poll() is None:
                continue
            stdout, stderr = p.communicate()
            del running[n]
            line = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
            if p.returncode != 0 or not line:
                results[n] = {"n_tets": n, "error": (stderr or stdout)[-2000:]}
                print(f"[benchmarks] n_tets={n} failed:\n{stderr[-2000:]}", file=sys.stderr)
                continue
            results[n] = json.loads(line[0][7:])
            results[n]["ran_alongside"] = alongside + sorted(running)
            partial = Path(args.out).with_suffix(".partial.json")  # each size as soon as it is done
            partial.parent.mkdir(parents=True, exist_ok=True)
            partial.write_text(json.dumps({"rows": list(results.values()), "argv": sys.argv[1:]}, indent=1,
                                          default=float))
            print(f"[benchmarks] n_tets={n} done", file=sys.stderr, flush=True)
    rows = [results[n] for n in sizes]
    ok = [r for r in rows if "equilibrium_s" in r]
    summary: dict = {}
    if len(ok) >= 2:
        nt = np.array([r["n_tets"] for r in ok], float)
        for key, name in (("equilibrium_s", "growth exponent equilibrium time ~ n_tets^k"),
                          ("sensitivity_s", "growth exponent sensitivity time ~ n_tets^k"),
                          ("peak_rss_MiB", "growth exponent peak memory ~ n_tets^k"),
                          ("mesh_s", "growth exponent meshing time ~ n_tets^k")):
            y = np.array([r[key] for r in ok], float)
            summary[name] = round(float(np.polyfit(np.log(nt), np.log(y), 1)[0]), 3)
        if all("not_reproducible" in r for r in ok):
            y = np.array([r["not_reproducible"]["equilibrium_s"] for r in ok], float)
            name = "growth exponent equilibrium time, reproducible = false ~ n_tets^k"
            summary[name] = round(float(np.polyfit(np.log(nt), np.log(y), 1)[0]), 3)
        for get, name in ((lambda r: r["factorization"]["median_s"], "one factorisation"),
                          (lambda r: r["factorization_single"]["median_s"], "one single-precision factorisation"),
                          (lambda r: r.get("tangent_assembly_s"), "one tangent assembly"),
                          (lambda r: r.get("plain_newton", {}).get("equilibrium_s"), "plain-Newton equilibrium")):
            y = [get(r) for r in ok]
            if all(v is not None for v in y):
                summary[f"growth exponent {name} ~ n_tets^k"] = round(
                    float(np.polyfit(np.log(nt), np.log(np.array(y, float)), 1)[0]), 3)
    base = [r for r in ok if r.get("n_tets_requested") == default_n]
    for r in ok:
        if base and r is not base[0]:
            b = base[0]
            summary[f"equilibrium exponent default mesh -> {r['n_tets']} tets"] = round(float(
                np.log(r["equilibrium_s"] / b["equilibrium_s"]) / np.log(r["n_tets"] / b["n_tets"])), 3)
            if "not_reproducible" in r and "not_reproducible" in b:
                summary[f"equilibrium exponent default mesh -> {r['n_tets']} tets, reproducible = false"] = round(
                    float(np.log(r["not_reproducible"]["equilibrium_s"] / b["not_reproducible"]["equilibrium_s"])
                          / np.log(r["n_tets"] / b["n_tets"])), 3)
    summary["peak memory"] = "ru_maxrss of each size's fresh worker process (RSS high-water mark, MiB)"
    eq_repeats = (f"median of {args.repeats} at every size" if args.repeats
                  else "median of 3 at the default mesh, 1 otherwise")
    summary["repeats"] = (f"equilibrium (and its reproducible = false variant): {eq_repeats}; one factorisation: "
                          f"median of {args.fact_repeats}; mesher: median of {args.mesh_repeats} builds; FD baseline, "
                          "whole case, sensitivity: 1 run")
    summary["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, python {platform.python_version()}"
    summary["benchmark wall time s"] = round(time.perf_counter() - t_all, 1)
    print_table(ok, summary)
    for r in rows:
        if "error" in r:
            print(f"n_tets={r['n_tets']}: ERROR {r['error'][-500:]}")
    outp = Path(args.out)
    failed = [r["n_tets"] for r in rows if "error" in r]
    if failed:  # a run with a failed size is kept beside the results, never written over them
        outp = outp.with_suffix(".failed.json")
    outp.parent.mkdir(parents=True, exist_ok=True)
    outp.write_text(json.dumps({"rows": rows, "summary": summary, "argv": sys.argv[1:], "failed_sizes": failed},
                               indent=1, default=float))
    print(f"[benchmarks] wrote {outp}" + (f" (sizes {failed} failed; {args.out} left as it was)" if failed else ""),
          file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
