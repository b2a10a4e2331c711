"""The carved tissue mesher (exutorso/geometry/carve.py) on the shipped scoliosis subject, against
the embedded mesher of the shipped cases (see benchmarks/README.md, "Carved meshes").

    .venv/bin/python benchmarks/carve.py                       # tiers coarse and default
    .venv/bin/python benchmarks/carve.py --tiers default --scales 0.9 1.0 1.1

For each tier and scale: the time to make the mesh on a cache miss (by step) and to load it on a
hit, tets and nodes, the smallest dihedral angle and the tets below 10 deg, the dihedral histogram,
each bone surface's triangles and volume ratio, and how much of each bone kind's volume the tissue
covers (points sampled inside the subject's bones, tested against the mesh's tissue region,
exutorso.geometry.carve.tissue_cover; 0 is carved out). The embedded mesh of the shipped cases
(tissue.n_tets = 20000) is measured the same way. Nothing is asserted; the JSON goes to
benchmarks/results/carve.json (--out to change).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from exutorso.geometry import carve  # noqa: E402
from exutorso.geometry import mesh as meshing  # noqa: E402
from exutorso.geometry.anatomy import generate  # noqa: E402
from exutorso.geometry import mesh_cache  # noqa: E402
from exutorso.geometry.mesh_cache import carved_mesh_cached  # noqa: E402
from exutorso.geometry.surface import _UnionInsideTest  # noqa: E402


def cover_by_kind(mesh, subject, per_bone: int = 4000, seed: int = 0) -> dict[str, float]:
    """Share of each bone kind's volume inside the mesh's tissue (volume-weighted over the bones)."""
    rng = np.random.default_rng(seed)
    acc: dict[str, list[float]] = {}
    for b in subject.bones:
        lo, hi = b.mesh.vertices.min(axis=0), b.mesh.vertices.max(axis=0)
        test = _UnionInsideTest(carve._pieces(b.mesh))
        pts = np.zeros((0, 3))
        while len(pts) < per_bone:
            x = rng.uniform(lo, hi, (4 * per_bone, 3))
            pts = np.vstack([pts, x[test(x)]])
        pts = pts[:per_bone]
        frac = float(carve.tissue_cover(mesh, pts).mean())
        vol = float(np.prod(hi - lo)) * float(test(rng.uniform(lo, hi, (20000, 3))).mean())
        acc.setdefault(b.kind, [0.0, 0.0])
        acc[b.kind][0] += frac * vol
        acc[b.kind][1] += vol
    return {k: round(v[0] / v[1], 4) for k, v in acc.items()}


def describe(mesh, subject, extra: dict) -> dict:
    q = mesh.quality
    row = dict(extra, n_tets=int(mesh.n_tets), n_nodes=int(mesh.n_nodes),
               min_dihedral_deg=round(float(q["min_dihedral_deg"]), 3),
               median_radius_ratio=round(float(q["median_radius_ratio"]), 3),
               n_tets_below_10deg=int(q.get("n_tets_below_min_dihedral",
                                            int(np.sum(meshing._dihedral_angles(mesh.nodes, mesh.tets).min(axis=1) < 10)))),
               tissue_cover_by_kind=cover_by_kind(mesh, subject))
    if "dihedral_histogram" in q:
        row["dihedral_histogram"] = q["dihedral_histogram"]
    if "bone_surfaces" in q:
        bs = q["bone_surfaces"]
        kinds = {b.name: b.kind for b in subject.bones}
        row["bone_triangles_by_kind"] = {k: sum(v["n_triangles"] for n, v in bs.items() if kinds[n] == k)
                                         for k in sorted(set(kinds.values()))}
        ratios = [v["volume_ratio"] for v in bs.values() if v["volume_ratio"] is not None]
        row["bone_volume_ratio_range"] = [min(ratios), max(ratios)]
        row["n_slivers_peeled"] = q.get("n_slivers_peeled")
        # the size each bone kind's surfaces were remeshed to (a rib's is capped at its thickness)
        sz = {k: [1e3 * v["size_m"] for n, v in bs.items() if kinds[n] == k and v.get("size_m") is not None]
              for k in sorted(set(kinds.values()))}
        row["bone_size_mm_by_kind"] = {k: [round(min(v), 3), round(max(v), 3)] for k, v in sz.items() if v}
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiers", nargs="+", default=["coarse", "default"])
    ap.add_argument("--scales", nargs="+", type=float, default=[1.0])
    ap.add_argument("--no-embedded", action="store_true", help="skip the embedded mesh")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "carve.json"))
    ap.add_argument("--cache", default=None, metavar="DIR",
                    help="use this mesh cache folder instead of a fresh one: a mesh already in it is read "
                         "(its row says miss: false and has no miss time), e.g. the meshes of a convergence study")
    a = ap.parse_args(argv)
    subject = generate("scoliosis")
    skin = meshing.synthetic_skin(subject)
    rows = []
    if not a.no_embedded:
        t0 = time.perf_counter()
        _, em = meshing.mesh_subject(subject, n_tets=20000, skin=skin)
        rows.append(describe(em, subject, {"mesher": "embedded", "n_tets_requested": 20000,
                                           "make_s": round(time.perf_counter() - t0, 2)}))
        print(json.dumps(rows[-1]), flush=True)
    for tier in a.tiers:
        for sc in a.scales:
            sizes = carve.SIZE_TIERS[tier].scaled(sc)
            with tempfile.TemporaryDirectory() as d:
                os.environ["EXUTORSO_MESH_CACHE"] = a.cache or d
                try:
                    mesh, _, first = carved_mesh_cached(skin, subject, sizes)
                    _, _, hit = carved_mesh_cached(skin, subject, sizes)
                except carve.CarveError as exc:
                    rows.append({"mesher": "carved", "tier": tier, "scale": sc, "failed": str(exc)})
                    print(json.dumps(rows[-1]), flush=True)
                    continue
            missed = first.get("make_s") is not None
            rows.append(describe(mesh, subject, {
                "mesher": "carved", "tier": tier, "scale": sc, "miss": missed,
                "make_s": round(first["make_s"], 2) if missed else None,
                "load_s": round(hit["load_s"], 3), "steps_s": {k: round(v, 2) for k, v in mesh.quality["time_s"].items()}}))
            print(json.dumps(rows[-1]), flush=True)
    out = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
           "libraries": mesh_cache.library_versions(), "rows": rows,
           "command": "python benchmarks/carve.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
