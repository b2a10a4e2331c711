"""The study table (Parquet, one row per run) and the feature arrays (NetCDF).

``table.parquet`` (pyarrow): ``id``, ``index``, ``group`` (base, grid, sample,
tolerance, subject), ``status``, ``error``, the design's values of the run (its
parameters under their design names; ``mode``, ``point``, ``clipped`` for a tolerance
check; ``curve_type``, ``cobb_deg_target`` for a cohort), the outputs
(``max_vertebra_displacement_mm``, ``cobb_rest_deg``, ``cobb_loaded_deg``,
``correction_pct``, ``converged``, ``newton_iterations``, ...), with a base run the
feature change against its equilibrium (``dz_max_mm``: the largest corner displacement;
``dz_rmse_mm``: RMS over the corners; ``dz_vertebra_max_mm``: the largest per-bone RMS),
with sensitivities the uniform tolerances [%] and the top of the ranking, and timings
``time_<phase>_s``, the worker and whether it reused a model and warm-started.

``features.nc`` (xarray, NetCDF via scipy): ``z_rest``, ``z_loaded`` ``(run, corner,
xyz)`` [m] (NaN for failed runs), coordinates ``run`` (the ids), ``bone`` per corner.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..results import _atomic_write


def _scalar(v: Any) -> Any:
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, np.generic):
        return v.item()
    return json.dumps(v)


def nominal(records: list[dict[str, Any]]) -> np.ndarray | None:
    for r in records:
        if r.get("group") == "base" and r["status"] == "ok" and "arrays" in r:
            return r["arrays"]["z_loaded"]
    return None


def deviation(z: np.ndarray, z0: np.ndarray, bone: np.ndarray) -> dict[str, float]:
    """Feature change against a nominal equilibrium [mm]."""
    d = np.linalg.norm(z - z0, axis=1)
    per_bone = [np.sqrt(np.mean(d[bone == b] ** 2)) for b in dict.fromkeys(bone) if b != "pelvis"]
    return {"dz_max_mm": 1e3 * float(d.max()), "dz_rmse_mm": 1e3 * float(np.sqrt(np.mean(d**2))),
            "dz_vertebra_max_mm": 1e3 * float(max(per_bone))}


def rows(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    z0 = nominal(records)
    out = []
    for r in records:
        row: dict[str, Any] = {"id": r["id"], "index": r["index"], "group": r["group"], "status": r["status"],
                               "error": r.get("error", "")}
        row.update({k: _scalar(v) for k, v in r.get("values", {}).items()})
        row.update({k: _scalar(v) for k, v in r.get("outputs", {}).items()})
        if z0 is not None and "arrays" in r:
            row.update(deviation(r["arrays"]["z_loaded"], z0, r["arrays"]["bone"]))
        s = r.get("sensitivity")
        if s:
            row["uniform_tolerance_max_pct"] = 100 * s["tolerance"]["uniform_max"]
            row["uniform_tolerance_rmse_pct"] = 100 * s["tolerance"]["uniform_rmse"]
            row["ranking_top5"] = ",".join(s["ranking"][:5])
        row.update({f"time_{k}_s": float(v) for k, v in r.get("timings_s", {}).items()})
        row["worker"] = r.get("worker", "")
        row["model_reused"] = r.get("model_reused")
        row["warm_start"] = r.get("warm_start")
        row["warm_start_failed"] = bool(r.get("warm_start_failed", False))  # then solved from rest
        out.append(row)
    return out


def write(out: Path, study, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Write ``table.parquet`` and ``features.nc``; the rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rs = rows(records)
    cols = list(dict.fromkeys(k for r in rs for k in r))
    table = pa.Table.from_pylist([{c: r.get(c) for c in cols} for r in rs])
    table = table.replace_schema_metadata({"exutorso.study": json.dumps({"name": study.data["name"],
                                                                         "kind": study.plan["kind"]})})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    _atomic_write(out / "table.parquet", sink.getvalue().to_pybytes())
    _write_features(out / "features.nc", records)
    return rs


def _write_features(path: Path, records: list[dict[str, Any]]) -> None:
    import xarray as xr

    ok = [r for r in records if "arrays" in r]
    if not ok:
        return
    bone = ok[0]["arrays"]["bone"]
    nc = len(bone)
    zr = np.full((len(records), nc, 3), np.nan)
    zl = np.full((len(records), nc, 3), np.nan)
    for i, r in enumerate(records):
        if "arrays" in r and len(r["arrays"]["bone"]) == nc:
            zr[i], zl[i] = r["arrays"]["z_rest"], r["arrays"]["z_loaded"]
    ds = xr.Dataset(
        {"z_rest": (("run", "corner", "xyz"), zr, {"units": "m"}),
         "z_loaded": (("run", "corner", "xyz"), zl, {"units": "m"})},
        coords={"run": [r["id"] for r in records], "bone": ("corner", bone.astype(str)), "xyz": ["x", "y", "z"],
                "status": ("run", [r["status"] for r in records])},
    )
    _atomic_write(path, bytes(ds.to_netcdf(engine="scipy")))


def read_table(out_dir: str | Path):
    """The study table as a pandas DataFrame."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out_dir) / "table.parquet").to_pandas()
