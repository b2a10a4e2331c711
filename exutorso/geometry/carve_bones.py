"""Step 1 of the carved mesher (:mod:`exutorso.geometry.carve`, docs/theory.md, section "The
carved tissue mesh"), the bone surfaces it carves out of the tissue.

**Bone surfaces** (:func:`bone_surfaces`): one clean closed surface per bone, clear of every
other bone by :data:`GAP_M`, whatever the bone's mesh was (the synthetic bones are
overlapping closed pieces; L4/L5 and T12/L1 touch). The union of its pieces is sampled on a
grid of :data:`REBUILD_PITCH_M` (one ray per grid column, :func:`grid_occupancy`), turned
into a signed distance (Euclidean distance transform), smoothed by a Gaussian of
:data:`SMOOTH_SIGMA` grid steps (by kind), separated from the other bones by the gap (``psi
= max(phi, (phi - phi_other + gap) / 2)``: a point belongs to the bone only where it is
nearer to it than to any other bone by the gap), contoured at the level that keeps the
separated union's volume (marching cubes, scikit-image), Taubin-smoothed, and remeshed at
the bone's size by Netgen's surface mesher; if the remeshed surface lost more than
:data:`VOLUME_TOLERANCE` of the volume (its flat triangles cut the corners of the curved
surface), it is contoured once more, further out by the deficit over the area, and remeshed.
The grid and the smoothing do not depend on the mesh sizes: a refinement family meshes one
geometry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import trimesh

from .carve_netgen import _NetgenAborted, _stage, _surface_mesh
from .carve_spec import GAP_M, CarveError, MeshSizes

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
