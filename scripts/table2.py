"""This project's tolerance table beside the paper's Table 2 (docs/theory.md, "Sensitivities").

    .venv/bin/python scripts/table2.py runs/scoliosis [runs/healthy ...]

Reads ``tolerances.csv`` and ``result.json`` of each run directory (a run with
``[sensitivity] enabled = true``) and prints, per parameter, the tolerance in % for a
5 mm bound per corner ("max") and as an RMS over corners ("RMSE"), the paper's values
(scoliosis subject), the parameter ranking and the Fig. 4 validation errors.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

PAPER = {  # Table 2 of the paper, scoliosis subject: (5 mm max, 5 mm RMSE) in %
    "all": (26, 46), "kv_x": (20, 35), "kv_y": (42, 61), "kv_z": (77, 74), "kv_alpha": (17, 26),
    "kv_beta": (14, 24), "kv_gamma": (7, 11), "kr_x": (380, 131), "kr_y": (709, 446), "kr_z": (892, 363),
    "kr_alpha": (131, 128), "kr_beta": (290, 135), "kr_gamma": (26, 53), "ks_x": (638, 340), "ks_y": (200, 134),
    "ks_z": (136, 192), "ks_alpha": (274, 284), "ks_beta": (2464, 486), "ks_gamma": (256, 236), "mu": (7, 10),
    "lambda": (36, 39),
}
PAPER_RANKING = ["mu", "kv_gamma", "kv_x", "kv_beta", "kv_alpha", "lambda"]


def main(dirs: list[str]) -> None:
    runs = []
    for d in dirs:
        d = Path(d)
        with open(d / "tolerances.csv") as f:
            tol = {r["param"]: (float(r["max_5mm_pct"]), float(r["rmse_5mm_pct"])) for r in csv.DictReader(f)}
        res = json.loads((d / "result.json").read_text())
        runs.append((res["case"] or d.name, tol, res))
    head = f"{'param':10s}" + "".join(f" {name[:10]:>10s} max {'RMSE':>6s}" for name, _, _ in runs)
    print(head + f"   {'paper max':>9s} {'RMSE':>6s}")
    for p in PAPER:  # a run that did not vary a parameter shows "-" for it
        row = f"{p:10s}" + "".join(f" {t[p][0]:14.1f} {t[p][1]:6.1f}" if p in t else f" {'-':>14s} {'-':>6s}"
                                   for _, t, _ in runs)
        print(row + f"   {PAPER[p][0]:9d} {PAPER[p][1]:6d}")
    print(f"\n{'top 6':10s} paper: {', '.join(PAPER_RANKING)}")
    for name, _, res in runs:
        s = res["sensitivity"]
        print(f"{'':10s} {name}: {', '.join(s['ranking'][:6])}")
    for name, _, res in runs:
        s = res["sensitivity"]
        rank = s["ranking"]
        val = s.get("validation_max_rel_error", {})
        print(f"\n{name}: Cobb {res['cobb_deg']['rest']:.2f} -> {res['cobb_deg']['loaded']:.2f} deg; "
              f"max vertebra displacement {res['spine']['max_vertebra_displacement_mm']:.2f} mm; "
              + (f"kv_beta rank {rank.index('kv_beta') + 1} of {len(rank)}" if "kv_beta" in rank
                 else "kv_beta not among its parameters"))
        if val:
            print("  validation (max over vertebrae and parameters): "
                  + ", ".join(f"{100 * float(k):g} % step: {100 * v:.2f} %" for k, v in val.items()))
        t = s["timings_s"]
        print(f"  sensitivity step {t['sensitivity_step']:.3f} s, equilibrium {t['equilibrium']:.3f} s "
              f"(ratio {t.get('ratio_sensitivity_to_equilibrium', float('nan')):.3f})")


if __name__ == "__main__":
    main(sys.argv[1:] or ["runs/scoliosis"])
