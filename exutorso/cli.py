"""Command line: ``exutorso run CASE --out DIR [--set key=value ...]``, ``exutorso plugins``,
``exutorso case CASE`` (print the resolved case).

Exit codes: 0 success; 1 an internal error (a bug: ``--verbose`` shows the traceback);
2 invalid input (case file, override, option, mesh or data file); 3 the finite-difference
check of the sensitivities failed; 4 the static solve did not reach equilibrium
(``result.json`` says why, ``failed_state.npz`` holds the last state); 5 the output folder
cannot be used (it holds an older run and ``--overwrite`` was not given, or another run
is writing it); 130 / 143 interrupted by SIGINT (Ctrl-C) / SIGTERM (nothing written).
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback

from . import registry
from .case import CaseError, dumps_toml, load_case
from .contracts import KINDS
from .diagnosis import NoEquilibrium
from .rundir import Interrupted, OutputError, install_signal_handlers, interrupted, restore_signal_handlers

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_FD_CHECK, EXIT_NO_EQUILIBRIUM, EXIT_OUTPUT = 0, 1, 2, 3, 4, 5
EXIT_SIGNAL = {"SIGINT": 130, "SIGTERM": 143}


def _run(args) -> int:
    from .api import run

    extra = []
    if args.check_fd:
        extra += ["sensitivity.enabled=true", "sensitivity.check_fd=true"]
    if args.validate:
        extra += ["sensitivity.enabled=true", "sensitivity.validate=true"]
    case = load_case(args.case, overrides=args.set + extra)
    r = run(case, out_dir=args.out, overwrite=args.overwrite)
    s = r.summary
    print(f"case      {args.case}  ->  {args.out}")
    print(f"model     {s['model']['n_bodies']} bodies, {s['model']['n_joints']} joints, "
          f"{s['model']['n_dof']} dof" + (f", {s['model']['n_tets']} tets" if "n_tets" in s["model"] else ""))
    print(f"load      {s['load']['total_N']:.1f} N ({case.data['load']['scenario']})")
    v = s["solver"]
    if v["status"] != "converged":
        print(f"solver    {v['backend']}: FAILED after {v['newton_iterations']} Newton iterations, "
              f"{s['timings_s']['total']:.1f} s")
        print(f"error: {v['diagnosis']}\n  the last state is in {args.out}/failed_state.npz (not a result); "
              "result.json holds no loaded quantities", file=sys.stderr)
        return EXIT_NO_EQUILIBRIUM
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
    if "sensitivity" in s and isinstance(s["sensitivity"]["fd_check"], dict) and not s["sensitivity"]["fd_check"]["passed"]:
        bad = {k: v for k, v in s["sensitivity"]["fd_check"]["params"].items() if not v["passed"]}
        print("error: the finite-difference check of the sensitivities failed for " + ", ".join(
            f"{k} (error {1e3 * v['max_abs_error']:.3g} mm per unit ratio > bound {1e3 * v['bound']:.3g})"
            for k, v in bad.items()) + "; the implicit S disagrees with finite differences of the full solve "
            "beyond the measured solver and truncation errors: an inconsistent tangent or parameter derivative "
            "of a plugin, or a solve near a limit point; see sensitivity.fd_check in result.json", file=sys.stderr)
        return EXIT_FD_CHECK
    return EXIT_OK


def _plugins(args) -> int:
    out = {}
    for kind in KINDS:
        out[kind] = {}
        for name in registry.available(kind):
            cls = registry.get(kind, name)
            out[kind][name] = {"version": cls.version, "options": cls.options}
    print(json.dumps(out, indent=2, default=str))
    return 0


def _case(args) -> int:
    case = load_case(args.case, overrides=args.set)
    print(dumps_toml(case.data), end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="exutorso", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="build, solve and analyse a case; write results to --out")
    r.add_argument("case")
    r.add_argument("--out", required=True, help="result directory")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a case value, e.g. params.kv_gamma=1.1 (repeatable)")
    r.add_argument("--check-fd", action="store_true",
                   help="check the implicit sensitivities against central FD of the full solve")
    r.add_argument("--validate", action="store_true",
                   help="the paper's Fig. 4 validation: re-solve at 1 %% and 10 %% changes of each parameter")
    r.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="show the traceback of an error")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing result folder as a whole (default: refuse)")
    r.set_defaults(func=_run)
    c = sub.add_parser("case", help="print the resolved case (every default filled in)")
    c.add_argument("case")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.set_defaults(func=_case)
    pl = sub.add_parser("plugins", help="list the registered plugins with versions and options")
    pl.set_defaults(func=_plugins)
    p.add_argument("--verbose", action="store_true", help="show the traceback of an error")
    args = p.parse_args(argv)
    verbose = getattr(args, "verbose", False)
    previous = install_signal_handlers()
    try:
        return args.func(args)
    except BaseException as exc:  # noqa: BLE001 - every error ends in one message and an exit code
        if verbose:
            traceback.print_exc()
        return _report(exc, args)
    finally:
        restore_signal_handlers(previous)


def _stage(tb) -> str:
    """The run stage a traceback was in (the innermost exutorso.api step)."""
    names = {"build": "building the model", "solve": "solving", "analyse": "analysing",
             "sensitivities": "computing sensitivities", "_write_sensitivity": "writing results",
             "write_json": "writing results", "write_npz": "writing results", "write_text": "writing results"}
    stage = "starting"
    for frame, _ in traceback.walk_tb(tb):
        stage = names.get(frame.f_code.co_name, stage)
    return stage


def _report(exc: BaseException, args) -> int:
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
    if isinstance(exc, (CaseError, registry.PluginError, ValueError, FileNotFoundError)):
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    print(f"error: internal error {type(exc).__name__}: {exc} (run with --verbose for the traceback)",
          file=sys.stderr)
    return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
