"""Vertebra displacements of a case with the Neo-Hookean and the St. Venant-Kirchhoff
tissue (the paper reports them within 3 % of each other).

    .venv/bin/python scripts/compare_materials.py cases/scoliosis.toml [--set key=value ...]

Prints, per vertebra, the RMS corner displacement under the load for both materials and
the relative difference, normalised by the largest vertebra displacement. Both solves
must converge: St. Venant-Kirchhoff softens in compression and has a limit point
(under uniaxial compression at a stretch of 1/sqrt(3)), which the skin pads of the full
brace can reach.
"""

from __future__ import annotations

import argparse
import json


import exutorso as et


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    out = {}
    subject = None
    for mat in ("neo_hookean", "st_venant_kirchhoff"):
        case = et.load_case(args.case, overrides=args.set + [f"tissue.material={mat}", "sensitivity.enabled=false"])
        model = et.pipeline.build_model(case, subject=subject)
        subject = model.subject
        eq = et.solve(model)
        if not eq.converged:
            raise SystemExit(f"{mat}: the equilibrium did not converge ({eq.engine.get('message', '')}); "
                             "nothing to compare (St. Venant-Kirchhoff loses stability in strong compression: "
                             "try a smaller load, e.g. --set load.options.total_N=75)")
        a = et.analyse(model, eq)
        out[mat] = {"cobb": a["cobb_deg"]["loaded"], "converged": eq.converged,
                    "disp_mm": a["spine"]["vertebra_rms_corner_displacement_mm"],
                    "stretch": [float(x) for x in model.tissue.elements.principal_stretches(eq.nodes)[:, [0, 2]]
                                .reshape(-1)[[0, -1]]]}
    nh, sv = out["neo_hookean"]["disp_mm"], out["st_venant_kirchhoff"]["disp_mm"]
    vert = [v for v in nh if v != "pelvis"]
    scale = max(nh[v] for v in vert)
    rel = {v: (sv[v] - nh[v]) / scale for v in vert}
    print(f"{'vertebra':8s} {'NH [mm]':>9s} {'StVK [mm]':>9s} {'diff/max':>9s}")
    for v in vert:
        print(f"{v:8s} {nh[v]:9.3f} {sv[v]:9.3f} {100 * rel[v]:8.2f}%")
    print(f"max |difference| / max displacement: {100 * max(abs(r) for r in rel.values()):.2f} %")
    print(f"Cobb loaded: NH {out['neo_hookean']['cobb']:.2f} deg, StVK {out['st_venant_kirchhoff']['cobb']:.2f} deg")
    print(json.dumps({"max_rel_diff": max(abs(r) for r in rel.values())}))


if __name__ == "__main__":
    main()
