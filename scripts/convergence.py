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

The script is a study of [plan] kind = "convergence" run by the studies runner
(exutorso.run_study; the same study as a file: exutorso study studies/convergence.toml
--out DIR). It writes DIR/convergence.csv and DIR/convergence.json, the runner's
DIR/table.parquet, DIR/study.json and one record per mesh in DIR/runs/, and prints the
table. What the runner changed in the options:

* --jobs J: J worker processes of a Dask LocalCluster on this machine (with
  --nested too); each has its share of the cores for the linear solver.
* --scheduler ADDRESS: also with --nested (the default mesh first, then the levels).
* --keep-runs: each mesh's run directory is DIR/runs/<run id>/ (it was DIR/runs/n<N>),
  beside the mesh's record DIR/runs/<run id>.json.
* --reuse: accepted, and now always on, with or without --keep-runs: a re-run into the
  same DIR reads back every mesh already solved there for the same resolved case (the
  runner's resume, by run id; a run is named by its mesh, so a study with one more size
  reuses the others). A mesh that failed is solved again. To solve everything afresh,
  give a new DIR.
* the progress of each mesh is printed when the study ends (a progress bar on a
  terminal while it runs).

A mesh whose mesher or equilibrium fails is left out (its row says why, convergence.json
lists it under failed_meshes) and the study goes on with the others; the exit status is
then 1 (0: every mesh gave a result; 2: bad input, or no Dask scheduler at ADDRESS).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import exutorso as et
from exutorso.study.convergence import MeshRun, progress_line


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
    ap.add_argument("--out", required=True, metavar="DIR", help="output folder (a re-run into it resumes)")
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
                    help="solve J meshes at once, in J worker processes on this machine (default 1)")
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run every mesh as a task on the Dask cluster at ADDRESS (e.g. tcp://10.0.0.5:8786) "
                         "instead of on this machine; its workers need exutorso installed and the output folder "
                         "on a shared file system")
    ap.add_argument("--keep-runs", action="store_true",
                    help="also write each mesh's run directory (DIR/runs/<run id>/)")
    ap.add_argument("--reuse", action="store_true",
                    help="accepted for older command lines: a re-run into the same DIR always reads back the "
                         "meshes solved there for the same resolved case")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        print(f"convergence: --jobs {args.jobs} must be an integer >= 1", file=sys.stderr)
        return 2
    if args.scheduler is not None and args.jobs > 1:
        print("convergence: give --jobs (worker processes on this machine) or --scheduler (a Dask cluster), "
              "not both", file=sys.stderr)
        return 2
    if args.scheduler is not None and not args.scheduler:
        print("convergence: --scheduler needs a Dask scheduler address (e.g. tcp://10.0.0.5:8786)", file=sys.stderr)
        return 2
    plan: dict = {"kind": "convergence", "realisations": args.realisations, "seeds": args.seeds,
                  "keep_runs": args.keep_runs}
    if args.sizes is not None:
        plan["sizes"] = args.sizes
    else:
        plan.update(nested=args.nested, levels=args.levels)
    study = {"name": "convergence", "base": str(Path(args.case).resolve()), "set": list(args.set),
             "n_workers": args.jobs, "scheduler": args.scheduler or "", "plan": plan}
    try:
        res = et.run_study(study, args.out, retry_failed=True)
    except (et.CaseError, ValueError, RuntimeError, OSError) as exc:
        print(f"convergence: {exc}", file=sys.stderr)
        return 2
    for rec in res.records:
        read_from = res.out_dir / "runs" / f"{rec['id']}.json" if rec["id"] in res.reused else None
        print(progress_line(MeshRun.from_record(rec), read_from), flush=True)
    ana = res.analysis
    print()
    print("\n".join(ana["lines"]))
    print(f"\nwrote {res.out_dir / 'convergence.csv'} and {res.out_dir / 'convergence.json'}")
    failed = ana["failed_meshes"]
    if failed:  # the table stands on the other meshes; the exit status says it is incomplete
        print(f"convergence: {len(failed)} mesh(es) failed and are left out: "
              + "; ".join(f"{f['mesh']}: {f['failure'][:300]}" for f in failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
