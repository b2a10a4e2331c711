"""Vertebra displacements of a case under variants of one model component (the support
set, the joint law, ...) against the first variant.

    .venv/bin/python scripts/compare_variants.py cases/scoliosis.toml \
        --vary supports.variant=paper,t1_rotation_fixed,pelvis_fixed
    .venv/bin/python scripts/compare_variants.py cases/scoliosis.toml --sensitivity \
        --vary joints.law=linear_axis_angle,bilinear_asymmetric,exponential_stiffening

Per variant and vertebra (T1-L5): the RMS over its 8 bounding-box corners of the
displacement under the load, and two differences to the reference (first) variant,
both normalised by the reference's largest vertebra displacement:

* ``mag``: the difference of the RMS displacement magnitudes (what the paper compares);
* ``vec``: the RMS of the corner displacement *vector* differences (direction too).

With ``--sensitivity`` each variant also gets its grouped sensitivity ranking and the
tolerances (5 mm bound, max norm) of the paper's Table 2 parameters. The last line is
JSON with every number.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import exutorso as et


def _one(case_path: str, overrides: list[str], sensitivity: bool, subject=None):
    case = et.load_case(case_path, overrides=overrides + [f"sensitivity.enabled={str(sensitivity).lower()}"])
    model = et.pipeline.build_model(case, subject=subject)
    eq = et.solve(model)
    if not eq.converged:
        raise SystemExit(f"{overrides}: the equilibrium did not converge ({eq.engine.get('message', '')})")
    a = et.analyse(model, eq)
    du = a["z_loaded"] - a["z_rest"]
    out = {"model": model, "du": du, "cobb": a["cobb_deg"]["loaded"],
           "disp_mm": a["spine"]["vertebra_rms_corner_displacement_mm"]}
    if sensitivity:
        s = et.sensitivities(model, eq)["analysis"]
        out["ranking"] = s["ranking"]
        out["tol_max_pct"] = {p: 100 * v for p, v in s["tolerance"]["max"].items()}
        out["tol_uniform_pct"] = 100 * s["tolerance"]["uniform_max"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case")
    ap.add_argument("--vary", required=True, help="KEY=V1,V2,...: the first value is the reference")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--sensitivity", action="store_true")
    args = ap.parse_args()
    key, _, vals = args.vary.partition("=")
    values = [v for v in vals.split(",") if v]
    if not key or len(values) < 2:
        raise SystemExit("--vary needs KEY=REFERENCE,OTHER[,...]")
    res = {}
    subject = None
    for v in values:
        res[v] = _one(args.case, args.set + [f"{key}={v}"], args.sensitivity, subject)
        subject = res[v]["model"].subject
    ref = res[values[0]]
    names = ref["model"].features.bone_name
    vert = [b for b in dict.fromkeys(names) if b != "pelvis"]
    scale = max(ref["disp_mm"][b] for b in vert)
    summary = {"case": args.case, "key": key, "reference": values[0], "overrides": args.set, "variants": {}}
    print(f"{key}: reference {values[0]!r}; differences normalised by its largest vertebra displacement "
          f"({scale:.3f} mm)")
    print(f"{'vertebra':8s} " + " ".join(f"{v[:18]:>18s}" for v in values))
    for b in vert:
        print(f"{b:8s} " + " ".join(f"{res[v]['disp_mm'][b]:15.3f} mm" for v in values))
    for v in values[1:]:
        r = res[v]
        mag = {b: (r["disp_mm"][b] - ref["disp_mm"][b]) / scale for b in vert}
        vec = {b: 1e3 * float(np.sqrt(np.mean(np.sum((r["du"][names == b] - ref["du"][names == b]) ** 2, axis=1))))
               / scale for b in vert}
        summary["variants"][v] = {"max_mag_diff_pct": 100 * max(abs(x) for x in mag.values()),
                                  "max_vec_diff_pct": 100 * max(vec.values()),
                                  "at": max(vert, key=lambda b: abs(mag[b])), "cobb_loaded_deg": r["cobb"]}
        print(f"{v}: max |magnitude difference| {summary['variants'][v]['max_mag_diff_pct']:.2f} % "
              f"(at {summary['variants'][v]['at']}), max vector difference "
              f"{summary['variants'][v]['max_vec_diff_pct']:.2f} %, Cobb loaded {r['cobb']:.2f} deg "
              f"(reference {ref['cobb']:.2f} deg)")
    summary["reference_cobb_loaded_deg"] = ref["cobb"]
    summary["reference_max_disp_mm"] = scale
    if args.sensitivity:
        for v in values:
            r = res[v]
            summary["variants"].setdefault(v, {}).update(
                {"ranking": r["ranking"], "tol_max_pct": r["tol_max_pct"], "tol_uniform_pct": r["tol_uniform_pct"]})
            t = r["tol_max_pct"]
            print(f"{v}: ranking {', '.join(r['ranking'][:6])}; tolerance (5 mm) uniform {r['tol_uniform_pct']:.1f} %, "
                  + ", ".join(f"{p} {t[p]:.1f} %" for p in ("kv_alpha", "kv_beta", "kv_gamma", "mu") if p in t))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
