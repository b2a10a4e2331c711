"""Command line: ``exutorso run CASE --out DIR [--set key=value ...]``, ``exutorso plugins``,
``exutorso case CASE`` (print the resolved case), ``exutorso study STUDY --out DIR``."""

from __future__ import annotations

import argparse
import json
import sys

from . import registry
from .case import CaseError, dumps_toml, load_case
from .contracts import KINDS


def _run(args) -> int:
    from .api import run

    extra = []
    if args.check_fd:
        extra += ["sensitivity.enabled=true", "sensitivity.check_fd=true"]
    if args.validate:
        extra += ["sensitivity.enabled=true", "sensitivity.validate=true"]
    case = load_case(args.case, overrides=args.set + extra)
    r = run(case, out_dir=args.out)
    s = r.summary
    print(f"case      {args.case}  ->  {args.out}")
    print(f"model     {s['model']['n_bodies']} bodies, {s['model']['n_joints']} joints, "
          f"{s['model']['n_dof']} dof" + (f", {s['model']['n_tets']} tets" if "n_tets" in s["model"] else ""))
    print(f"load      {s['load']['total_N']:.1f} N ({case.data['load']['scenario']})")
    c = s["cobb_deg"]
    print(f"cobb      rest {c['rest']:.2f} deg ({'-'.join(c['rest_end_vertebrae'])}), "
          f"loaded {c['loaded']:.2f} deg ({'-'.join(c['loaded_end_vertebrae'])})")
    print(f"spine     max vertebra displacement {s['spine']['max_vertebra_displacement_mm']:.2f} mm "
          f"({s['spine']['max_vertebra_displacement_at']})")
    v = s["solver"]
    print(f"solver    {v['backend']}: converged={v['converged']} newton={v['newton_iterations']} "
          f"residual={v['residual_norm']:.2e}")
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
        print("error: the finite-difference check of the sensitivities failed; see result.json", file=sys.stderr)
        return 3
    if not v["converged"]:
        print("error: the static solve did not converge; see result.json", file=sys.stderr)
        return 2
    return 0


def _study(args) -> int:
    from .study import load_study, run_study
    from .study.analysis import summary_lines

    st = load_study(args.study, overrides=args.set)
    res = run_study(st, args.out, scheduler=args.scheduler, n_workers=args.workers, retry_failed=args.retry_failed)
    s = res.summary
    c = s["counts"]
    print(f"study     {args.study}  ->  {args.out}")
    print(f"design    {st.design['kind']}: {c['runs']} runs ({c['run']} run now, {c['reused']} reused), "
          f"{c['ok']} ok, {c['failed']} failed")
    print(f"cluster   {s['cluster']['kind']} {s['cluster']['scheduler']}, {s['cluster']['n_workers']} workers")
    for line in summary_lines(res.analysis):
        print(line)
    for f in s["failed"][:5]:
        print(f"failed    {f['id']}: {f['error']}")
    print(f"time      {s['timings_s']['total']:.2f} s")
    return 0 if c["failed"] == 0 else 4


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
    r.set_defaults(func=_run)
    c = sub.add_parser("case", help="print the resolved case (every default filled in)")
    c.add_argument("case")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.set_defaults(func=_case)
    st = sub.add_parser("study", help="run (or resume) a study of many runs on Dask; write results to --out")
    st.add_argument("study")
    st.add_argument("--out", required=True, help="study directory (re-running it resumes)")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a study value, e.g. design.n=128 or set=['tissue.n_tets=4000'] (repeatable)")
    st.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="address of an existing Dask scheduler (default: study.scheduler, else a LocalCluster)")
    st.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    st.add_argument("--retry-failed", action="store_true", help="re-run the runs recorded as failed")
    st.set_defaults(func=_study)
    pl = sub.add_parser("plugins", help="list the registered plugins with versions and options")
    pl.set_defaults(func=_plugins)
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except (CaseError, registry.PluginError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
