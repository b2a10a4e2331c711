"""The most any brace could correct (exutorso.design.bound; docs/theory.md, "The most a brace
can correct"): the skin force field of at most the brace's budget, under the patch-pressure
limit, inside the friction cone and with no net force or moment on the brace, that lowers the
Cobb angle most, linearised and re-solved in full.

    .venv/bin/python scripts/brace_bound.py cases/scoliosis.toml --out DIR [--set KEY=VALUE ...]

Writes DIR/bound.json and DIR/field_<k>.npz (each programme's field, in the force_file format).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from exutorso.case import load_case
from exutorso.design.bound import MEASURES, brace_bound
from exutorso.errors import CaseError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("case", help="a case with a contact brace (its trim lines, opening, budget and friction)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="case override (repeatable)")
    ap.add_argument("--pads-case", default="cases/scoliosis_pads.toml",
                    help="pads of fixed force whose load options are compared on the same mesh ('' for none)")
    ap.add_argument("--budget", type=float, help="total normal force [N] (default: the case's total_N)")
    ap.add_argument("--pressure-limit-kPa", type=float, help="patch pressure limit (default: design's, 30 kPa)")
    ap.add_argument("--friction", type=float, help="friction coefficient (default: the case's)")
    ap.add_argument("--iterations", type=int, default=3, help="linear programmes, each linearised at the last field")
    ap.add_argument("--measure", default="cobb", choices=MEASURES[:2],
                    help="the Cobb measure to lower: the design's soft maximum over every pair of vertebrae, or the "
                         "angle between the rest end vertebrae")
    ap.add_argument("--sagittal-tolerance-deg", type=float, default=5.0,
                    help="kyphosis and lordosis within this of rest, as the design's constraints (negative: free)")
    ap.add_argument("--rotation-tolerance-deg", type=float,
                    help="the apical rotation at most this above rest (default: free, as in the design)")
    args = ap.parse_args(argv)
    over = ["sensitivity.enabled=false", "output.report=false", *args.set]
    try:
        case = load_case(args.case, over)
        pads = load_case(args.pads_case, over) if args.pads_case else None
        report = brace_bound(case, Path(args.out), budget_N=args.budget, pressure_limit_kPa=args.pressure_limit_kPa,
                             friction=args.friction, iterations=args.iterations, measure=args.measure,
                             sagittal_tolerance_deg=None if args.sagittal_tolerance_deg < 0
                             else args.sagittal_tolerance_deg, rotation_tolerance_deg=args.rotation_tolerance_deg,
                             pads_case=pads, log=lambda s: print(s, flush=True))
    except CaseError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    report["case"] = args.case  # as given (the record's own is the resolved path)
    report["command"] = " ".join(["scripts/brace_bound.py", *(argv if argv is not None else sys.argv[1:])])
    out = Path(args.out)
    tmp = out / "bound.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    tmp.replace(out / "bound.json")
    print(json.dumps({k: report[k] for k in ("rest", "contact_brace", "pads", "best_field") if k in report}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
