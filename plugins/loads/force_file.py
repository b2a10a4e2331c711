"""A nodal force field read from a file.

The file (``path``, relative to the case file) is an ``.npz`` with ``points`` (n, 3)
and ``forces`` (n, 3), or a ``.csv`` with a header ``x,y,z,fx,fy,fz``; lengths in
``units`` (m or mm), forces in N. Each force goes to the skin node nearest to its point
(rest configuration); a point farther than ``max_distance_m`` from every skin node is an
error (nothing is dropped silently). A run with skin loads writes its own field as
``skin_forces.npz`` in this format, so a field can be carried to another run or
subject.

Sensitivity parameter: ``scale`` (``load.scale``), the magnitude ratio of the field (how
accurately must the measured force be known); the nodal forces are proportional to it, so
its exact derivative is the field as read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from exutorso.contracts import Configurable, Option
from exutorso.mechanics.loads import LinearInParameters, LoadContext, Loads


def read_force_field(path: Path, units: str = "m") -> tuple[np.ndarray, np.ndarray]:
    """``(points (n,3) [m], forces (n,3) [N])`` from an .npz or .csv file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"force_file: {path} does not exist")
    scale = {"m": 1.0, "mm": 1e-3}.get(units)
    if scale is None:
        raise ValueError(f"force_file: units = {units!r}; valid: 'm', 'mm'")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            for key in ("points", "forces"):
                if key not in z.files:
                    raise ValueError(f"force_file: {path} lacks the array {key!r} (has {z.files})")
            pts, frc = np.asarray(z["points"], float), np.asarray(z["forces"], float)
    elif path.suffix == ".csv":
        data = np.genfromtxt(path, delimiter=",", names=True)
        need = ("x", "y", "z", "fx", "fy", "fz")
        if data.dtype.names is None or any(n not in data.dtype.names for n in need):
            raise ValueError(f"force_file: {path} needs the header {','.join(need)}")
        data = np.atleast_1d(data)
        pts = np.column_stack([data[n] for n in need[:3]])
        frc = np.column_stack([data[n] for n in need[3:]])
    else:
        raise ValueError(f"force_file: {path}: unknown file type {path.suffix!r}; use .npz or .csv")
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape != frc.shape:
        raise ValueError(f"force_file: {path}: points {pts.shape} and forces {frc.shape} must both be (n, 3)")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(frc))):
        raise ValueError(f"force_file: {path} holds non-finite values")
    return pts * scale, frc


class ForceFile(LinearInParameters, Configurable):
    """A nodal force field read from a file (.npz or .csv), each force on the nearest skin node."""

    kind = "load"
    name = "force_file"
    version = "0.1.0"
    options = {
        "path": Option("", "the force field file (.npz with points and forces, or .csv with the header "
                       "x,y,z,fx,fy,fz), relative to the case file; required"),
        "units": Option("m", "length unit of the file's points", choices=("m", "mm")),
        "max_distance_m": Option(0.005, "largest distance of a point from the skin node it goes to", unit="m"),
        "scale": Option(1.0, "magnitude ratio of the field (every force times scale)", unit="-"),
    }
    parameters = {"scale": options["scale"].parameter(range=(0.0, 1e3))}
    parameter_attributes = {"scale": "scale"}

    def configure(self, path, units, max_distance_m, scale):
        if not path:
            raise ValueError("force_file: give the option 'path' (an .npz or .csv force field)")
        self.path, self.units, self.max_d, self.scale = path, units, float(max_distance_m), float(scale)

    def build(self, context: LoadContext) -> Loads:
        if context.skin is None:
            raise ValueError("force_file loads the skin: enable the soft tissue (tissue.enabled = true)")
        path = Path(context.base_dir) / self.path
        pts, frc = read_force_field(path, self.units)
        d, i = cKDTree(context.skin.points).query(pts)
        far = np.flatnonzero(d > self.max_d)
        if len(far):
            raise ValueError(f"force_file: {path}: {len(far)} point(s) lie farther than {self.max_d} m from the skin "
                             f"(first: row {far[0]}, {d[far[0]]:.4f} m); raise max_distance_m or check the units")
        node_force = np.zeros((context.n_nodes, 3))
        np.add.at(node_force, context.skin.node_ids[i], self.scale * frc)
        return Loads(node_force=node_force, info={"file": str(path), "n_points": int(len(pts)),
                                                  "max_snap_distance_m": float(d.max()) if len(d) else 0.0})
