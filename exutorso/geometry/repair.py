"""A user's surface meshes (the ``meshes`` subject's skin and bones), read, repaired and
checked (docs/theory.md, section "User meshes").

:func:`read_surface` reads one file and repairs what it can, in this order, counting each
repair (the keys of the record in parentheses):

1. **Duplicate vertices** merged (trimesh; an STL file stores every triangle's corners
   apart, so for STL this is reading, not a repair, and is not counted;
   ``duplicate_vertices_merged``).
2. **Degenerate faces** (two corners at one vertex, after the merge) and **duplicate
   faces** (the same three vertices again) removed, and the vertices no face uses
   (``degenerate_faces_removed``, ``duplicate_faces_removed``).
3. **Winding** made consistent over each connected part (trimesh's ``fix_winding``).
4. **Small holes** filled: every boundary loop whose fan from the loop's centroid covers at
   most :data:`MAX_HOLE_AREA_FRACTION` of the surface's area gets that fan
   (``holes_filled``: each hole's edges and area in mm^2).
5. **Normals**: each closed part that encloses a negative volume is turned inside out.
   Steps 3 and 5 are recorded together, as the faces whose winding differs from the file's
   (``faces_reoriented``).

What it cannot repair is a :class:`ValueError` that names the file and the defect: an
open surface (a hole larger than that, or a boundary that is not a simple loop), an edge
shared by more than two faces, a surface that cannot be oriented, and a surface that
crosses itself (:func:`~exutorso.validation.self_intersections`; a bone may be several
closed parts that overlap, as the synthetic bones are, but none of its parts may cross
itself; a skin must be one part). :func:`check_bones_in_skin` refuses a bone with a vertex
outside the skin or a face that crosses it (:func:`~exutorso.validation.surfaces_cross`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import trimesh

MAX_HOLE_AREA_FRACTION = 0.01
"""A hole is filled when the fan that fills it covers at most this share of the surface's
area (a few missing triangles of a bone or a skin); a larger one is the user's to close:
a flat fan across a curved surface would be a guess at its shape."""


def _as_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    return np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)


def _edge_use(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces' directed edges ``(3f, 2)`` and how many faces use each one's undirected edge."""
    d = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    _, inv, cnt = np.unique(np.sort(d, axis=1), axis=0, return_inverse=True, return_counts=True)
    return d, cnt[inv.ravel()]


def _boundary_loops(d: np.ndarray, use: np.ndarray) -> list[np.ndarray] | None:
    """The boundary loops (vertex sequences, in the direction of their faces' edges) of the
    directed edges ``d`` used once; None when a vertex starts two boundary edges (two holes
    that touch at a vertex: not simple loops)."""
    b = d[use == 1]
    if not len(b):
        return []
    if len(np.unique(b[:, 0])) < len(b):
        return None
    nxt = dict(zip(b[:, 0].tolist(), b[:, 1].tolist()))
    loops, seen = [], set()
    for start in b[:, 0].tolist():
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            if v not in nxt:
                return None
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if v != start:
            return None
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def _fan_area(P: np.ndarray) -> float:
    c = P.mean(axis=0)
    return float(0.5 * np.linalg.norm(np.cross(P - c, np.roll(P, -1, axis=0) - c), axis=1).sum())


def read_surface(path: Path | str, scale: float, what: str, *, one_part: bool = False,
                 max_hole_fraction: float = MAX_HOLE_AREA_FRACTION) -> tuple[trimesh.Trimesh, dict]:
    """The closed surface of the mesh file ``path`` (STL/OBJ/PLY/..., coordinates times
    ``scale`` to metres), repaired (module docstring), and the record of its repairs
    (``{}`` when it needed none; counts by kind, the holes' edges and areas [mm^2], the
    time of the repair and of the checks [s]). ``what`` starts every error message (it
    names the file and its key); ``one_part``: the surface must be one closed part (a
    skin). Raises ValueError for what it cannot repair."""
    path = Path(path)
    f = f"{what} {str(path)!r}"
    if not path.is_file():
        raise ValueError(f"{what}: mesh file {str(path)!r} not found")
    t0 = time.perf_counter()
    try:
        raw = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types
        raise ValueError(f"{what}: cannot read mesh file {str(path)!r}: {e}") from None
    if not isinstance(raw, trimesh.Trimesh) or len(raw.faces) == 0:
        raise ValueError(f"{f}: holds no triangle mesh")
    V = np.asarray(raw.vertices, dtype=np.float64) * scale
    if not np.isfinite(V).all():
        raise ValueError(f"{f}: {int((~np.isfinite(V).all(axis=1)).sum())} vertices have non-finite coordinates")
    rec: dict = {}
    mesh = trimesh.Trimesh(V, _as_faces(raw), process=False)
    n0 = len(mesh.vertices)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)  # by position alone
    if path.suffix.lower() != ".stl" and len(mesh.vertices) < n0:
        rec["duplicate_vertices_merged"] = n0 - len(mesh.vertices)
    F = _as_faces(mesh)
    deg = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    _, first = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
    dup = np.ones(len(F), dtype=bool)
    dup[first] = False
    dup &= ~deg
    if deg.any():
        rec["degenerate_faces_removed"] = int(deg.sum())
    if dup.any():
        rec["duplicate_faces_removed"] = int(dup.sum())
    if deg.any() or dup.any():
        F = F[~(deg | dup)]
        if not len(F):
            raise ValueError(f"{f}: every face is degenerate")
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices), F, process=False)
    mesh.remove_unreferenced_vertices()
    F = _as_faces(mesh)
    d, use = _edge_use(F)
    if (use > 2).any():
        raise ValueError(f"{f}: {len(np.unique(np.sort(d[use > 2], axis=1), axis=0))} edges are shared by more than two "
                         "faces (the surface is not a manifold: parts that meet along an edge, or an inner wall); "
                         "separate or remove them")
    before = F.copy()
    trimesh.repair.fix_winding(mesh)
    F = _as_faces(mesh)
    if not mesh.is_winding_consistent:
        raise ValueError(f"{f}: the triangles cannot be oriented consistently (a non-orientable surface)")
    d, use = _edge_use(F)
    if (use == 1).any():
        loops = _boundary_loops(d, use)
        if loops is None:
            raise ValueError(f"{f}: open surface (not watertight): its boundary edges ({int((use == 1).sum())}) do not form simple loops "
                             "(holes that touch at a vertex); close it")
        Vm = np.asarray(mesh.vertices)
        area = float(mesh.area)
        fans = [_fan_area(Vm[lp]) for lp in loops]
        big = [(a, lp) for a, lp in zip(fans, loops) if a > max_hole_fraction * area]
        if big:
            a, lp = max(big, key=lambda x: x[0])
            raise ValueError(f"{f}: open surface (not watertight): {len(loops)} hole(s), {len(big)} too large to fill (the largest has "
                             f"{len(lp)} boundary edges and would need {a * 1e6:.4g} mm^2, {100 * a / area:.2g} % of the "
                             f"surface's area; the repair fills holes of at most {100 * max_hole_fraction:g} %); "
                             "close the surface")
        newV, newF = [Vm], [F]
        k = len(Vm)
        for lp in loops:  # a boundary edge u->v of a face gets the fan face (v, u, centroid)
            newV.append(Vm[lp].mean(axis=0)[None])
            newF.append(np.stack([np.roll(lp, -1), lp, np.full(len(lp), k)], axis=1))
            k += 1
        mesh = trimesh.Trimesh(np.vstack(newV), np.vstack(newF), process=False)
        rec["holes_filled"] = [{"edges": len(lp), "area_mm2": round(a * 1e6, 4)} for a, lp in zip(fans, loops)]
    if not mesh.is_watertight:
        raise ValueError(f"{f}: open surface (not watertight) after the repair")
    parts = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), min_len=1)
    label = np.empty(len(mesh.faces), dtype=np.int64)
    for i, p in enumerate(parts):
        label[p] = i
    F = _as_faces(mesh)
    for p in parts:  # each closed part outward (the volume it encloses positive)
        sub = trimesh.Trimesh(np.asarray(mesh.vertices), F[p], process=False)
        if sub.volume < 0:
            F[p] = F[p][:, ::-1]
    # the faces now wound against the file's (fix_winding keeps a part's first face and may
    # turn all the others, the outward pass then turns them back): the net change
    G = F[:len(before)]
    same = np.zeros(len(before), dtype=bool)
    for k in range(3):
        same |= np.all(np.roll(G, k, axis=1) == before, axis=1)
    if (~same).any():
        rec["faces_reoriented"] = int((~same).sum())
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices), F, process=False)
    t1 = time.perf_counter()
    from ..validation import self_intersections

    bad = self_intersections(mesh.vertices, F, limit=None)
    if not one_part:  # separate parts may overlap (a bone's pieces); a skin's may not
        bad = [(i, j) for i, j in bad if label[i] == label[j]]
    if bad:
        raise ValueError(f"{f}: self-intersecting surface: it intersects itself at {len(bad)} pair(s) of faces (faces "
                         f"{', '.join(f'{i} and {j}' for i, j in bad[:3])}{' ...' if len(bad) > 3 else ''} of the "
                         "repaired surface); a surface must not cross itself: repair it (e.g. a boolean union of the "
                         "overlapping parts)")
    if one_part and len(parts) > 1:
        raise ValueError(f"{f}: the surface is {len(parts)} separate closed parts; it must be one")
    if mesh.volume <= 0:
        raise ValueError(f"{f}: the surface encloses no volume")
    if rec:
        rec["repair_s"] = round(t1 - t0, 4)
        rec["check_s"] = round(time.perf_counter() - t1, 4)
    return mesh, rec


def check_bones_in_skin(skin: trimesh.Trimesh, bones: list[tuple[str, trimesh.Trimesh]], skin_what: str) -> None:
    """Refuse (ValueError) a bone with a vertex outside ``skin`` or a face that crosses it;
    ``bones`` are ``(what, mesh)`` pairs (``what`` names the bone's file), ``skin_what``
    names the skin's file."""
    from ..validation import surfaces_cross
    from .surface import _InsideTest

    inside = _InsideTest(skin.vertices, skin.faces)
    for what, m in bones:
        out = ~inside(m.vertices)
        if out.any():
            raise ValueError(f"{what}: bone outside the skin: {int(out.sum())} of its {len(m.vertices)} vertices lie "
                             f"outside the skin ({skin_what}); every bone must lie inside the skin (check the units "
                             "and the registration of skin and bones)")
    V = np.vstack([m.vertices for _, m in bones])
    off = np.cumsum([0] + [len(m.vertices) for _, m in bones])
    F = np.vstack([np.asarray(m.faces, np.int64) + o for (_, m), o in zip(bones, off)])
    fo = np.cumsum([len(m.faces) for _, m in bones])
    cross = surfaces_cross(V, F, skin.vertices, skin.faces, limit=None)
    if cross:
        b = int(np.searchsorted(fo, cross[0][0], side="right"))
        n = sum(1 for i, _ in cross if int(np.searchsorted(fo, i, side="right")) == b)
        raise ValueError(f"{bones[b][0]}: bone crossing the skin: {n} of its faces cross the skin ({skin_what}) though "
                         "its vertices lie inside; every bone must lie inside the skin")
