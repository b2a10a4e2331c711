"""Read a run folder into one record for the figures, the report and the VTK export.

Every file but ``result.json`` is optional; what is missing leaves its field ``None``
and the report says what run option would produce it.
"""

from __future__ import annotations

import re

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

VERTEBRAE = [f"T{i}" for i in range(1, 13)] + [f"L{i}" for i in range(1, 6)]


@dataclass
class RunData:
    """The files of one run folder.

    path        : the folder
    result      : result.json
    features    : features.npz arrays (z_rest, z_loaded (n, 3) [m], bone (n,)) or None
    sensitivity : sensitivity.npz arrays or None
    geometry    : geometry.npz arrays (see :mod:`.geometry`) or None
    skin_forces : skin_forces.npz (points (k, 3) [m], forces (k, 3) [N]) or None
    contact_pairs : contact_pairs.npz (a contact run's pairs: node_ids, normal_force_N, area_m2, ...) or None
    tolerances  : rows of tolerances.csv ({'param', 'max_5mm_pct', 'rmse_5mm_pct'}) or None
    validation  : rows of validation.csv ({'param', 'step', 'max_rel_error', 'per_vertebra'}) or None
    case_toml   : text of case.resolved.toml or ""
    brace       : {'rest': trimesh, 'loaded': trimesh} from brace_rest.ply / brace_loaded.ply, or {}
    title       : the label to show instead of the case and folder names ('' : those)
    """

    path: Path
    result: dict[str, Any]
    features: dict[str, np.ndarray] | None = None
    sensitivity: dict[str, np.ndarray] | None = None
    geometry: dict[str, np.ndarray] | None = None
    skin_forces: dict[str, np.ndarray] | None = None
    contact_pairs: dict[str, np.ndarray] | None = None
    tolerances: list[dict[str, Any]] | None = None
    validation: list[dict[str, Any]] | None = None
    case_toml: str = ""
    brace: dict[str, Any] = field(default_factory=dict)
    title: str = ""

    @property
    def name(self) -> str:
        return self.result.get("case") or self.path.name

    @property
    def label(self) -> str:
        """A short label: the case name, and the folder when it differs (or the ``title``)."""
        if self.title:
            return self.title
        folder = self.path.name
        m = re.fullmatch(r"\.(.+)\.partial-\d+", folder)  # a run still in its staging folder
        folder = m.group(1) if m else folder
        return self.name if self.name == folder else f"{self.name} ({folder})"


def _npz(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc


def _csv(path: Path, floats: tuple[str, ...]) -> list[dict[str, Any]] | None:
    if not path.is_file():
        return None
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for i, row in enumerate(rows, start=2):
        rec: dict[str, Any] = {}
        for k, v in row.items():
            if k is None:
                raise ValueError(f"{path}, line {i}: more values than columns")
            if k in floats or k.startswith("rel_error_"):
                try:
                    rec[k] = float(v)
                except (TypeError, ValueError):
                    raise ValueError(f"{path}, line {i}, column {k!r}: expected a number, got {v!r}") from None
            else:
                rec[k] = v
        out.append(rec)
    return out


def read_run(directory: str | Path) -> RunData:
    """Read a run folder; a folder without ``result.json`` is an error naming it."""
    d = Path(directory)
    rfile = d / "result.json"
    if not rfile.is_file():
        raise FileNotFoundError(f"{d} holds no result.json (not a run folder, or the run failed)")
    try:
        result = json.loads(rfile.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{rfile}: not valid JSON ({exc})") from exc
    run = RunData(path=d, result=result)
    run.features = _npz(d / "features.npz")
    run.sensitivity = _npz(d / "sensitivity.npz")
    run.geometry = _npz(d / "geometry.npz")
    run.skin_forces = _npz(d / "skin_forces.npz")
    run.contact_pairs = _npz(d / "contact_pairs.npz")
    run.tolerances = _csv(d / "tolerances.csv", ("max_5mm_pct", "rmse_5mm_pct"))
    val = _csv(d / "validation.csv", ("step", "max_rel_error"))
    if val is not None:
        for r in val:
            r["per_vertebra"] = {k[len("rel_error_"):]: r.pop(k) for k in list(r) if k.startswith("rel_error_")}
    run.validation = val
    case = d / "case.resolved.toml"
    run.case_toml = case.read_text() if case.is_file() else ""
    for stage in ("rest", "loaded"):
        f = d / f"brace_{stage}.ply"
        if f.is_file():
            import trimesh

            try:
                run.brace[stage] = trimesh.load(f, force="mesh", process=False)
            except Exception as exc:  # trimesh raises many kinds for a bad file
                raise ValueError(f"{f}: cannot read the brace surface ({exc})") from exc
    return run


def loaded_bone_vertices(geo: dict[str, np.ndarray]) -> np.ndarray:
    """(nv, 3) bone surface vertices at equilibrium [m]."""
    b = geo["bone_vertex_bone"]
    X = geo["bone_vertices"] - geo["com_rest"][b]
    return geo["position"][b] + np.einsum("nij,nj->ni", geo["rotation"][b], X)


def vertebra_displacement_mm(run: RunData) -> dict[str, float]:
    """Per-bone RMS corner displacement [mm] of T1..L5 and the pelvis (result.json)."""
    return dict(run.result.get("spine", {}).get("vertebra_rms_corner_displacement_mm", {}))
