"""Mesh convergence study of a case: the case at three or more tissue mesh sizes, the
observed order of convergence and the Richardson-extrapolated value of the maximum
vertebra displacement, the loaded Cobb angle and (when the case has a contact brace)
the contact totals, and whether the case's default mesh is within 3 % / 0.5 deg of the
extrapolation (see exutorso/study/convergence.py for the method).

    .venv/bin/python scripts/convergence.py cases/scoliosis.toml --sizes 10000 20000 40000 80000 \\
        --out runs/convergence --set sensitivity.enabled=false

A nested sequence (one mesh refined uniformly, h, h/2, h/4; the answer then converges
as a power of h, which the scatter between meshes generated afresh hides):

    .venv/bin/python scripts/convergence.py cases/scoliosis.toml --nested 4000 --levels 0 1 2 \\
        --out runs/convergence_nested --set sensitivity.enabled=false --keep-runs

How far one mesh of the default size may be from the limit by the chance of its
realisation (the same size with other mesher seeds, tissue.mesh_seed): add
--realisations K (the default mesh and K-1 other seeds).

The limit of the mesh ensemble (every size with K mesher seeds, Richardson on the per-size
means, with the uncertainty the scatter leaves in it), two meshes at a time:

    .venv/bin/python scripts/convergence.py cases/scoliosis.toml --sizes 4000 8000 16000 --seeds 3 \\
        --jobs 2 --out runs/convergence_ensemble --set sensitivity.enabled=false

The same ensemble on a Dask cluster (every mesh one task; for sizes and seeds beyond one
machine, e.g. quadratic tets above 50k, which need more than 24 GiB each):

    .venv/bin/python scripts/convergence.py cases/scoliosis.toml --sizes 20000 40000 80000 --seeds 3 \\
        --scheduler tcp://SCHEDULER:8786 --out runs/convergence_cluster --set sensitivity.enabled=false

Writes DIR/convergence.csv, DIR/convergence.json and (with --keep-runs) each mesh's run
directory DIR/runs/n<N>; prints the table. With --keep-runs --reuse a mesh already solved
for the same resolved case in DIR/runs is read back (to add a finer mesh to a study).

A mesh whose mesher or equilibrium fails is left out (its row says why, convergence.json
lists it under failed_meshes) and the study goes on with the others; the exit status is
then 1 (0: every mesh gave a result; 2: bad input).
"""

from __future__ import annotations

import argparse
import sys

import exutorso as et
from exutorso.study.convergence import convergence_study, format_table, write_study


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", help="case file (TOML)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--sizes", type=int, nargs="+", metavar="N",
                   help="target tissue.n_tets of meshes generated afresh (three or more)")
    g.add_argument("--nested", type=int, metavar="N",
                   help="a nested sequence: the mesh for tissue.n_tets = N refined uniformly --levels times, "
                        "with the default mesh's bone samples")
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2], metavar="K",
                    help="refinement levels of the nested sequence (default 0 1 2; each level 8x the tets)")
    ap.add_argument("--out", required=True, metavar="DIR", help="output folder")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="case override (as for exutorso run), repeatable")
    ap.add_argument("--realisations", type=int, default=1, metavar="K",
                    help="also run the default mesh's size with K-1 other mesher seeds (tissue.mesh_seed) and "
                         "report the spread of the K realisations against the extrapolation (default 1)")
    ap.add_argument("--seeds", type=int, default=1, metavar="K",
                    help="with --sizes: run every size with K mesher seeds and extrapolate the per-size means, "
                         "with the uncertainty of the limit and the probability that the default mesh is within "
                         "the target (default 1)")
    ap.add_argument("--jobs", type=int, default=1, metavar="J",
                    help="with --sizes: solve J meshes at once, in separate processes (default 1)")
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="with --sizes: run every mesh as a task on the Dask cluster at ADDRESS (e.g. "
                         "tcp://10.0.0.5:8786) instead of on this machine; its workers need exutorso installed "
                         "and, with --keep-runs, the output folder on a shared file system")
    ap.add_argument("--keep-runs", action="store_true", help="also write each mesh's run directory")
    ap.add_argument("--reuse", action="store_true",
                    help="with --keep-runs: read back a mesh whose run directory holds the same resolved case")
    args = ap.parse_args(argv)
    try:
        case = et.load_case(args.case, overrides=args.set)
        if args.reuse and not args.keep_runs:
            raise ValueError("--reuse needs --keep-runs (the run directories are what is reused)")
        study = convergence_study(case, args.sizes, nested=args.nested, levels=args.levels, out_dir=args.out if args.keep_runs else None,
                                  progress=lambda m: print(m, flush=True), reuse=args.reuse,
                                  realisations=args.realisations, seeds=args.seeds, jobs=args.jobs,
                                  scheduler=args.scheduler)
    except (et.CaseError, ValueError, RuntimeError) as exc:
        print(f"convergence: {exc}", file=sys.stderr)
        return 2
    csv_path, json_path = write_study(study, args.out)
    print()
    print(format_table(study))
    print(f"\nwrote {csv_path} and {json_path}")
    if study.failed:  # the table stands on the other meshes; the exit status says it is incomplete
        print(f"convergence: {len(study.failed)} mesh(es) failed and are left out: "
              + "; ".join(f"{r.key}: {r.failure[:300]}" for r in study.failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
