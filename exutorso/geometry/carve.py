"""The carved tissue mesh: the tissue is the volume inside the skin and outside the bones,
meshed by Netgen with the bone surfaces as internal boundaries (docs/theory.md, section
"The carved tissue mesh").

Pipeline (:func:`carved_mesh`), a module for each part:
    1. **Bone surfaces** (:mod:`~exutorso.geometry.carve_bones`, :func:`bone_surfaces`): one
       clean closed surface per bone, clear of every other bone by :data:`GAP_M`, contoured
       from its signed distance on a fixed grid and remeshed to the bone's size (isotropic
       remeshing, gpytoolbox; a rib's at most its thickness, a collapsed surface made again
       finer), then moved onto the level that keeps its volume and covers it.
    2. **Skin** (:mod:`~exutorso.geometry.carve_volume`, :func:`skin_surface`): remeshed by
       Netgen's surface mesher, finer in a band of vertebral levels.
    3. **Volume** (:func:`volume_mesh`): Netgen's volume mesher fills the region between the
       skin and the bone surfaces with the surface triangles as they are, its size
       restricted across narrow gaps between two boundaries.
    4. **Slivers**: a flat tet on one boundary is peeled off; the free nodes of any other
       are moved to raise its smallest dihedral angle.
    5. **TetMesh**: the nodes of each bone's surface move with that bone.

The size field, the gap between bones and the pipeline's version are
:mod:`~exutorso.geometry.carve_spec`; Netgen runs in processes of its own
(:mod:`~exutorso.geometry.carve_netgen`). This module runs the pipeline (:func:`carve`) in a
child process (:func:`carved_mesh`: ``python -m exutorso.geometry.carve``) and says what a
mesh depends on (:func:`cache_key`); the public names of the parts import from here.

Netgen works in millimetres here (its tolerances are absolute); the result is in metres.
Everything is deterministic for a given input and library version (:func:`cache_key`).
"""

from __future__ import annotations

import logging
import os
import tempfile
import time

import trimesh

from .carve_bones import (  # noqa: F401  (the names of the parts, importable from here)
    COVER_TARGET, REBUILD_PITCH_M, SMOOTH_SIGMA, VOLUME_EXCESS, VOLUME_TOLERANCE, BoneSurface, _pieces, bone_surfaces, grid_occupancy,
)
from .carve_spec import GAP_M, MESHER_VERSION, SIZE_TIERS, CarveError, MeshSizes  # noqa: F401
from .carve_volume import MIN_DIHEDRAL_DEG, level_heights, skin_surface, tissue_cover, volume_mesh  # noqa: F401

log = logging.getLogger(__name__)


def carved_mesh(skin: trimesh.Trimesh, subject, sizes: MeshSizes, *, gap: float = GAP_M):
    """:func:`carve` (``(TetMesh, bone surfaces)``) in a child process: Netgen aborts the process on some inputs it cannot
    mesh, and a child's death becomes a :class:`CarveError` that names the step it died in
    and quotes the end of its log, instead of taking the caller down."""
    import importlib.util
    import pickle
    import subprocess
    import sys

    sizes.check("tissue.size")
    missing = [pkg for mod, pkg in (("netgen", "netgen-mesher"), ("skimage", "scikit-image"), ("gpytoolbox", "gpytoolbox"))
               if importlib.util.find_spec(mod) is None]
    if missing:
        raise CarveError(f"the carved mesh (tissue.bones = 'carved') needs {' and '.join(missing)}: "
                         "pip install 'exutorso[carve]'")
    with tempfile.TemporaryDirectory(prefix="exutorso-carve-") as d:
        job, result, logfile = (os.path.join(d, n) for n in ("job.pkl", "result.pkl", "mesher.log"))
        with open(job, "wb") as f:
            pickle.dump((skin, subject, sizes, gap), f, protocol=pickle.HIGHEST_PROTOCOL)
        with open(logfile, "wb") as log_f:
            proc = subprocess.run([sys.executable, "-m", "exutorso.geometry.carve", job, result], stdout=log_f,
                                  stderr=subprocess.STDOUT, env=dict(os.environ, OMP_NUM_THREADS="1"))
        if proc.returncode == 0:
            with open(result, "rb") as f:
                return pickle.load(f)
        if proc.returncode == 3:  # the child's own CarveError or ValueError, pickled
            with open(result, "rb") as f:
                raise pickle.load(f)
        lines = open(logfile, errors="replace").read().splitlines()
        stages = [ln[7:] for ln in lines if ln.startswith("@stage ")]
        tail = [ln for ln in lines if ln.strip() and not ln.startswith("@stage ")][-4:]
        raise CarveError(f"{stages[-1] if stages else 'the carved mesher'}: the mesher process ended with code "
                         f"{proc.returncode} (Netgen aborted)" + (": " + " | ".join(tail) if tail else ""))


def _child(job: str, result: str) -> int:
    """The child's side of :func:`carved_mesh` (``python -m exutorso.geometry.carve JOB RESULT``)."""
    import pickle

    with open(job, "rb") as f:
        skin, subject, sizes, gap = pickle.load(f)
    try:
        from .surface import available_cores

        out, code = carve(skin, subject, sizes, gap=gap, workers=available_cores()), 0
    except (CarveError, ValueError) as exc:
        out, code = exc, 3
    with open(result, "wb") as f:
        pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
    return code


def carve(skin: trimesh.Trimesh, subject, sizes: MeshSizes, *, gap: float = GAP_M, workers: int = 1):
    """The carved tet mesh of ``subject`` inside ``skin`` (module docstring): ``(TetMesh [m],
    bone surfaces)``. Bone-surface nodes move with their bone (``bone``), ``quality`` holds
    :func:`~exutorso.geometry.tetmesh.mesh_quality`, the dihedral histogram (``dihedral_histogram``), each bone
    surface's triangles, volume ratio and time, and the timings."""
    sizes.check("tissue.size")
    t0 = time.perf_counter()
    surfaces = bone_surfaces(subject, sizes, gap=gap, workers=workers)
    t1 = time.perf_counter()
    Ps, Ts = skin_surface(skin, subject, sizes)
    t2 = time.perf_counter()
    mesh = volume_mesh(Ps, Ts, surfaces, sizes, skin_volume=float(skin.volume))
    mesh.quality["gap_m"] = gap
    mesh.quality["time_s"] = dict(bones=t1 - t0, skin=t2 - t1, volume=time.perf_counter() - t2,
                                  total=time.perf_counter() - t0)
    return mesh, surfaces


# ----------------------------------------------------------------------------------------------
# what a mesh depends on (the cache key)
# ----------------------------------------------------------------------------------------------


__all__ = ["MeshSizes", "SIZE_TIERS", "BoneSurface", "CarveError", "bone_surfaces", "skin_surface", "carved_mesh", "carve",
           "grid_occupancy", "tissue_cover",
           "level_heights", "GAP_M", "MIN_DIHEDRAL_DEG",
           "MESHER_VERSION"]


if __name__ == "__main__":  # the child of carved_mesh: run from the package, so that what it pickles
    import sys  # (a TetMesh, a CarveError) unpickles as exutorso's classes, not as __main__'s

    from exutorso.geometry import carve as _module

    sys.exit(_module._child(sys.argv[1], sys.argv[2]))
