"""The tissue mesher of exutorso (exutorso.geometry.mesh.tetrahedralize: Delaunay, ODT smoothing, repair)
against library meshers on the scoliosis subject's torso (see benchmarks/README.md, "Meshers").

    .venv/bin/python benchmarks/meshers.py --sizes 1000 20000 100000
    .venv/bin/python benchmarks/meshers.py --sizes 20000 --meshers exutorso gmsh_hxt

Meshers (each in a fresh subprocess, with a time limit; a missing package is reported, not fatal):

* ``exutorso``: the hand-written mesher, as ``et.build`` calls it;
* ``gmsh_delaunay``, ``gmsh_hxt``: gmsh (PyPI ``gmsh``, GPL-2.0-or-later) with the skin as a
  discrete surface and every bone sample embedded as a mesh point of the volume (the bone-embedded
  nodes), ``Mesh.Algorithm3D`` 1 (Delaunay) or 10 (HXT), gmsh's tetrahedral optimiser on; the bone
  cavities by the same rule as exutorso's (a tet with all nodes on one bone, or its centroid inside
  a bone, is no tissue);
* ``ftetwild``: fTetWild through PyPI ``pytetwild`` (MPL-2.0) on the skin and the inverted bone
  surfaces (the cavities by its winding-number filter); nodes within 0.1 h of a bone surface are
  attached to it (fTetWild cannot insert given points).

Columns: time, tets, min / median radius ratio (3 r_in / R_circ), min / max dihedral angle, the
share of bone samples that became nodes, free nodes inside bones, and a failure message.
Nothing is asserted; the JSON goes to benchmarks/results/meshers.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "scoliosis_pads.toml"
MESHERS = ("exutorso", "gmsh_delaunay", "gmsh_hxt", "ftetwild")


def _subject(n_tets: int):
    sys.path.insert(0, str(ROOT))
    import exutorso as et
    from exutorso import registry
    from exutorso.geometry import mesh as M

    case = et.load_case(str(CASE), overrides=[f"tissue.n_tets={n_tets}"])
    src = registry.create("subject", case.data["subject"]["source"], case.data["subject"]["options"], str(CASE))
    subject = src.build(case.base_dir)
    skin = M.synthetic_skin(subject)
    h = M.edge_for_tets(float(skin.volume), n_tets)
    bp, bi = M.sample_bones(subject, h)
    return M, subject, skin, h, bp, bi


def _cavities(M, subject, nodes, tets, bone):
    """exutorso's tissue rule: drop tets with all nodes on one bone or the centroid inside a bone;
    orient the rest; count free nodes inside bones."""
    b4 = bone[tets]
    same = (b4[:, 0] >= 0) & np.all(b4 == b4[:, :1], axis=1)
    cent = nodes[tets].mean(axis=1)
    inside = np.zeros(len(tets), dtype=bool)
    testers = [M._InsideTest(b.mesh.vertices, b.mesh.faces) for b in subject.bones]
    for t in testers:
        inside |= t(cent)
    tets = tets[~same & ~inside].copy()
    a, b, c, d = (nodes[tets[:, k]] for k in range(4))
    neg = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    used = np.unique(tets)
    free = used[bone[used] < 0]
    n_in = sum(int(t(nodes[free]).sum()) for t in testers)
    return tets, used, n_in


def run_one(mesher: str, n_tets: int) -> dict:
    M, subject, skin, h, bp, bi = _subject(n_tets)
    out: dict = {"mesher": mesher, "n_tets_requested": n_tets, "h_m": h, "bone_samples": int(len(bp)),
                 "loadavg_start": os.getloadavg()}
    t0 = time.perf_counter()
    if mesher == "exutorso":
        tm = M.tetrahedralize(skin, bp, bi, target_edge=h, bone_meshes=[b.mesh for b in subject.bones])
        nodes, tets, bone = tm.nodes, tm.tets, tm.bone
        used, n_in = np.unique(tets), 0
    elif mesher.startswith("gmsh"):
        import gmsh

        gmsh.initialize()
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.NumThreads", 2)
            s = gmsh.model.addDiscreteEntity(2)
            gmsh.model.mesh.addNodes(2, s, np.arange(1, len(skin.vertices) + 1), skin.vertices.ravel())
            gmsh.model.mesh.addElementsByType(s, 2, [], (skin.faces + 1).ravel())
            vol = gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop([s])])
            ptags = [gmsh.model.geo.addPoint(*p, h) for p in bp]
            gmsh.model.geo.synchronize()
            gmsh.model.mesh.embed(0, ptags, 3, vol)
            gmsh.option.setNumber("Mesh.MeshSizeMax", h)
            gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
            gmsh.option.setNumber("Mesh.Algorithm3D", 10 if mesher == "gmsh_hxt" else 1)
            gmsh.option.setNumber("Mesh.Optimize", 1)
            gmsh.model.mesh.generate(3)
            tags, xyz, _ = gmsh.model.mesh.getNodes()
            _, conn = gmsh.model.mesh.getElementsByType(4)
            pnode = [gmsh.model.mesh.getNodes(0, p)[0] for p in ptags]
        finally:
            gmsh.finalize()
        idx = np.zeros(int(tags.max()) + 1, dtype=np.int64)
        idx[tags.astype(np.int64)] = np.arange(len(tags))
        nodes = xyz.reshape(-1, 3)
        tets = idx[conn.astype(np.int64).reshape(-1, 4)]
        bone = np.full(len(nodes), -1)
        for k, pn in enumerate(pnode):
            if len(pn):
                bone[idx[int(pn[0])]] = bi[k]
        tets, used, n_in = _cavities(M, subject, nodes, tets, bone)
    elif mesher == "ftetwild":
        import importlib.util

        spec = importlib.util.find_spec("pytetwild")
        if spec is None:
            raise ImportError("pytetwild not installed")
        so = next(Path(spec.submodule_search_locations[0]).glob("PyfTetWildWrapper*.so"))
        ls = importlib.util.spec_from_file_location("PyfTetWildWrapper", so)
        W = importlib.util.module_from_spec(ls)
        ls.loader.exec_module(W)  # the wrapper's package imports pyvista; its extension does not
        import trimesh

        parts = [skin] + [trimesh.Trimesh(b.mesh.vertices, b.mesh.faces[:, ::-1], process=False) for b in subject.bones]
        allm = trimesh.util.concatenate(parts)
        nodes, tets = W.tetrahedralize_mesh(np.asarray(allm.vertices, float), np.asarray(allm.faces, np.uint32),
                                            True, False, 0.0, h, 1e-3, 10.0, False, 2, 80, 6, True, False, False,
                                            np.zeros((0, 3)), np.zeros((0, 4), np.int32), np.zeros(0))
        nodes, tets = np.asarray(nodes, float), np.asarray(tets, np.int64)
        from scipy.spatial import cKDTree

        bone = np.full(len(nodes), -1)
        best = np.full(len(nodes), np.inf)
        for k, b in enumerate(subject.bones):
            d, _ = cKDTree(M._dense_surface_sample(b.mesh, h / 6, seed=7)).query(nodes)
            sel = (d < 0.1 * h) & (d < best)
            bone[sel], best[sel] = k, d[sel]
        tets, used, n_in = _cavities(M, subject, nodes, tets, bone)
    else:
        raise ValueError(f"mesher {mesher!r}; valid: {MESHERS}")
    out["time_s"] = time.perf_counter() - t0
    q = M.mesh_quality(nodes, tets)
    rr = M._tet_geometry(nodes, tets)
    out.update({k: q[k] for k in ("n_tets", "n_nodes", "n_inverted", "n_degenerate", "min_radius_ratio",
                                  "median_radius_ratio", "min_dihedral_deg", "max_dihedral_deg") if k in q})
    out["bone_nodes"] = int((bone[used] >= 0).sum())
    out["free_nodes_inside_bones"] = int(n_in)
    out["loadavg_end"] = os.getloadavg()
    del rr
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 20000, 100000])
    ap.add_argument("--meshers", nargs="+", default=list(MESHERS), choices=MESHERS)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per mesher and size")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "meshers.json"))
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(run_one(args.worker[0], int(args.worker[1])), default=float))
        return 0
    rows = []
    for n in args.sizes:
        for m in args.meshers:
            print(f"[meshers] {m} n_tets={n} ...", file=sys.stderr, flush=True)
            try:
                p = subprocess.run([sys.executable, __file__, "--worker", m, str(n)], cwd=ROOT, capture_output=True,
                                   text=True, timeout=args.timeout)
                line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
                if p.returncode != 0 or not line:
                    err = (p.stderr or p.stdout).strip().splitlines()
                    rows.append({"mesher": m, "n_tets_requested": n,
                                 "failed": (err[-1] if err else f"exit code {p.returncode}")[-300:]
                                 + (f" (exit code {p.returncode})" if p.returncode < 0 else "")})
                else:
                    rows.append(json.loads(line[0][7:]))
            except subprocess.TimeoutExpired:
                rows.append({"mesher": m, "n_tets_requested": n, "failed": f"timeout after {args.timeout:.0f} s"})
    cols = [("mesher", "{}"), ("n_tets_requested", "{}"), ("time_s", "{:.1f}"), ("n_tets", "{}"),
            ("min_radius_ratio", "{:.3f}"), ("median_radius_ratio", "{:.3f}"), ("min_dihedral_deg", "{:.2f}"),
            ("max_dihedral_deg", "{:.1f}"), ("bone_nodes", "{}"), ("bone_samples", "{}"),
            ("free_nodes_inside_bones", "{}")]
    print(" | ".join(c for c, _ in cols) + " | failed")
    for r in rows:
        print(" | ".join(f.format(r[c]) if c in r else "-" for c, f in cols) + " | " + r.get("failed", ""))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "loadavg": os.getloadavg(), "argv": sys.argv[1:]}, indent=1,
                                         default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
