"""Step 1 of the carved mesher (:mod:`exutorso.geometry.carve`, docs/theory.md, section "The
carved tissue mesh"), the bone surfaces it carves out of the tissue.

**Bone surfaces** (:func:`bone_surfaces`): one clean closed surface per bone, clear of every
other bone by :data:`GAP_M`, whatever the bone's mesh was (the synthetic bones are
overlapping closed pieces; L4/L5 and T12/L1 touch), with triangles of the bone's size and
no finer, so that a scaled size field is a refinement family. The union of its pieces is
sampled on a grid of :data:`REBUILD_PITCH_M` (one ray per grid column,
:func:`grid_occupancy`), turned into a signed distance (Euclidean distance transform),
smoothed by a Gaussian of :data:`SMOOTH_SIGMA` grid steps (by kind), separated from the
other bones by the gap (``max(psi - c, (psi - psi_other + gap) / 2)``: a point belongs to
the bone only where it is nearer to it than to any other bone by the gap, whatever the
level ``c``), contoured at the level that keeps the separated union's volume (marching
cubes, scikit-image, then Taubin smoothing) and remeshed to edges of the bone's size by
Botsch and Kobbelt's isotropic remeshing (gpytoolbox). The remeshed surface's flat triangles
cut the corners of the curved one, so its vertices are then moved onto other levels of the
field (Newton steps, no remeshing): first to keep the volume within
:data:`VOLUME_TOLERANCE`, then further out until it leaves at most :data:`COVER_TARGET` of
the bone's grid volume outside, as long as it encloses at most :data:`VOLUME_EXCESS` more
than the bone and moves at most :data:`MAX_LEVEL_SHIFT_M`. The grid and the smoothing do
not depend on the mesh sizes: a refinement family meshes one geometry. A rib's size is at
most its thickness (:data:`RIB_SIZE_OF_THICKNESS`), and a surface that still collapses
(encloses less than :data:`MIN_VOLUME_RATIO` of its bone) is refused and made finer, so that
no bone reaches the volume mesher as a flat sheet.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import trimesh

from .carve_netgen import _stage
from .carve_spec import GAP_M, CarveError, MeshSizes

REBUILD_PITCH_M = 0.001
"""Grid step of a rebuilt bone's signed distance [m]; fixed, so that a bone's rebuilt shape
does not depend on the mesh sizes (a refinement family meshes one geometry)."""
SMOOTH_SIGMA = {"sternum": 2.0, "default": 1.0}
"""Gaussian smoothing of a rebuilt bone's signed distance, in grid steps, by bone kind. One
step keeps the box-shaped processes of the synthetic vertebrae and the ribs' 5 x 10 mm
section (two left 8.9 % of the vertebrae outside their surfaces); the sternum with its
costal cartilages keeps two: at one, the remeshed surface crossed itself at every try."""
REMESH_TRIES = ((10, 1.0), (5, 1.0), (20, 1.0), (15, 1.0), (8, 1.0), (30, 1.0), (10, 0.9), (10, 0.8))
"""The isotropic remeshing of a bone's contour (:func:`_remesh`): (rounds, fraction of the
size), tried in turn until the surface does not cross itself (the first one nearly always).
Every count of rounds at the asked size comes before a smaller size: a surface made finer
than asked breaks the refinement family (the sternum at 1.1 times the coarse sizes did)."""
RIB_SIZE_OF_THICKNESS = 1.0
"""A rib's surface size is at most this times the rib's thickness (twice the depth of its
smoothed signed distance, 4.4-4.8 mm on the synthetic 5 x 10 mm ribs: about half their
height): a surface with edges longer than the section is thick collapses onto a sheet."""
MIN_VOLUME_RATIO = 0.5
"""A bone surface that encloses less than this share of its bone's volume has collapsed (a
part thinner than its size): it is refused and remeshed at :data:`COLLAPSE_SHRINK` times the
size, :data:`COLLAPSE_TRIES` times at most, then a :class:`CarveError` names the bone."""
COLLAPSE_SHRINK = 0.7
COLLAPSE_TRIES = 4
VOLUME_TOLERANCE = 0.01
"""A bone's remeshed surface may enclose this much less or more than its volume (relative)
before it is contoured again further out or in."""
VOLUME_PASSES = 4
"""At most this many levels of a bone's surface are tried in search of its volume."""
MAX_LEVEL_SHIFT_M = 0.001
"""A bone's surface moves at most this far [m] from the level that keeps its unsmoothed volume
(in search of the volume or the cover): a part thinner than its size (a rib at 8 mm) is not
blown up to keep a volume its few triangles cannot hold."""
PROJECT_STEPS = 3
"""Newton steps that move a remeshed bone surface onto another level of its field (:func:`_onto_level`)."""
COVER_TARGET = 0.04
"""The share of a bone's (gap-separated) volume its remeshed surface may leave outside: past
it, the contour is moved out (:data:`COVER_PASSES` times at most, :data:`COVER_STEP` of the
size at a time at most) while the enclosed volume stays within :data:`VOLUME_EXCESS` of the
bone's."""
COVER_PASSES = 6
COVER_STEP = 0.05
VOLUME_EXCESS = 0.1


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
    size_m: float = float("nan")  # the surface's size (the edge length it was remeshed to)
    cover: float = float("nan")  # share of the bone's volume outside this surface (sampled on its grid)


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


def _boxed_occupancy(mesh, lo: np.ndarray, shape: tuple[int, int, int], p: float) -> np.ndarray:
    """:func:`grid_occupancy` of one closed surface, computed on the part of the grid its
    bounding box spans (the same points, far fewer columns and cells for a small piece)."""
    V = np.asarray(mesh.vertices, dtype=float)
    i0 = np.clip(np.floor((V.min(axis=0) - lo) / p).astype(int) - 1, 0, np.array(shape))
    i1 = np.clip(np.ceil((V.max(axis=0) - lo) / p).astype(int) + 2, 0, np.array(shape))
    out = np.zeros(shape, dtype=bool)
    if np.any(i1 <= i0):
        return out
    sub = grid_occupancy([mesh], lo + p * i0, tuple(int(k) for k in i1 - i0), p)
    out[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] = sub
    return out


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
    (module docstring, step 1): ``(field, lo, pitch, target volume [m^3], level, region)``,
    where the level (:func:`_level_field`) keeps the volume of the unsmoothed, separated
    union, and ``region`` is that union's occupancy on the grid (what the surface must cover)."""
    from scipy import ndimage

    bone = subject.bones[bi]
    p = REBUILD_PITCH_M
    V = np.asarray(bone.mesh.vertices, dtype=float)
    sigma = SMOOTH_SIGMA.get(bone.kind, SMOOTH_SIGMA["default"])
    margin = gap + 4 * p + 3 * sigma * p
    lo = V.min(axis=0) - margin
    shape = tuple(int(s) for s in np.ceil((V.max(axis=0) + margin - lo) / p).astype(int) + 1)
    pieces = _pieces(bone.mesh)
    occupied = [_boxed_occupancy(pc, lo, shape, p) for pc in pieces]
    phi = _sdf(np.logical_or.reduce(occupied), p)
    others = [pc for j in neighbours for pc in _pieces(subject.bones[j].mesh)]
    phi_o = _sdf(np.logical_or.reduce([_boxed_occupancy(pc, lo, shape, p) for pc in others]), p) if others \
        else np.full(shape, np.inf)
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
    for _ in range(24):  # to 1e-10 m
        c = 0.5 * (a + b)
        a, b = (c, b) if vol(c) < target_volume else (a, c)
    return field, lo, p, target_volume, 0.5 * (a + b), raw < 0


def _level_field(field, level: float) -> np.ndarray:
    """The bone's region at ``level`` is where this is negative: its own smoothed distance
    less the level (a positive level grows it), cut back to the gap from the other bones
    whatever the level (``max(psi - level, (psi - psi_other + gap) / 2)``)."""
    psi, po, gap = field
    d = psi - level
    return d if po is None else np.maximum(d, 0.5 * (psi - po + gap))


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


def _remesh(V_mm: np.ndarray, F: np.ndarray, h_mm: float, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """The closed surface ``(V_mm, F)`` remeshed to edges of ``h_mm`` (Botsch and Kobbelt's
    isotropic remeshing, gpytoolbox: ``iterations`` rounds of splits, collapses, flips and
    tangential smoothing, the vertices projected back onto the input surface), outward."""
    import gpytoolbox

    U, G = gpytoolbox.remesh_botsch(np.ascontiguousarray(V_mm, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int32),
                                    int(iterations), float(h_mm), project=True)
    U, G = np.asarray(U, dtype=float), np.asarray(G, dtype=np.int64)
    if trimesh.Trimesh(U, G, process=False).volume < 0:
        G = G[:, ::-1]
    return U, G


def _remesh_clean(V_mm, F, h_mm, what):
    """:func:`_remesh`, tried with the rounds and sizes of :data:`REMESH_TRIES` until the
    surface does not cross itself (the remeshing's flips now and then fold a thin part
    through itself): ``(P mm, T, size used mm)``; raises :class:`CarveError` if every try crosses."""
    from ..validation import self_intersections

    for it, f in REMESH_TRIES:
        P, T = _remesh(V_mm, F, f * h_mm, it)
        if not self_intersections(P, T, limit=1):
            return P, T, f * h_mm
    raise CarveError(f"{what}: the remeshed surface crosses itself at every try ({len(REMESH_TRIES)}; a part of the "
                     "bone thinner than the size); give this bone kind a smaller size (tissue.mesh_sizes)")


def _level_at(field, lo: np.ndarray, p: float, level: float, X: np.ndarray) -> np.ndarray:
    """:func:`_level_field` at the points ``X`` [m] (trilinear in the grid's fields)."""
    from scipy import ndimage

    psi, po, gap = field
    idx = ((X - lo) / p).T
    d = ndimage.map_coordinates(psi, idx, order=1, mode="nearest") - level
    if po is None:
        return d
    return np.maximum(d, 0.5 * (d + level - ndimage.map_coordinates(po, idx, order=1, mode="nearest") + gap))


def _onto_level(field, lo: np.ndarray, p: float, level: float, X: np.ndarray) -> np.ndarray:
    """The points ``X`` [m] moved onto the bone's region boundary at ``level`` (Newton steps
    along the field's gradient, by central differences of half a grid step): a remeshed
    surface offset to another level without remeshing it again."""
    e = 0.5 * p * np.eye(3)
    for _ in range(PROJECT_STEPS):
        f = _level_at(field, lo, p, level, X)
        g = np.stack([(_level_at(field, lo, p, level, X + e[k]) - _level_at(field, lo, p, level, X - e[k])) / p
                      for k in range(3)], axis=1)
        n2 = np.maximum((g * g).sum(axis=1), 1e-6)
        X = X - (f / n2)[:, None] * g
    return X


def _one_bone(subject, i: int, sizes: MeshSizes, gap: float, near: list[int]) -> BoneSurface:
    """The surface of bone ``i`` (module docstring, step 1): the contour at the level that keeps
    the bone's volume, remeshed once at the bone's size (a rib's at most
    :data:`RIB_SIZE_OF_THICKNESS` times its thickness); its vertices then moved onto other
    levels (:func:`_onto_level`) in search of the volume, and of the cover. A surface that
    encloses less than :data:`MIN_VOLUME_RATIO` of the bone's volume is made again finer."""
    t0 = time.perf_counter()
    b = subject.bones[i]
    h = sizes.of_kind(b.kind)
    _stage(f"bone {b.name!r} (signed distance)")
    field, lo, p, target, level, region = _implicit(i, subject, gap, near)
    if b.kind == "rib":
        h = min(h, RIB_SIZE_OF_THICKNESS * 2.0 * max(level - float(field[0].min()), p))
    passes = 0
    for attempt in range(COLLAPSE_TRIES + 1):
        X, T, hs, best, n = _surface_at(b.name, field, lo, p, target, level, region, h)
        passes += n
        if best["volume"] >= MIN_VOLUME_RATIO * target:
            break
        if attempt == COLLAPSE_TRIES:
            raise CarveError(f"bone {b.name!r}: its surface at {hs:.2f} mm encloses {best['volume'] / target:.2f} "
                             f"of the bone's volume (at least {MIN_VOLUME_RATIO} needed) after {COLLAPSE_TRIES} finer "
                             "tries; give this bone kind a smaller size (tissue.mesh_sizes)")
        h = COLLAPSE_SHRINK * hs * 1e-3
    return BoneSurface(i, b.name, b.kind, X, T, best["volume"] / target,
                       time.perf_counter() - t0, passes, hs * 1e-3, best["cover"])


def _surface_at(name, field, lo, p, target, level, region, h):
    """One try of :func:`_one_bone` at size ``h`` [m]: ``(X [m], T, size used [mm], the chosen
    level's record, levels tried)``."""
    n_region = max(int(region.sum()), 1)
    what = f"bone {name!r} (surface at {h * 1e3:.2f} mm)"
    _stage(what)
    V, F = _contour(field, lo, p, level)
    P0, T, hs = _remesh_clean(V * 1e3, F, h * 1e3, what)
    X0 = P0 * 1e-3

    def surface(c):
        c = float(np.clip(c, level - MAX_LEVEL_SHIFT_M, level + MAX_LEVEL_SHIFT_M))
        X = _onto_level(field, lo, p, c, X0)
        m = trimesh.Trimesh(X, T, process=False)
        cover = float((region & ~grid_occupancy([m], lo, region.shape, p)).sum()) / n_region
        return dict(level=c, X=X, volume=float(m.volume), area=float(m.area), cover=cover)

    tried = [surface(level)]
    # the volume: psi is about a distance, so move out (or in) by the deficit over the area, then by secant
    for _ in range(VOLUME_PASSES - 1):
        s = tried[-1]
        if abs(target - s["volume"]) <= VOLUME_TOLERANCE * target:
            break
        if len(tried) == 1:
            c = s["level"] + (target - s["volume"]) / s["area"]
        else:
            a, s = tried[-2], tried[-1]
            c = s["level"] + (target - s["volume"]) * (s["level"] - a["level"]) / (s["volume"] - a["volume"]) \
                if s["volume"] != a["volume"] else s["level"]
        tried.append(surface(c))
    best = min(tried, key=lambda s: abs(target - s["volume"]))
    # the cover: the level raised (secant on the cover) until the surface leaves at most COVER_TARGET of the bone
    # outside, while the volume stays within VOLUME_EXCESS of the bone's
    cur = best
    for _ in range(COVER_PASSES):
        if cur["cover"] <= COVER_TARGET:
            break
        prev = [s for s in tried if s["level"] < cur["level"] and s["cover"] > cur["cover"]]
        c = cur["level"] + COVER_STEP * h
        if prev:
            a = max(prev, key=lambda s: s["level"])
            c = min(c, cur["level"] + (cur["cover"] - COVER_TARGET) * (cur["level"] - a["level"])
                    / (a["cover"] - cur["cover"]))
        nxt = surface(c)
        tried.append(nxt)
        if nxt["volume"] > (1.0 + VOLUME_EXCESS) * target:
            break
        cur = nxt
    if cur["cover"] < best["cover"]:
        best = cur
    from ..validation import self_intersections

    X = best["X"]
    if self_intersections(X, T, limit=1):  # the move folded a thin part: remeshed at that level instead
        V, F = _contour(field, lo, p, best["level"])
        try:
            P, T2, hs2 = _remesh_clean(V * 1e3, F, h * 1e3, what)
        except CarveError:
            # that level's contour crosses itself at every remeshing at this size (the sternum at 0.79x the
            # coarse sizes): the surface at another level tried, moved without folding, if there is one
            # (the least cover within the volume excess); only where the mesher refused the bone before
            clean = [s for s in tried if s["volume"] <= (1.0 + VOLUME_EXCESS) * target
                     and not self_intersections(s["X"], T, limit=1)]
            if not clean:
                raise
            best = min(clean, key=lambda s: (s["cover"], abs(target - s["volume"])))
            return best["X"], T, hs, best, len(tried)
        T, hs, X = T2, hs2, P * 1e-3
        m = trimesh.Trimesh(X, T, process=False)
        best.update(volume=float(m.volume), cover=float((region & ~grid_occupancy([m], lo, region.shape, p)).sum())
                    / n_region)
    return X, T, hs, best, len(tried)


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
