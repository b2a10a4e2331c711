"""The carved tissue mesh: the tissue is the volume inside the skin and outside the bones,
meshed by Netgen with the bone surfaces as internal boundaries (docs/theory.md, section
"The carved tissue mesh").

Pipeline (:func:`carved_mesh`)
    1. **Bone surfaces** (:func:`bone_surfaces`): one clean closed surface per bone,
       clear of every other bone by :data:`GAP_M`, whatever the bone's mesh was (the
       synthetic bones are overlapping closed pieces; L4/L5 and T12/L1 touch). The union of
       its pieces is sampled on a grid of :data:`REBUILD_PITCH_M` (one ray per grid column,
       :func:`grid_occupancy`), turned into a signed distance (Euclidean distance
       transform), smoothed by a Gaussian of :data:`SMOOTH_SIGMA` grid steps (by kind), separated
       from the other bones by the gap (``psi = max(phi, (phi - phi_other + gap) / 2)``: a
       point belongs to the bone only where it is nearer to it than to any other bone by
       the gap), contoured at the level that keeps the separated union's volume (marching
       cubes, scikit-image), Taubin-smoothed, and remeshed at the bone's size by Netgen's
       surface mesher; if the remeshed surface lost more than :data:`VOLUME_TOLERANCE` of
       the volume (its flat triangles cut the corners of the curved surface), it is
       contoured once more, further out by the deficit over the area, and remeshed. The
       grid and the smoothing do not depend on the mesh sizes: a refinement family meshes
       one geometry.
    2. **Skin**: remeshed by Netgen's surface mesher at ``skin_m``, at ``band_skin_m``
       between the vertebral levels ``band_levels`` (a band fixed by the anatomy, not by a
       brace, so that every brace design of a subject meshes the same).
    3. **Volume**: Netgen's Delaunay and advancing-front volume mesher fills the region
       between the skin (domain 1 inside) and the bone surfaces (domain 1 outside) with
       the surface triangles as they are, sizes graded from the surfaces to ``global_m``
       (``grading``), then optimised (``optsteps3d``).
    4. **Boundary slivers**: a tet below :data:`MIN_DIHEDRAL_DEG` with a face on one
       boundary (the skin or one bone) whose nodes lie on that boundary too, or all but
       one, is peeled off; the cavity or the skin then follows its other faces (a change of
       the boundary by that tet's volume), and its free node joins the boundary.
    5. **TetMesh**: the nodes of each bone's surface move with that bone; the skin faces
       are the outward boundary triangles on the skin.

Netgen works in millimetres here (its tolerances are absolute); the result is in metres.
Everything is deterministic for a given input and library version (:func:`cache_key`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import trimesh

log = logging.getLogger(__name__)

MESHER_VERSION = "3"
"""Version of this pipeline; part of the cache key (bump on any change of its output)."""
REBUILD_PITCH_M = 0.001
"""Grid step of a rebuilt bone's signed distance [m]; fixed, so that a bone's rebuilt shape
does not depend on the mesh sizes (a refinement family meshes one geometry)."""
SMOOTH_SIGMA = {"rib": 1.0, "default": 2.0}
"""Gaussian smoothing of a rebuilt bone's signed distance, in grid steps, by bone kind. One
step left wrinkles of a grid step on the marching-cubes surface that Netgen's surface mesher
resolved: the rebuilt T10 took 2,766 triangles at 8 mm against 1,006 with two steps. The
ribs (a 5 x 10 mm section) keep one step: two rounded them off their section."""
CONTOUR_STEP = 2
"""Marching cubes samples the smoothed distance every this many grid steps: smoothed over two
steps, it changes little between them, and Netgen's surface mesher takes about as long as its
input has triangles (the rebuilt sternum: 20 s from 130k triangles at one step). Where Netgen
aborts on that contour, the full grid's is taken."""
GAP_M = 0.002
"""Least clearance between two bone surfaces [m] after rebuilding (the synthetic L4/L5 and
T12/L1 touch, every other pair of bones is at least 2.4 mm apart)."""
MIN_DIHEDRAL_DEG = 10.0
"""The quality target: no tet's dihedral angle below this, after Netgen's optimisation and
the sliver peel."""
FALLBACK_SIZES = (0.85, 0.7)
"""Where Netgen's surface mesher aborts on a bone's contour (it does so on a few inputs, e.g.
the rebuilt rib_L11 at 4 mm) or its mesh crosses itself, the bone is meshed again at these
fractions of its size."""
CLOSE_SIZE_GAPS = 1.5
"""A bone's surface is meshed at this many gaps where it is nearer than its size to another
bone (the pair that touched is then :data:`GAP_M` apart, filled by tets of about that size)."""
VOLUME_TOLERANCE = 0.01
"""A bone's remeshed surface may enclose this much less or more than its volume (relative)
before it is contoured again further out or in."""
MAX_CONTOURS = 3
"""At most this many contours of a bone are remeshed in search of its volume."""

#: Netgen STL parameters of the surface meshes: no extra refinement by the distance to
#: chart boundaries (on the rebuilt sternum at 4 mm it doubled the triangles, 22,590 against
#: 12,016). Switching off the refinement at short feature lines as well (``linelengthfac =
#: None``) made Netgen abort on the rebuilt sternum.
_STL_KW = dict(chartdistfac=None)


class CarveError(RuntimeError):
    """The carved mesher cannot mesh this geometry; the message names the bone or surface
    and what failed. A ``RuntimeError``, as the embedded mesher's ``MeshingError``."""


@dataclass(frozen=True)
class MeshSizes:
    """The size field of a carved mesh [m]: target edge lengths on each surface kind and in
    the bulk, and how fast sizes grade (Netgen's ``grading``, 0-1, larger: faster)."""

    global_m: float = 0.023
    skin_m: float = 0.018
    band_skin_m: float = 0.012
    band_levels: tuple[float, float] = (2.0, 20.0)
    rib_m: float = 0.004
    vertebra_m: float = 0.005
    sternum_m: float = 0.004
    pelvis_m: float = 0.008
    grading: float = 0.4
    optsteps3d: int = 5

    def scaled(self, s: float) -> "MeshSizes":
        """Every length times ``s`` (the grading and band kept)."""
        return replace(self, **{k: getattr(self, k) * s for k in _LENGTHS})

    def of_kind(self, kind: str) -> float:
        return float(getattr(self, f"{kind}_m"))

    def check(self, where: str) -> None:
        for k in _LENGTHS:
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and 5e-4 <= v <= 0.2):
                raise ValueError(f"{where}: {k} = {v!r}; valid: a length from 0.0005 to 0.2 m")
        if not 0.05 <= self.grading <= 1.0:
            raise ValueError(f"{where}: grading = {self.grading!r}; valid: 0.05-1 (Netgen's mesh grading)")
        lo, hi = self.band_levels
        if not -2.0 <= lo < hi <= 22.0:
            raise ValueError(f"{where}: band_levels = {list(self.band_levels)!r}; valid: [top, bottom] vertebral "
                             "levels (1 = T1 ... 17 = L5) with top < bottom")


_LENGTHS = ("global_m", "skin_m", "band_skin_m", "rib_m", "vertebra_m", "sternum_m", "pelvis_m")

#: Named size tiers (``tissue.size``). ``default``: the shipped cases; ``coarse``: tests and
#: quick looks (the vertebrae, sternum and pelvis carved, the ribs at 8 mm only partly);
#: ``fine``: every size halved but the bulk's.
SIZE_TIERS: dict[str, MeshSizes] = {
    "default": MeshSizes(),
    "coarse": MeshSizes(global_m=0.03, skin_m=0.025, band_skin_m=0.02, rib_m=0.008, vertebra_m=0.008,
                        sternum_m=0.004, pelvis_m=0.012, grading=0.5),
    "fine": MeshSizes(global_m=0.02, skin_m=0.012, band_skin_m=0.008, rib_m=0.0025, vertebra_m=0.003,
                      sternum_m=0.0025, pelvis_m=0.005),
}


# ----------------------------------------------------------------------------------------------
# Netgen, in processes of its own
# ----------------------------------------------------------------------------------------------


def _stage(what: str) -> None:
    """Say in the mesher's log which step runs (the parent quotes it if the child dies)."""
    print(f"@stage {what}", flush=True)


@contextlib.contextmanager
def _step(what: str):
    """A step that calls Netgen: logged first, and any error it raises becomes a
    :class:`CarveError` naming ``what``."""
    _stage(what)
    try:
        yield
    except CarveError:
        raise
    except Exception as exc:
        raise CarveError(f"{what}: Netgen failed ({type(exc).__name__}: {exc})") from None


def _netgen():
    import netgen.meshing as nm

    nm.SetMessageImportance(0)
    return nm


class _NetgenAborted(CarveError):
    """Netgen's surface mesher aborted the process it ran in (a forked one)."""


def _surface_mesh(V_mm: np.ndarray, F: np.ndarray, h_mm: float, what: str,
                  restrict: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Netgen's surface mesh of the closed surface ``(V_mm, F)`` (outward) at size ``h_mm``
    (smaller at the ``restrict`` points): ``(points (n, 3) mm, triangles (f, 3), outward)``.
    Netgen runs in a forked process: on some inputs its STL mesher aborts the process
    ("GetChartNr(-1) not possible"), which here raises :class:`_NetgenAborted`, so that the
    caller can try another contour."""
    import multiprocessing
    import pickle

    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)

    def run():
        try:
            out = _surface_mesh_here(V_mm, F, h_mm, what, restrict)
        except Exception as exc:  # a Netgen exception: sent back, raised in the parent
            out = CarveError(str(exc)) if not isinstance(exc, CarveError) else exc
        send.send_bytes(pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL))
        send.close()
        os._exit(0)

    proc = ctx.Process(target=run)
    proc.start()
    send.close()
    try:
        data = recv.recv_bytes()
    except EOFError:
        data = None
    proc.join()
    if data is None:
        raise _NetgenAborted(f"{what}: Netgen aborted (exit code {proc.exitcode})")
    out = pickle.loads(data)
    if isinstance(out, Exception):
        raise out
    return out


def _surface_mesh_here(V_mm, F, h_mm, what, restrict):
    nm = _netgen()
    from netgen.stl import STLGeometry

    with tempfile.TemporaryDirectory() as d, _step(what):
        fn = os.path.join(d, "surface.stl")
        trimesh.Trimesh(V_mm, F, process=False).export(fn)
        geo = STLGeometry(fn)
        mp = nm.MeshingParameters(maxh=float(h_mm), grading=0.3, perfstepsend=nm.MeshingStep.MESHSURFACE)
        if restrict is not None:
            pts, hr = restrict
            for x in pts:
                mp.RestrictH(x=float(x[0]), y=float(x[1]), z=float(x[2]), h=float(hr))
        m = geo.GenerateMesh(mp, **_STL_KW)
        P = np.array(m.Coordinates(), dtype=float)
        T = np.array([[v.nr - 1 for v in e.vertices] for e in m.Elements2D()], dtype=np.int64)
    used = np.unique(T)
    remap = np.full(len(P), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    P, T = P[used], remap[T]
    s = trimesh.Trimesh(P, T, process=False)
    if not s.is_watertight:
        raise CarveError(f"{what}: Netgen's surface mesh is not closed")
    if s.volume < 0:
        T = T[:, ::-1]
    return P, T


# ----------------------------------------------------------------------------------------------
# 1. bone surfaces
# ----------------------------------------------------------------------------------------------


@dataclass
class BoneSurface:
    """The surface of one bone as the mesher takes it [m] (module docstring, step 1)."""

    index: int
    name: str
    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    volume_ratio: float  # volume of this surface / volume of the bone's gap-separated union
    time_s: float = 0.0
    passes: int = 1  # surface meshes made (a second one further out if the first lost volume)
    size_m: float = float("nan")  # the surface mesh's size (smaller than asked where Netgen aborted)


def grid_occupancy(meshes, lo: np.ndarray, shape: tuple[int, int, int], p: float) -> np.ndarray:
    """Which points of the grid ``lo + p * (i, j, k)`` lie inside any of the closed surfaces
    ``meshes`` (they may overlap): one ray per grid column along z, whose crossings with a
    surface's triangles flip the inside state of every grid point above them; the parity
    is taken per surface and the surfaces united. Exact for closed surfaces up to points
    on a surface (the column positions carry a tiny irrational offset so that no ray runs
    through an edge or vertex)."""
    nx, ny, nz = shape
    occ = np.zeros(shape, dtype=bool)
    eps = p * np.array([3.14159265e-7, 2.71828183e-7])
    for m in meshes:
        tri = np.asarray(m.vertices, dtype=float)[np.asarray(m.faces, dtype=np.int64)]
        xy = (tri[:, :, :2] - lo[:2] - eps) / p  # column coordinates, shifted by -eps
        i0 = np.clip(np.ceil(xy[:, :, 0].min(axis=1)), 0, nx).astype(np.int64)
        i1 = np.clip(np.floor(xy[:, :, 0].max(axis=1)), -1, nx - 1).astype(np.int64)
        j0 = np.clip(np.ceil(xy[:, :, 1].min(axis=1)), 0, ny).astype(np.int64)
        j1 = np.clip(np.floor(xy[:, :, 1].max(axis=1)), -1, ny - 1).astype(np.int64)
        wi, wj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
        cnt = wi * wj
        t = np.repeat(np.arange(len(tri)), cnt)
        k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ci, cj = i0[t] + k % np.maximum(wi[t], 1), j0[t] + k // np.maximum(wi[t], 1)
        q = np.stack([ci, cj], axis=1).astype(float)
        a, b, c = xy[t, 0], xy[t, 1], xy[t, 2]
        d = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        w0 = (c[:, 0] - b[:, 0]) * (q[:, 1] - b[:, 1]) - (c[:, 1] - b[:, 1]) * (q[:, 0] - b[:, 0])
        w1 = (a[:, 0] - c[:, 0]) * (q[:, 1] - c[:, 1]) - (a[:, 1] - c[:, 1]) * (q[:, 0] - c[:, 0])
        w2 = (b[:, 0] - a[:, 0]) * (q[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (q[:, 0] - a[:, 0])
        sg = np.sign(d)
        hit = (d != 0) & (w0 * sg > 0) & (w1 * sg > 0) & (w2 * sg > 0)
        zt = tri[t[hit], :, 2]
        z = (w0[hit] * zt[:, 0] + w1[hit] * zt[:, 1] + w2[hit] * zt[:, 2]) / d[hit]
        kz = np.clip(np.ceil((z - lo[2]) / p), 0, nz).astype(np.int64)  # first grid point above
        flips = np.zeros((nx, ny, nz + 1), dtype=np.int32)
        np.add.at(flips, (ci[hit], cj[hit], kz), 1)
        occ |= (np.cumsum(flips, axis=2)[:, :, :nz] % 2) == 1
    return occ


def _pieces(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    return mesh.split(only_watertight=False) if mesh.body_count > 1 else [mesh]


def _clearance(points: np.ndarray, others: list[np.ndarray]) -> float:
    from scipy.spatial import cKDTree

    if not others:
        return np.inf
    return float(cKDTree(np.vstack(others)).query(points, k=1)[0].min())


def _dense(mesh_or_vf, spacing: float) -> np.ndarray:
    from .surface import _dense_surface_sample

    m = mesh_or_vf if isinstance(mesh_or_vf, trimesh.Trimesh) else trimesh.Trimesh(*mesh_or_vf, process=False)
    return np.vstack([_dense_surface_sample(m, spacing, seed=0), np.asarray(m.vertices, dtype=float)])


def _sdf(occ: np.ndarray, p: float) -> np.ndarray:
    """Signed distance [m] (negative inside) of an occupancy on a grid of step ``p``
    (Euclidean distance transform); +inf everywhere for an empty occupancy."""
    from scipy import ndimage

    if not occ.any():
        return np.full(occ.shape, np.inf)
    return (ndimage.distance_transform_edt(~occ) - ndimage.distance_transform_edt(occ)) * p


def _implicit(bi: int, subject, gap: float, neighbours: list[int]):
    """The smoothed signed distances of bone ``bi`` and of its neighbours on the bone's grid
    (module docstring, step 1): ``(field, lo, pitch, target volume [m^3], level)``, where
    the level (:func:`_level_field`) keeps the volume of the unsmoothed, separated union."""
    from scipy import ndimage

    bone = subject.bones[bi]
    p = REBUILD_PITCH_M
    V = np.asarray(bone.mesh.vertices, dtype=float)
    sigma = SMOOTH_SIGMA.get(bone.kind, SMOOTH_SIGMA["default"])
    margin = gap + 4 * p + 3 * sigma * p
    lo = V.min(axis=0) - margin
    shape = tuple(int(s) for s in np.ceil((V.max(axis=0) + margin - lo) / p).astype(int) + 1)
    pieces = _pieces(bone.mesh)
    occupied = [grid_occupancy([pc], lo, shape, p) for pc in pieces]
    phi = _sdf(np.logical_or.reduce(occupied), p)
    others = [pc for j in neighbours for pc in _pieces(subject.bones[j].mesh)]
    phi_o = _sdf(grid_occupancy(others, lo, shape, p), p) if others else np.full(shape, np.inf)
    separated = np.isfinite(phi_o).any()
    raw = np.maximum(phi, 0.5 * (phi - phi_o + gap)) if separated else phi
    # the volume to keep: the pieces' exact volumes less what the grid counts twice (their
    # overlaps) and what the gap takes; only these corrections carry the grid's error (a
    # count of the whole, a 6 mm tube on a 1 mm grid, was 5 % short)
    counted = sum(int(o.sum()) for o in occupied)
    target_volume = sum(abs(float(pc.volume)) for pc in pieces) - (counted - float(np.sum(raw < 0))) * p ** 3
    psi = ndimage.gaussian_filter(phi, sigma)
    po = ndimage.gaussian_filter(np.where(np.isfinite(phi_o), phi_o, 10.0 * gap), sigma) if separated else None
    field = (psi, po, gap)

    def vol(c):  # a smoothed voxel count of the region at level c
        return float(np.clip(0.5 - _level_field(field, c) / p, 0.0, 1.0).sum()) * p ** 3

    a, b = -0.25 * gap, 0.5 * gap
    for _ in range(40):
        c = 0.5 * (a + b)
        a, b = (c, b) if vol(c) < target_volume else (a, c)
    return field, lo, p, target_volume, 0.5 * (a + b)


def _level_field(field, level: float) -> np.ndarray:
    """The bone's region at ``level`` is where this is negative: its own smoothed distance
    less the level (a positive level grows it), cut back to the gap from the other bones
    whatever the level (``max(d, (d - d_other + gap) / 2)``)."""
    psi, po, gap = field
    d = psi - level
    return d if po is None else np.maximum(d, 0.5 * (d - po + gap))


def _contour(field, lo: np.ndarray, p: float, level: float, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The closed surface of the bone's region at ``level`` [m] (:func:`_level_field`;
    marching cubes every ``step`` grid points, then Taubin smoothing), outward."""
    from skimage.measure import marching_cubes

    f = _level_field(field, level)
    # keep the contour off the grid points: a level through a grid point gives marching
    # cubes triangles of zero area, which Netgen's surface mesher refuses
    f = np.where(f >= 0, np.maximum(f, 0.15 * p), np.minimum(f, -0.15 * p))
    verts, faces, _, _ = marching_cubes(f, 0.0, spacing=(p, p, p), step_size=step)
    m = trimesh.Trimesh(verts + lo, faces, process=False)
    if m.volume < 0:
        m.invert()
    trimesh.smoothing.filter_taubin(m, iterations=10)
    return np.asarray(m.vertices, dtype=float), np.asarray(m.faces, dtype=np.int64)


def _neighbours(boxes: np.ndarray, i: int, reach: float) -> list[int]:
    return [j for j in range(len(boxes)) if j != i
            and np.all(boxes[j, 0] <= boxes[i, 1] + reach) and np.all(boxes[i, 0] <= boxes[j, 1] + reach)]


def _close(field, lo: np.ndarray, p: float, V: np.ndarray, h: float, gap: float):
    """Where a bone's surface comes within its size ``h`` of another bone: ``(points [mm],
    size [mm])`` for Netgen's ``RestrictH``, the size :data:`CLOSE_SIZE_GAPS` gaps there
    (else the tets that fill the gap are flat), or ``None``."""
    po = field[1]
    if po is None or CLOSE_SIZE_GAPS * gap >= h:
        return None
    idx = np.clip(np.rint((V - lo) / p).astype(np.int64), 0, np.array(po.shape) - 1)
    near = V[po[idx[:, 0], idx[:, 1], idx[:, 2]] < h]
    return (near[:: max(1, len(near) // 4000)] * 1e3, CLOSE_SIZE_GAPS * gap * 1e3) if len(near) else None


def _surface_with_fallbacks(field, lo, p, level, step, h, gap, what):
    """Netgen's surface mesh of the bone's contour at ``level``; where Netgen aborts or the
    mesh crosses itself, the full grid's contour (if ``step`` was coarser), then sizes of
    0.85 and 0.7 ``h``. Returns ``(P mm, T, step, h used)``; raises the last failure."""
    tries = ([(step, h)] + ([(1, h)] if step > 1 else []) + [(1, FALLBACK_SIZES[0] * h), (1, FALLBACK_SIZES[1] * h)])
    from ..validation import self_intersections

    for k, (st, hh) in enumerate(tries):
        try:
            V, F = _contour(field, lo, p, level, st)
            P, T = _surface_mesh(V * 1e3, F, hh * 1e3, what, _close(field, lo, p, V, hh, gap))
        except _NetgenAborted:
            if k == len(tries) - 1:
                raise
            continue
        # a surface mesh that crosses itself (opposite sides of a part thinner than the size
        # drawn through each other, as the rebuilt rib_R11 at 5 mm) would stop the volume mesher
        if not self_intersections(P, T, limit=1):
            return P, T, st, hh
        if k == len(tries) - 1:
            raise CarveError(f"{what}: the surface mesh crosses itself at every size tried "
                             f"({', '.join(f'{t[1] * 1e3:.2f} mm' for t in tries)})")


def _one_bone(subject, i: int, sizes: MeshSizes, gap: float, near: list[int]) -> BoneSurface:
    """The surface of bone ``i`` (module docstring, step 1): contoured at the level that
    keeps the volume, remeshed by Netgen, and contoured once more further out if the
    remeshed surface (whose flat triangles cut the curved surface's corners) lost more than
    :data:`VOLUME_TOLERANCE` of that volume."""
    t0 = time.perf_counter()
    b = subject.bones[i]
    h = sizes.of_kind(b.kind)
    what = f"bone {b.name!r} (surface mesh at {h * 1e3:.2f} mm)"
    _stage(f"bone {b.name!r} (signed distance)")
    field, lo, p, target, level = _implicit(i, subject, gap, near)
    tried: list[tuple[float, float]] = []  # (level, volume) of the surfaces made
    step = CONTOUR_STEP if SMOOTH_SIGMA.get(b.kind, SMOOTH_SIGMA["default"]) >= CONTOUR_STEP else 1
    for _ in range(MAX_CONTOURS):
        P, T, step, hs = _surface_with_fallbacks(field, lo, p, level, step, h, gap, what)
        m = trimesh.Trimesh(P * 1e-3, T, process=False)
        tried.append((level, float(m.volume)))
        if abs(target - tried[-1][1]) <= VOLUME_TOLERANCE * target:
            break
        if len(tried) == 1:  # psi is about a distance: move out (or in) by the deficit over the area
            level += (target - tried[-1][1]) / float(m.area)
        else:  # secant on the last two
            (l0, v0), (l1, v1) = tried[-2], tried[-1]
            level = l1 + (target - v1) * (l1 - l0) / (v1 - v0) if v1 != v0 else l1
    passes = len(tried)
    return BoneSurface(i, b.name, b.kind, np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64),
                       float(m.volume) / target, time.perf_counter() - t0, passes, hs)


def bone_surfaces(subject, sizes: MeshSizes, *, gap: float = GAP_M, workers: int = 1) -> list[BoneSurface]:
    """One clean closed surface per bone of ``subject``, each clear of the others by about
    ``gap`` [m] (module docstring, step 1), made on ``workers`` processes (forked: call it
    with more than one only from a process that runs no threads, as the mesher's child
    does). Raises :class:`CarveError` naming the bone whose surface cannot be made."""
    bones = subject.bones
    boxes = np.array([[b.mesh.vertices.min(axis=0), b.mesh.vertices.max(axis=0)] for b in bones])
    reach = gap + 4 * REBUILD_PITCH_M
    jobs = [(i, _neighbours(boxes, i, reach)) for i in range(len(bones))]
    if workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # the slowest bones first, so that the pool's cores stay busy to the end
        order = sorted(range(len(jobs)), key=lambda k: -len(bones[k].mesh.faces) * bones[k].mesh.body_count)
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as ex:
            futs = {k: ex.submit(_one_bone, subject, jobs[k][0], sizes, gap, jobs[k][1]) for k in order}
            out = [futs[k].result() for k in range(len(jobs))]
    else:
        out = [_one_bone(subject, i, sizes, gap, near) for i, near in jobs]
    # the surfaces must keep clear of each other
    sdense = [_dense((s.vertices, s.faces), gap) for s in out]
    for i, s in enumerate(out):
        for j in (j for j in _neighbours(boxes, i, gap) if j > i):
            d = _clearance(sdense[i], [sdense[j]])
            if d < 0.25 * gap:
                raise CarveError(f"bones {s.name!r} and {out[j].name!r}: their surfaces come within {d * 1e3:.2f} mm "
                                 f"of each other (at least {0.25 * gap * 1e3:.2f} mm needed); give bones that do not "
                                 "overlap")
    return out


# ----------------------------------------------------------------------------------------------
# 2. skin
# ----------------------------------------------------------------------------------------------


def level_heights(subject, levels) -> np.ndarray | None:
    """Cranial coordinate [m] of vertebral levels (1 = T1 ... 17 = L5), linear between the
    vertebrae's centres and extrapolated past the first and last; ``None`` for a subject
    with fewer than two of T1-L5."""
    from .subject import VERTEBRAE

    names = set(subject.names)
    have = [(k + 1.0, subject.bone(v).com[1]) for k, v in enumerate(VERTEBRAE) if v in names]
    if len(have) < 2:
        return None
    k, y = (np.array(c, dtype=float) for c in zip(*have))
    lv = np.asarray(levels, dtype=float)
    out = np.interp(lv, k, y)
    out = np.where(lv < k[0], y[0] + (lv - k[0]) * (y[1] - y[0]) / (k[1] - k[0]), out)
    return np.where(lv > k[-1], y[-1] + (lv - k[-1]) * (y[-1] - y[-2]) / (k[-1] - k[-2]), out)


def skin_surface(skin: trimesh.Trimesh, subject, sizes: MeshSizes) -> tuple[np.ndarray, np.ndarray]:
    """The skin remeshed at ``skin_m``, at ``band_skin_m`` between the levels of
    ``band_levels`` [m] (no band on a subject without a spine, :func:`level_heights`)."""
    ys = level_heights(subject, sizes.band_levels)
    pts = _dense(skin, 0.5 * sizes.band_skin_m)
    band = pts[(pts[:, 1] <= ys[0]) & (pts[:, 1] >= ys[1])] if ys is not None else pts[:0]
    P, T = _surface_mesh(np.asarray(skin.vertices) * 1e3, np.asarray(skin.faces), sizes.skin_m * 1e3,
                         f"skin (surface mesh at {sizes.skin_m * 1e3:.1f} mm)",
                         restrict=(band * 1e3, sizes.band_skin_m * 1e3) if len(band) else None)
    return P * 1e-3, T


# ----------------------------------------------------------------------------------------------
# 3-5. volume, slivers, TetMesh
# ----------------------------------------------------------------------------------------------


def _peel_slivers(nodes: np.ndarray, tets: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Peel boundary slivers (module docstring, step 4): a tet below :data:`MIN_DIHEDRAL_DEG`
    with a boundary face on one surface (the skin, ``owner`` -2, or a bone), whose other
    nodes lie on that surface too, or all but one: the tet goes, and a free node of it
    joins that surface (it is now on the boundary). Returns the tets, the owners and the
    number peeled."""
    from .tetmesh import _TET_FACES, _dihedral_angles

    owner = owner.copy()
    peeled = 0
    big = np.iinfo(np.int64).max
    for _ in range(20):
        dmin = _dihedral_angles(nodes, tets).min(axis=1)
        bad = np.flatnonzero(dmin < MIN_DIHEDRAL_DEG)
        if not len(bad):
            break
        o = owner[tets[bad]]
        lo = np.where(o == -1, big, o).min(axis=1)
        hi = np.where(o == -1, -big, o).max(axis=1)
        cand = (lo == hi) & ((o == -1).sum(axis=1) <= 1)
        faces = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)
        _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
        boundary = (cnt[inv.ravel()] == 1).reshape(-1, 4)[bad]
        on_surface = (owner[tets[bad][:, _TET_FACES]] == lo[:, None, None]).all(axis=2)
        drop = cand & (boundary & on_surface).any(axis=1)
        if not drop.any():
            break
        gone = bad[drop]
        free = tets[gone][o[drop] == -1]
        owner[free] = np.repeat(lo[drop], (o[drop] == -1).sum(axis=1))
        keep = np.ones(len(tets), dtype=bool)
        keep[gone] = False
        tets = tets[keep]
        peeled += int(len(gone))
    return tets, owner, peeled


def carved_mesh(skin: trimesh.Trimesh, subject, sizes: MeshSizes, *, gap: float = GAP_M):
    """:func:`carve` (``(TetMesh, bone surfaces)``) in a child process: Netgen aborts the process on some inputs it cannot
    mesh, and a child's death becomes a :class:`CarveError` that names the step it died in
    and quotes the end of its log, instead of taking the caller down."""
    import importlib.util
    import pickle
    import subprocess
    import sys

    sizes.check("tissue.size")
    missing = [pkg for mod, pkg in (("netgen", "netgen-mesher"), ("skimage", "scikit-image"))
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
    :func:`mesh_quality`, the dihedral histogram (``dihedral_histogram``), each bone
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


def volume_mesh(Ps: np.ndarray, Ts: np.ndarray, surfaces: list[BoneSurface], sizes: MeshSizes, *,
                skin_volume: float | None = None):
    """Steps 3-5 of the module docstring: the tets between the skin ``(Ps, Ts)`` [m,
    outward] and the bone ``surfaces``, as a TetMesh."""
    from .surface import _InsideTest
    from .tetmesh import _TET_FACES, TetMesh, _dihedral_angles, _orient_tets, mesh_quality

    nm = _netgen()
    inside_skin = _InsideTest(Ps, Ts)
    for s in surfaces:
        out = ~inside_skin(s.vertices)
        if out.any():
            raise CarveError(f"bone {s.name!r}: {int(out.sum())} of its surface's vertices lie outside the skin; "
                             "every bone must lie inside the skin")
    pts = [Ps] + [s.vertices for s in surfaces]
    owner = np.concatenate([np.full(len(Ps), -2)] + [np.full(len(s.vertices), s.index) for s in surfaces])
    off = np.cumsum([0] + [len(p) for p in pts])
    X = np.vstack(pts) * 1e3
    mesh = nm.Mesh(dim=3)
    mesh.AddPoints(np.ascontiguousarray(X))
    fd = mesh.Add(nm.FaceDescriptor(bc=1, domin=1, domout=0, surfnr=1))
    mesh.AddElements(dim=2, index=fd, data=np.ascontiguousarray(Ts + off[0], dtype=np.int32), base=0)
    for k, s in enumerate(surfaces):
        fdk = mesh.Add(nm.FaceDescriptor(bc=k + 2, domin=0, domout=1, surfnr=k + 2))
        mesh.AddElements(dim=2, index=fdk, data=np.ascontiguousarray(s.faces + off[k + 1], dtype=np.int32), base=0)
    mp = nm.MeshingParameters(maxh=sizes.global_m * 1e3, grading=sizes.grading, optsteps3d=int(sizes.optsteps3d))
    with _step("tissue volume"):
        mesh.GenerateVolumeMesh(mp)
    nodes = np.array(mesh.Coordinates(), dtype=float) * 1e-3
    if not np.allclose(nodes[: len(X)] * 1e3, X, atol=1e-9):
        raise CarveError("tissue volume: Netgen moved surface nodes")
    tets = np.array([[v.nr - 1 for v in e.vertices] for e in mesh.Elements3D()], dtype=np.int64).reshape(-1, 4)
    if len(tets) == 0:
        raise CarveError("tissue volume: Netgen made no tets (is the skin closed and outward, are the bones inside it?)")
    owner = np.concatenate([owner, np.full(len(nodes) - len(owner), -1)])
    _orient_tets(nodes, tets)
    tets, owner, peeled = _peel_slivers(nodes, tets, owner)
    used = np.zeros(len(nodes), dtype=bool)
    used[tets.ravel()] = True
    new = np.full(len(nodes), -1, dtype=np.int64)
    new[used] = np.arange(used.sum())
    nodes, owner, tets = nodes[used], owner[used], new[tets]
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    bface = faces[cnt[inv.ravel()] == 1]  # outward: positive tets, _TET_FACES wind outward
    on_skin = (owner[bface] == -2).all(axis=1)
    skin_faces, cav = bface[on_skin], bface[~on_skin]
    bone = np.where(owner >= 0, owner, -1)
    if (bone[cav] < 0).any():
        raise CarveError(f"tissue volume: {int((bone[cav] < 0).any(axis=1).sum())} boundary faces lie on neither "
                         "the skin nor a bone (the volume mesh has a hole)")
    dih = _dihedral_angles(nodes, tets).min(axis=1)
    q = mesh_quality(nodes, tets, skin_volume)
    hist, edges = np.histogram(dih, bins=[0, 5, 10, 15, 20, 30, 40, 50, 60, 70.6])
    q.update(
        mesher="carved", mesher_version=MESHER_VERSION, sizes=asdict(sizes),
        n_tets_below_min_dihedral=int(np.sum(dih < MIN_DIHEDRAL_DEG)), n_slivers_peeled=peeled,
        dihedral_histogram={"edges_deg": edges.tolist(), "counts": hist.astype(int).tolist(),
                            "of": "the smallest dihedral angle of each tet"},
        bone_surfaces={s.name: {"n_triangles": int(len(s.faces)), "time_s": round(s.time_s, 2), "passes": s.passes,
                                "size_m": s.size_m,
                                "volume_ratio": None if not np.isfinite(s.volume_ratio) else round(s.volume_ratio, 4)}
                       for s in surfaces},
        n_skin_triangles=int(len(skin_faces)), n_bone_nodes=int(np.sum(bone >= 0)),
        n_skin_nodes=int(np.sum(owner == -2)), n_free_nodes=int(np.sum(owner == -1)),
    )
    return TetMesh(nodes=nodes, tets=tets, bone=bone, skin_faces=skin_faces, quality=q)


def tissue_cover(mesh, points: np.ndarray) -> np.ndarray:
    """Which ``points`` (n, 3) [m] lie in the tissue of ``mesh``: inside its skin faces and
    outside its cavities (the boundary faces on the bones, per bone), by exact ray parity;
    for a carved or an embedded mesh alike. Used to measure how much of a bone's volume the
    tissue covers (0 for a carved-out bone)."""
    from .bone_samples import _cavity_faces
    from .surface import _InsideTest, _UnionInsideTest

    x = np.asarray(mesh.nodes, dtype=float)
    tets = np.asarray(mesh.tets, dtype=np.int64)[:, :4]
    sf = np.asarray(mesh.skin_faces, dtype=np.int64)[:, :3]
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    inside = _InsideTest(x, sf)(pts)
    cav = _cavity_faces(tets, sf, len(x))
    if len(cav):
        owner = np.asarray(mesh.bone)[cav].max(axis=1)
        groups = [trimesh.Trimesh(x, cav[owner == b], process=False) for b in np.unique(owner)]
        inside &= ~_UnionInsideTest(groups)(pts)
    return inside


# ----------------------------------------------------------------------------------------------
# what a mesh depends on (the cache key)
# ----------------------------------------------------------------------------------------------


def library_versions() -> dict[str, str]:
    """The versions of the libraries whose output the carved mesh depends on."""
    from importlib.metadata import version

    out = {"exutorso.carve": MESHER_VERSION}
    for pkg in ("netgen-mesher", "scikit-image", "numpy", "scipy", "trimesh"):
        try:
            out[pkg] = version(pkg)
        except Exception:  # not installed: the mesher will say so when it runs
            out[pkg] = "missing"
    return out


def cache_key(skin: trimesh.Trimesh, subject, sizes: MeshSizes, gap: float = GAP_M) -> str:
    """SHA-256 over everything the carved mesh depends on: the skin's and every bone's
    vertices and faces (bit for bit), the bones' names and kinds, the size field, the gap
    and the library versions."""
    import hashlib
    import json

    h = hashlib.sha256()
    for arr in (np.asarray(skin.vertices, dtype=np.float64), np.asarray(skin.faces, dtype=np.int64)):
        h.update(np.ascontiguousarray(arr).tobytes())
    for b in subject.bones:
        h.update(f"{b.name}|{b.kind}|".encode())
        h.update(np.ascontiguousarray(np.asarray(b.mesh.vertices, dtype=np.float64)).tobytes())
        h.update(np.ascontiguousarray(np.asarray(b.mesh.faces, dtype=np.int64)).tobytes())
    h.update(json.dumps({"sizes": asdict(sizes), "gap": gap, "libs": library_versions()}, sort_keys=True).encode())
    return h.hexdigest()


__all__ = ["MeshSizes", "SIZE_TIERS", "BoneSurface", "CarveError", "bone_surfaces", "skin_surface", "carved_mesh", "carve",
           "grid_occupancy", "tissue_cover",
           "cache_key", "library_versions", "level_heights", "GAP_M", "MIN_DIHEDRAL_DEG",
           "MESHER_VERSION"]


if __name__ == "__main__":  # the child of carved_mesh: run from the package, so that what it pickles
    import sys  # (a TetMesh, a CarveError) unpickles as exutorso's classes, not as __main__'s

    from exutorso.geometry import carve as _module

    sys.exit(_module._child(sys.argv[1], sys.argv[2]))
