"""Brace design of the contact brace against the default brace, on several subjects (issue 31's
targets): for each subject, one default contact run (sensitivities off, timed), then
``exutorso design`` (its defaults: 30 full solves at most) and the designed brace re-run from
``case.optimised.toml`` as ``exutorso run`` runs it (the design folder's ``optimised/``).

    .venv/bin/python benchmarks/design.py                                   # three subjects, ~30-60 min
    .venv/bin/python benchmarks/design.py --subjects scoliosis --set tissue.n_tets=5000

Subjects: ``scoliosis`` (cases/scoliosis.toml: Lenke 1 type, right thoracic), ``lenke5`` (the
same case with the thoracolumbar/lumbar subject preset), ``mirrored`` (the scoliosis subject
mirrored: ``subject.options.convex_side = "left"``). Per subject the default and the designed
brace's main-curve Cobb angle (the run's ``cobb_deg.loaded``), apical rotation, kyphosis,
lordosis, patch pressure, raw peak pressure and total force, the design's solves and time, and
the time against one default contact solve (target: at most 10 x). Writes ``--out`` (JSON,
written to a temporary file and renamed) and prints a table. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import exutorso as et  # noqa: E402

SUBJECTS = {
    "scoliosis": [],
    "lenke5": ["subject.options.preset=lenke5"],
    "mirrored": ["subject.options.convex_side=left"],
}


def measures(run_dir: Path) -> dict:
    r = json.loads((run_dir / "result.json").read_text())
    c = r["load"].get("contact", {})
    d = r.get("design", {}).get("measures", {})
    return {"converged": bool(r["solver"].get("converged", False)), "cobb_deg": r["cobb_deg"].get("loaded"),
            "cobb_rest_deg": r["cobb_deg"].get("rest"), "soft_max_cobb_deg": d.get("cobb"),
            "apical_rotation_deg": d.get("apical_rotation"), "kyphosis_deg": d.get("kyphosis"),
            "lordosis_deg": d.get("lordosis"), "patch_pressure_kPa": c.get("patch_pressure_kPa"),
            "peak_pressure_kPa": c.get("peak_pressure_kPa"), "total_force_N": c.get("total_normal_N"),
            "strap_tension_N": c.get("strap_tension_N")}


def one(name: str, extra: list[str], out: Path) -> dict:
    base = ["output.report=false", *SUBJECTS[name], *extra]
    case = et.load_case(ROOT / "cases" / "scoliosis.toml", overrides=base + ["sensitivity.enabled=false"])
    t0 = time.perf_counter()
    et.run(case, out / name / "default", overwrite=True)
    t_default = time.perf_counter() - t0
    case = et.load_case(ROOT / "cases" / "scoliosis.toml", overrides=base + ["sensitivity.enabled=false"])
    t0 = time.perf_counter()
    d = et.run_design(case, out_dir=out / name / "design", overwrite=True)
    t_design = time.perf_counter() - t0
    s = d.summary
    # the default brace's measures from the design's start run (the same cold put-on, with the design measures)
    rows = {"default": measures(out / name / "design" / "start"), "designed": measures(out / name / "design" / "optimised")}
    return {"subject": name, "overrides": base, **rows, "solves": s["solves"], "optimiser": {
            k: s["optimiser"][k] for k in ("message", "iterations", "evaluations", "rejected")},
            "rerun_attempts": s["rerun"].get("attempts"), "main_pad": s["main_pad"],
            "variables": s["variables"], "start_gradients": s["start"]["gradients"],
            "time_default_run_s": t_default, "time_design_s": t_design,
            "time_ratio": t_design / t_default,
            "cobb_gain_deg": (rows["default"]["cobb_deg"] - rows["designed"]["cobb_deg"])
            if rows["designed"]["cobb_deg"] is not None else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--subjects", nargs="+", default=list(SUBJECTS), choices=list(SUBJECTS))
    p.add_argument("--set", action="append", default=[], help="a case override for every run")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench_design")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "design.json")
    a = p.parse_args(argv)
    res = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": platform.platform(),
           "cores": os.cpu_count(), "overrides": a.set, "subjects": []}
    for name in a.subjects:
        r = one(name, a.set, a.runs)
        res["subjects"].append(r)
        print(f"{name}: default cobb {r['default']['cobb_deg']:.2f} -> designed "
              f"{r['designed']['cobb_deg'] if r['designed']['cobb_deg'] is None else round(r['designed']['cobb_deg'], 2)}"
              f" deg; {sum(v for k, v in r['solves'].items() if k in ('optimiser',))} optimiser solves, "
              f"{r['time_design_s']:.0f} s = {r['time_ratio']:.1f} x one default run", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=a.out.parent, delete=False, suffix=".tmp") as f:
        json.dump(res, f, indent=1)
    os.replace(f.name, a.out)
    print("\n| subject | brace | Cobb | apical rot. | kyphosis | lordosis | patch kPa | peak kPa | force N |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in res["subjects"]:
        for k in ("default", "designed"):
            m = r[k]

            def f(v, fmt=".2f"):
                return "-" if v is None else format(v, fmt)
            print(f"| {r['subject']} | {k} | {f(m['cobb_deg'])} | {f(m['apical_rotation_deg'])} | "
                  f"{f(m['kyphosis_deg'])} | {f(m['lordosis_deg'])} | {f(m['patch_pressure_kPa'], '.1f')} | "
                  f"{f(m['peak_pressure_kPa'], '.1f')} | {f(m['total_force_N'], '.1f')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
